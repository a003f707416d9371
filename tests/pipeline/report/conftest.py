"""Logs and runs shared by the report's tests (recorded once per session)."""
from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import SharedOutput
from tests.pipeline.report.runs import detect


@pytest.fixture(scope="session")
def blocked_log(sturm4_blocked_log: Path) -> Path:
    """A fast-mode sturm4 log with the end-effector joint blocked at step 100 and repaired at 200
    (the suite's shared one, tests/conftest.py)."""
    return sturm4_blocked_log


@pytest.fixture(scope="session")
def blocked_run(blocked_log: Path, shared_output: SharedOutput) -> Path:
    """`blocked_log` replayed by `pipeline detect` (once for every module that reads it)."""
    return shared_output("report-blocked-run", lambda out: detect(blocked_log, out))
