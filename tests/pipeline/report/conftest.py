"""Logs and runs shared by the report's tests (recorded once per session)."""
from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers import record_log
from tests.pipeline.report.runs import NOISE, detect


@pytest.fixture(scope="session")
def blocked_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fast-mode sturm4 log with the end-effector joint blocked at step 100 and repaired at 200."""
    log = tmp_path_factory.mktemp("blocked") / "blocked.mcap"
    record_log(log, arm="sturm4", scenario="blocked-joint", steps=230, seed=1, **NOISE)
    return log


@pytest.fixture(scope="session")
def blocked_run(blocked_log: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`blocked_log` replayed by `pipeline detect`."""
    return detect(blocked_log, tmp_path_factory.mktemp("report") / "run")
