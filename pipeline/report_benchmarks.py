"""Benchmark results for the report, and the paper's figures to set beside them.

A benchmark script writes one JSON file per result (the contract is in the README, section
Reports)::

    {"name": "table1", "title": "...", "command": "python benchmarks/...",
     "columns": ["...", ...], "rows": [["cell", ...], ...], "notes": ["..."],
     "curves": [{"label": "...", "x": [...], "y": [...], "x_label": "...", "y_label": "..."}]}

``curves`` is optional. `parse_benchmark` checks a decoded file and says which key is wrong.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import InputFileError
from .report_figures import Curve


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


def parse_benchmark(doc: Any, source: str) -> Benchmark:
    """A benchmark result from a decoded JSON file; `InputFileError` naming `source` and the key."""
    def fail(what: str) -> InputFileError:
        return InputFileError(f"{source}: {what} (see the README, section Reports, for the benchmark file contract)")

    if not isinstance(doc, Mapping):
        raise fail("expected a JSON object")
    for key in ("name", "title", "command", "columns", "rows"):
        if key not in doc:
            raise fail(f"missing key {key!r}")
    for key in ("name", "title", "command"):
        if not isinstance(doc[key], str):
            raise fail(f"{key!r} must be a string")
    columns = doc["columns"]
    if not isinstance(columns, list) or not all(isinstance(c, str) for c in columns):
        raise fail("'columns' must be a list of strings")
    rows = doc["rows"]
    if not isinstance(rows, list) or not all(isinstance(r, list) for r in rows):
        raise fail("'rows' must be a list of lists")
    for k, r in enumerate(rows):
        if len(r) != len(columns):
            raise fail(f"row {k} has {len(r)} cells for {len(columns)} columns")
    notes = doc.get("notes", [])
    if not isinstance(notes, list) or not all(isinstance(n, str) for n in notes):
        raise fail("'notes' must be a list of strings")
    curves = []
    raw_curves = doc.get("curves", [])
    if not isinstance(raw_curves, list):
        raise fail("'curves' must be a list")
    for k, c in enumerate(raw_curves):
        if not isinstance(c, Mapping) or not {"label", "x", "y"} <= set(c):
            raise fail(f"curve {k} needs 'label', 'x' and 'y'")
        try:
            x = np.asarray(c["x"], dtype=np.float64)
            y = np.asarray(c["y"], dtype=np.float64)
        except (TypeError, ValueError):
            raise fail(f"curve {k}: 'x' and 'y' must be lists of numbers") from None
        if x.ndim != 1 or x.shape != y.shape:
            raise fail(f"curve {k}: 'x' and 'y' must be lists of the same length")
        curves.append(Curve(str(c["label"]), x, y, str(c.get("x_label", "")), str(c.get("y_label", ""))))
    return Benchmark(doc["name"], doc["title"], doc["command"], tuple(columns),
                     tuple(tuple(_cell(v) for v in r) for r in rows), tuple(notes), tuple(curves), source)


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
