from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from recorder.arms import ArmModel, load_arm
from recorder.babble import ObserveMode, RecordSettings, RecordSummary, record
from recorder.scenarios import load_scenario


def record_log(path: Path, *, arm: str = "sturm6", scenario: str = "babble", steps: int = 30, seed: int = 0,
               observe: ObserveMode = ObserveMode.SYNTHETIC, **settings: object) -> RecordSummary:
    """Record a log with the recorder's library API (as ``recorder record`` does)."""
    with tempfile.TemporaryDirectory() as tmp:
        model = load_arm(arm, fiducials=None, workdir=Path(tmp))
        scen = load_scenario(scenario, model)
        return record(model, scen, RecordSettings(steps=steps, seed=seed, observe=observe, **settings), path)  # type: ignore[arg-type]


@pytest.fixture
def arm_workdir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory() as tmp:
        yield Path(tmp)


def load(name: str, workdir: Path) -> ArmModel:
    return load_arm(name, fiducials=None, workdir=workdir)
