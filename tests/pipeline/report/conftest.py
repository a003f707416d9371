"""Logs and runs shared by the report's tests (recorded once per session)."""
from __future__ import annotations

from pathlib import Path

import pytest

from tests.pipeline.report.runs import detect


@pytest.fixture(scope="session")
def blocked_log(sturm4_blocked_log: Path) -> Path:
    """A fast-mode sturm4 log with the end-effector joint blocked at step 100 and repaired at 200
    (the suite's shared one, tests/conftest.py)."""
    return sturm4_blocked_log


@pytest.fixture(scope="session")
def blocked_run(blocked_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`blocked_log` replayed by `pipeline detect`."""
    return detect(blocked_log, tmp_path_factory.mktemp("report") / "run")
