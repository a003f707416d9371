"""Benchmark results (contracts.BenchmarkResult) as the benchmark scripts write them with ``--json``,
and read back for the report and for docs/results.md."""
from __future__ import annotations

import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pipeline.io import contracts as C
from pipeline.io.files import read_document, write_document


def reproducing_command(script: str, argv: Sequence[str] | None = None) -> str:
    """The command line that reproduces a benchmark run, without where its result was written."""
    args = list(sys.argv[1:] if argv is None else argv)
    if "--json" in args:
        k = args.index("--json")
        args = args[:k] + args[k + 2:]
    args = [a for a in args if not a.startswith("--json=")]
    return " ".join([f"python {script}", *map(shlex.quote, args)])


def write_benchmark(path: Path, *, name: str, title: str, script: str, columns: Sequence[str],
                    rows: Sequence[Sequence[Any]], notes: Sequence[str] = (), curves: Sequence[dict[str, Any]] = (),
                    figures: dict[str, Any] | None = None, argv: Sequence[str] | None = None) -> C.BenchmarkResult:
    """Write one benchmark's result (checked against its contract) atomically to `path`."""
    doc = C.BenchmarkResult(name=name, title=title, command=reproducing_command(script, argv), columns=list(columns),
                            rows=[list(r) for r in rows], notes=list(notes),
                            curves=[C.CurveDoc(**c) for c in curves], figures=figures or {})
    write_document(Path(path), doc)
    return doc


def read_benchmarks(directory: Path) -> list[tuple[Path, C.BenchmarkResult]]:
    """Every ``*.json`` result in `directory`, by file name."""
    return [(f, read_document(f, C.BenchmarkResult)) for f in sorted(Path(directory).glob("*.json"))]
