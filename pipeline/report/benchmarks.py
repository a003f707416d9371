"""Benchmark results for the report, and the paper's figures to set beside them.

A benchmark script writes one JSON file per result (`pipeline.io.contracts.BenchmarkResult`, with
``--json``): a table, notes, optional curves and machine-readable figures.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.io import contracts as C
from pipeline.report.figures import Curve


@dataclass(frozen=True)
class Benchmark:
    name: str
    title: str
    command: str
    columns: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    notes: tuple[str, ...]
    curves: tuple[Curve, ...]
    source: str  # the file it came from


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return "n/a" if not math.isfinite(value) else f"{value:g}"
    return "" if value is None else str(value)


def benchmark_from_document(doc: C.BenchmarkResult, source: str) -> Benchmark:
    """A benchmark result (checked against its contract when it was read) for the report."""
    curves = tuple(Curve(c.label, np.asarray(c.x, dtype=np.float64), np.asarray(c.y, dtype=np.float64), c.x_label,
                         c.y_label) for c in doc.curves)
    return Benchmark(doc.name, doc.title, doc.command, tuple(doc.columns),
                     tuple(tuple(_cell(v) for v in r) for r in doc.rows), tuple(doc.notes), curves, source)


@dataclass(frozen=True)
class PaperResult:
    title: str
    columns: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    notes: tuple[str, ...] = ()


#: what Sturm, Plagemann and Burgard report, keyed by benchmark name
PAPER: dict[str, PaperResult] = {
    "table1": PaperResult(
        "Paper, Table 1: recovery time (steps) after different failures, 20 runs (mean ± std)",
        ("visibility", "failure", "after failure", "after repair", "same failure"),
        (("91.9 %", "joint blocked", "16.50 ± 1.20", "0.45 ± 0.86", "0.65 ± 1.15"),
         ("79.0 %", "limb deformed", "20.20 ± 1.96", "11.10 ± 0.83", "12.10 ± 1.64")),
        ("End-effector error after recovery: about 51 mm (blocked joint) and 47 mm (deformed limb).",)),
    "table2": PaperResult(
        "Paper, Table 2: inverse kinematics in simulation (4-DOF arm), control error in mm, 20 runs",
        ("body shape", "model type", "control error"),
        (("initial (unchanged)", "static", "7.03 ± 10.87"), ("deformed", "static", "189.35 ± 28.36"),
         ("deformed", "adaptive", "15.24 ± 1.86"))),
    "fig15": PaperResult(
        "Paper, Fig. 15: prediction and control error of a schema learned from scratch (2-DOF arm, 44 mm marker noise)",
        ("claim", "value"),
        (("the schema converges within", "about 10 observations"),
         ("prediction error below the observation noise after", "7 samples (caption), about 15 (text)"),
         ("control (positioning) error", "about 50 mm, in the order of the perception noise"))),
}
