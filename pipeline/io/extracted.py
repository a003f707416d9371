"""An extraction directory: ``observations.parquet``, ``actions.parquet``, ``markers.parquet`` (from
images) and ``summary.json``, written as one set and read back only as one set.

Writing goes to a temporary directory that then replaces the old one whole, so a killed run leaves
either the old set or the new one; ``summary.json`` records the sha256 of each table, and reading
checks them, so a set mixed by other means is refused rather than learned from.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.errors import InputFileError
from pipeline.io import contracts as C
from pipeline.io.files import (
    check_run_directory,
    digests,
    read_document,
    read_table,
    replaced_directory,
    write_document,
    write_json,
    write_table,
)
from pipeline.learn.dataset import Dataset, dataset_from_tables

SUMMARY = "summary.json"
OBSERVATIONS_FILE = "observations.parquet"
ACTIONS_FILE = "actions.parquet"
MARKERS_FILE = "markers.parquet"
#: the marker bundles learned from the log, as a ``fiducials.json`` layout (reusable with --layout)
LAYOUT_FILE = "layout.json"
FILES = (OBSERVATIONS_FILE, ACTIONS_FILE, MARKERS_FILE, LAYOUT_FILE, SUMMARY)


@dataclass
class ExtractResult:
    """The tables of one log (or measurement set) and their summary, before they are written."""

    observations: pa.Table
    actions: pa.Table
    summary: C.ExtractSummary
    markers: pa.Table | None = None
    layout: dict[str, Any] | None = None  # learned marker bundles (``layout.json``)


def check_output_directory(out: Path, *, input_sha256: str | None, force: bool) -> None:
    """See `pipeline.io.files.check_output_directory`."""
    check_run_directory(Path(out), own=FILES, document=SUMMARY, cls=C.ExtractSummary, input_sha256=input_sha256,
                        force=force, what="an extraction")


def write_extracted(result: ExtractResult, out: Path) -> None:
    """Write the set into `out`, replacing what was there as a whole."""
    with replaced_directory(Path(out)) as tmp:
        write_table(tmp / OBSERVATIONS_FILE, result.observations, C.OBSERVATIONS)
        write_table(tmp / ACTIONS_FILE, result.actions, result.actions.schema)
        names = [OBSERVATIONS_FILE, ACTIONS_FILE]
        if result.markers is not None:
            write_table(tmp / MARKERS_FILE, result.markers, C.MARKERS)
            names.append(MARKERS_FILE)
        if result.layout is not None:
            write_json(tmp / LAYOUT_FILE, result.layout)
            names.append(LAYOUT_FILE)
        summary = result.summary.model_copy(update={"tables": digests(tmp, names)})
        write_document(tmp / SUMMARY, summary)
    result.summary = summary


def read_summary(directory: Path) -> C.ExtractSummary:
    d = Path(directory)
    if not d.is_dir():
        raise InputFileError(f"{d}: no such directory; run `pipeline extract LOG -o {d}` first")
    return read_document(d / SUMMARY, C.ExtractSummary,
                         missing=f"{d} has no {SUMMARY}: not an extraction (run `pipeline extract LOG -o {d}`)")


def read_extracted_tables(directory: Path) -> tuple[pa.Table, pa.Table, C.ExtractSummary]:
    """The observations and actions tables and the summary, checked to belong together."""
    d = Path(directory)
    summary = read_summary(d)
    obs = read_table(d / OBSERVATIONS_FILE, C.OBSERVATIONS_REQUIRED)
    actions = read_table(d / ACTIONS_FILE, C.ACTIONS_HEAD)
    for f in actions.schema:
        if f.name not in C.RESERVED_COLUMNS and not f.type.equals(pa.float64()):
            raise InputFileError(f"{d / ACTIONS_FILE}: joint column {f.name} is {f.type}, expected double")
    if summary.tables:
        now = digests(d, [n for n in summary.tables if (d / n).is_file()])
        changed = sorted(n for n, h in summary.tables.items() if now.get(n) != h)
        if changed:
            raise InputFileError(f"{d}: {', '.join(changed)} do(es) not belong to its {SUMMARY} (changed after "
                                 "extract wrote it, or a mixed copy); run `pipeline extract` again")
    return obs, actions, summary


def read_markers(directory: Path) -> pa.Table | None:
    path = Path(directory) / MARKERS_FILE
    return read_table(path, C.MARKERS) if path.is_file() else None


def read_extracted(directory: Path) -> tuple[Dataset, C.ExtractSummary]:
    """The extraction as a `Dataset` (and its summary, for the part order and provenance)."""
    d = Path(directory)
    obs, actions, summary = read_extracted_tables(d)
    if obs.num_rows == 0:
        raise InputFileError(f"{d / OBSERVATIONS_FILE} has no observations")
    seen = set(obs.column("part").to_pylist())
    never = [p for p in summary.parts if p not in seen]
    if never:
        raise InputFileError(f"{d}: body part {never[0]} is never observed; record a log in which it is visible "
                             "(or leave it out of the fiducial layout)")
    return dataset_from_tables(obs, actions, summary.parts, source=str(d)), summary


def step_times(directory: Path) -> np.ndarray:
    """``(n,)`` log time (ns) of each step of an extraction."""
    return read_table(Path(directory) / ACTIONS_FILE, C.ACTIONS_HEAD).column("t_ns").to_numpy()
