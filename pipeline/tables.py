"""The tables stages exchange: pyarrow schemas defined once, checked on write and on read.

Writes are atomic (a temporary file in the same directory, then rename): an interrupted run
never leaves a half-written table that a later stage would read.
"""
from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from .errors import InputFileError, OutputError

RESERVED_COLUMNS = ("step", "t_ns")

#: one row per (step, observed body part); the pose is cam_from_part in `camera_optical`
OBSERVATIONS = pa.schema([
    ("step", pa.int64()), ("t_ns", pa.int64()), ("part", pa.string()),
    ("tx", pa.float64()), ("ty", pa.float64()), ("tz", pa.float64()),
    ("qx", pa.float64()), ("qy", pa.float64()), ("qz", pa.float64()), ("qw", pa.float64()),
    ("n_markers", pa.int32()),  # markers fused into this pose (0: given as a pose by the log)
    ("reprojection_px", pa.float64()),  # RMS reprojection error of the fused PnP (NaN: not from images)
])


def actions_schema(joints: Iterable[str]) -> pa.Schema:
    """One row per step: ``step``, ``t_ns`` and the requested angle (rad) of each commanded joint."""
    return pa.schema([("step", pa.int64()), ("t_ns", pa.int64())] + [(j, pa.float64()) for j in joints])


def write_table(path: Path, table: pa.Table, schema: pa.Schema) -> None:
    if not table.schema.equals(schema):
        raise AssertionError(f"table for {path.name} does not match its schema:\n{table.schema}\nvs\n{schema}")
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))


def write_json(path: Path, data: Any) -> None:
    text = json.dumps(data, indent=1, sort_keys=False) + "\n"
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def atomic_write(path: Path, write: Any) -> None:
    """Call ``write(tmp_path)`` on a temporary file beside `path`, then rename it into place."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp makes 0600; outputs are ordinary files
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_json(path: Path, *, missing: str) -> Any:
    """A JSON file; `missing` is the error message when it does not exist."""
    if not path.is_file():
        raise InputFileError(missing)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputFileError(f"{path} is not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"cannot read {path}: {exc}") from None


def read_table(path: Path, required: pa.Schema) -> pa.Table:
    """Read a Parquet table and check that it has the required columns with their types."""
    if not path.is_file():
        raise InputFileError(f"{path}: no such table")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputFileError(f"{path} is not a readable Parquet table: {exc}") from None
    missing = [f.name for f in required if f.name not in table.schema.names]
    if missing:
        raise InputFileError(f"{path} lacks column(s) {', '.join(missing)}")
    for f in required:
        if not table.schema.field(f.name).type.equals(f.type):
            raise InputFileError(f"{path}: column {f.name} is {table.schema.field(f.name).type}, expected {f.type}")
    return table
