"""PyBullet, imported without its build-time banner on stderr (our CLIs keep stderr for messages)."""
from __future__ import annotations

import os
import sys


def _quiet_import():  # type: ignore[no-untyped-def]
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return pybullet


pb = _quiet_import()
