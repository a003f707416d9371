from __future__ import annotations

from tests.helpers import arm_workdir  # noqa: F401  (fixture)
