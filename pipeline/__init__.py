"""Body schema learning from visual self-perception: the offline log-processing pipeline.

The data flows one way: log (MCAP) -> extract -> fit -> select -> detect -> report.
"""
from __future__ import annotations

__version__ = "0.1.0"
