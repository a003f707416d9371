"""Fixtures shared by the whole suite.

Recording is most of what a pipeline test costs, so logs are recorded once per test session and
shared: ask ``shared_log(...)`` for a log with the arguments of ``tests.helpers.record_log`` and every
test asking for the same arguments gets the same file (recorded once, also across pytest-xdist
workers). The file is shared: a test that changes a log copies it into its ``tmp_path`` first.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.helpers import (
    arm_workdir,  # noqa: F401  (fixture)
    record_log,
)

#: the noise of most fast-mode tests: 10 mm and 3 degrees per axis per part, a tenth of the parts
#: missing at a step, joints placed at their targets (for sturm4 the relative pose of two parts then
#: has a 3D RMS of about 24 mm and 7 degrees: thresholds of 75 mm and 18 degrees are about 3 sigma)
FAST_NOISE: dict[str, object] = {"noise_mm": 10.0, "noise_deg": 3.0, "dropout": 0.1, "teleport": True}

#: detect's thresholds for FAST_NOISE logs (about 3 sigma, see above)
FAST_THETA = ["--theta-t", "0.075", "--theta-r-deg", "18"]

SharedLog = Callable[..., Path]


def pytest_configure(config: pytest.Config) -> None:
    """`pipeline detect LOG` keeps its extraction in the user's cache directory: a test run's in its own."""
    import atexit
    import shutil
    import tempfile

    os.environ["XDG_CACHE_HOME"] = cache = tempfile.mkdtemp(prefix="bodyschema-test-cache-")
    atexit.register(shutil.rmtree, cache, ignore_errors=True)


def _shared_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # basetemp is per worker; its parent is the run's
        base = base.parent
    d = base / "shared-logs"
    d.mkdir(exist_ok=True)
    return d


@pytest.fixture(scope="session")
def shared_log(tmp_path_factory: pytest.TempPathFactory) -> SharedLog:
    """``shared_log(arm=..., scenario=..., steps=..., seed=..., name=..., **settings)``: the path of a log
    recorded with those arguments (``tests.helpers.record_log``'s), on first use in this session, and
    called `name` (default ``SCENARIO.mcap``). Read-only: copy it before changing it."""
    directory = _shared_dir(tmp_path_factory)

    def get(*, arm: str = "sturm6", scenario: str = "babble", steps: int = 30, seed: int = 0,
            name: str | None = None, **settings: object) -> Path:
        spec = {"arm": arm, "scenario": scenario, "steps": steps, "seed": seed, **settings}
        key = hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:16]
        home = directory / key
        home.mkdir(exist_ok=True)
        log = home / "log.mcap"
        path = home / (name or f"{scenario}.mcap")  # tests name their outputs after the log's stem
        with open(home / "lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # another xdist worker may be recording it
            if not log.exists():
                partial = home / "partial.mcap"
                partial.unlink(missing_ok=True)
                record_log(partial, arm=arm, scenario=scenario, steps=steps, seed=seed, **settings)
                partial.chmod(0o444)
                partial.rename(log)
            if not path.exists():
                os.link(log, path)  # one file under every name asked for
        return path

    return get


SharedOutput = Callable[[str, Callable[[Path], object]], Path]


@pytest.fixture(scope="session")
def shared_output(tmp_path_factory: pytest.TempPathFactory) -> SharedOutput:
    """``shared_output(key, make)``: the directory ``make(directory)`` wrote, made on first use in this
    session and once across pytest-xdist workers (a run every report test reads, say). Read-only: copy
    it before changing it. A `make` that failed is tried again by the next test that asks."""
    directory = _shared_dir(tmp_path_factory) / "outputs"
    directory.mkdir(exist_ok=True)

    def get(key: str, make: Callable[[Path], object]) -> Path:
        home = directory / key
        home.mkdir(exist_ok=True)
        out, done = home / "out", home / "done"
        with open(home / "lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # another xdist worker may be making it
            if not done.exists():
                if out.exists():
                    shutil.rmtree(out)
                make(out)
                done.touch()
        return out

    return get


@pytest.fixture(scope="session")
def sturm4_blocked_log(shared_log: SharedLog) -> Path:
    """The suite's fault log: sturm4 in fast mode with FAST_NOISE, 230 steps, seed 1; the end-effector
    joint is blocked at step 100 and repaired at step 200 (the blocked-joint scenario)."""
    return shared_log(arm="sturm4", scenario="blocked-joint", steps=230, seed=1, name="blocked.mcap", **FAST_NOISE)
