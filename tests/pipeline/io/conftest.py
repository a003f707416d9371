from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers import record_log


@pytest.fixture(scope="session")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 30-step fast-mode log: three chunks of ten steps."""
    path = tmp_path_factory.mktemp("io-logs") / "small.mcap"
    record_log(path, arm="sturm6", steps=30, seed=21, noise_mm=5.0, noise_deg=1.0, dropout=0.2, teleport=True)
    return path
