"""Recorder: motor-babbling logs of a simulated PyBullet arm observed by a camera, as MCAP."""
from __future__ import annotations

from pipeline import __version__

__all__ = ["__version__"]
