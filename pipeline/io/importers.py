"""Importers: real measurement sets in other formats, into the `extract` stage's two tables.

`import_csv` reads a plain CSV of joint values and marker positions (motion capture, a tracker):
positions without orientation, one part per marker.

`import_measurements` reads the YAML form of ROS-Industrial's ``industrial_calibration``
measurements: entries keyed by a Unix timestamp, each with ``target_joints`` (radians),
``camera_joints`` (must be empty: a static camera) and ``pose``, the measured camera-to-target
pose (``x, y, z`` metres, ``qx, qy, qz, qw``).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import yaml

from pipeline.errors import ConfigError, InputFileError
from pipeline.io import contracts as C
from pipeline.io.extracted import ExtractResult
from pipeline.io.files import file_digest, read_bytes
from pipeline.transforms import MAX_POSE_DISTANCE_M


def import_measurements(path: Path, *, part: str = "target", joint_names: list[str] | None = None) -> ExtractResult:
    if path.is_dir():
        raise InputFileError(f"{path} is a directory, expected a measurements YAML file")
    try:
        data = yaml.safe_load(read_bytes(path, what="measurements YAML file").decode("utf-8"))
    except UnicodeDecodeError:
        raise InputFileError(f"{path} is not a text (YAML) file") from None
    except (yaml.YAMLError, RecursionError):
        raise InputFileError(f"{path} is not valid YAML") from None
    if not isinstance(data, dict) or not data:
        raise InputFileError(f"{path}: expected a mapping of timestamp -> measurement")
    entries = []
    for key, entry in data.items():
        try:
            stamp = float(key)
        except (TypeError, ValueError):
            raise InputFileError(f"{path}: key {key!r} is not a timestamp") from None
        entries.append((stamp, str(key), entry))
    entries.sort()
    n_joints = None
    rows: dict[str, list[Any]] = {f.name: [] for f in C.OBSERVATIONS}
    actions: list[list[float]] = []
    steps, stamps = [], []
    for step, (stamp, key, entry) in enumerate(entries):
        where = f"{path}[{key}]"
        if not isinstance(entry, dict) or "pose" not in entry or "target_joints" not in entry:
            raise InputFileError(f"{where}: expected keys 'pose' and 'target_joints'")
        if entry.get("camera_joints"):
            raise InputFileError(f"{where}: camera_joints is not empty; only a static camera is supported")
        joints = entry["target_joints"]
        if not isinstance(joints, list) or not all(isinstance(v, (int, float)) for v in joints):
            raise InputFileError(f"{where}.target_joints: expected a list of numbers")
        if n_joints is None:
            n_joints = len(joints)
        elif len(joints) != n_joints:
            raise InputFileError(f"{where}.target_joints: {len(joints)} values, earlier entries had {n_joints}")
        pose = entry["pose"]
        try:
            values = [float(pose[k]) for k in ("x", "y", "z", "qx", "qy", "qz", "qw")]
        except (KeyError, TypeError, ValueError):
            raise InputFileError(f"{where}.pose: expected numbers x, y, z, qx, qy, qz, qw") from None
        if not all(math.isfinite(v) for v in values + [float(v) for v in joints]):
            raise InputFileError(f"{where}: non-finite value")
        q = np.array(values[3:])
        if np.linalg.norm(q) < 1e-9:
            raise InputFileError(f"{where}.pose: the quaternion (qx, qy, qz, qw) is zero")
        q = q / np.linalg.norm(q)
        if q[3] < 0:
            q = -q
        t_ns = int(round(stamp * 1e9))
        for name, value in zip(("step", "t_ns", "part", "tx", "ty", "tz", "qx", "qy", "qz", "qw",
                                "n_markers", "reprojection_px", "sigma_t_m", "sigma_r_rad"),
                               (step, t_ns, part, *values[:3], *q, 0, math.nan, math.nan, math.nan)):
            rows[name].append(value)
        actions.append([float(v) for v in joints])
        steps.append(step)
        stamps.append(t_ns)
    assert n_joints is not None
    names = joint_names or [f"joint_{i + 1}" for i in range(n_joints)]
    if len(names) != n_joints:
        raise ConfigError(f"--joint-names gives {len(names)} names for {n_joints} joints")
    if len(set(names)) != len(names):
        raise ConfigError(f"--joint-names has a repeated name: {', '.join(names)}")
    bad = [n for n in names if n in C.RESERVED_COLUMNS or n == ""]
    if bad:
        raise ConfigError(f"joint name {bad[0]!r} clashes with a reserved column ({', '.join(C.RESERVED_COLUMNS)})")
    observations = pa.table({f.name: pa.array(rows[f.name], type=f.type) for f in C.OBSERVATIONS},
                            schema=C.OBSERVATIONS)
    a = np.array(actions)
    schema = C.actions_schema(names)
    columns = {"step": pa.array(steps, pa.int64()), "t_ns": pa.array(stamps, pa.int64())}
    columns.update({n: pa.array(a[:, i], pa.float64()) for i, n in enumerate(names)})
    summary = C.ExtractSummary(
        provenance=C.Provenance(stage="import-measurements", input=str(path), input_sha256=file_digest(path),
                                params={"part": part, "joint_names": names}),
        source="measurements", frames_read=len(entries), steps=len(entries), truncated=False, joints=names,
        parts=[part], detection_rate={part: 1.0})
    return ExtractResult(observations, pa.table(columns, schema=schema), summary)


# --- plain CSV: joint columns, then x, y, z per marker ---------------------------------------------
#: length units of a CSV's positions, in metres
CSV_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
_AXIS_SEPARATORS = " _.-:/"


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return cell.strip().lower() in ("", "nan")
    return True


def _triple_prefix(names: list[str], k: int) -> str | None:
    """The marker name of columns ``k, k+1, k+2`` if they are named ``<name>x, <name>y, <name>z``
    (any separator, any case; the name may be empty); else None."""
    if k + 3 > len(names):
        return None
    heads = []
    for name, axis in zip(names[k:k + 3], "xyz"):
        n = name.strip()
        if not n or n[-1].lower() != axis:
            return None
        heads.append(n[:-1].rstrip(_AXIS_SEPARATORS))
    return heads[0] if heads[0] == heads[1] == heads[2] else None


def import_csv(path: Path, *, joints: int | None = None, parts: list[str] | None = None,
               joint_names: list[str] | None = None, time_column: str | None = None, unit: str = "m",
               delimiter: str = ",") -> ExtractResult:
    """A plain CSV of motion-capture or tracker positions as an extraction: one row per step, the
    joint values (rad, or m for a prismatic joint), then ``x, y, z`` of each marker (several markers
    per row: several parts), each a position without orientation (`pipeline.io.contracts`'
    OBSERVATIONS: NaN quaternion). An empty or NaN triple is a marker not seen at that step.

    A first row with a cell that is not a number is a header: it names the joints, and the markers by
    their ``<name>_x, <name>_y, <name>_z`` columns (`joints`, the number of joint columns, is then the
    number before the first such triple unless given). `time_column` (a header name, or a 1-based
    column number) holds the time in seconds (default: none, the row number is the time); `unit` the
    positions' unit (m, cm or mm); `parts` and `joint_names` name markers and joints (they win over
    the header). Every problem is an `InputFileError` (or `ConfigError`) naming the row and column."""
    import csv
    import io

    if path.is_dir():
        raise InputFileError(f"{path} is a directory, expected a CSV file")
    if unit not in CSV_UNITS:
        raise ConfigError(f"--unit must be one of {', '.join(CSV_UNITS)}, got {unit!r}")
    try:
        text = read_bytes(path, what="CSV file").decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputFileError(f"{path} is not a text (CSV) file") from None
    try:
        table = [r for r in csv.reader(io.StringIO(text), delimiter=delimiter) if any(c.strip() for c in r)]
    except csv.Error as exc:
        raise InputFileError(f"{path} is not a CSV file ({exc})") from None
    if not table:
        raise InputFileError(f"{path} holds no rows")
    width = len(table[0])
    header = None if all(_is_number(c) for c in table[0]) else [c.strip() for c in table[0]]
    body = table[1:] if header is not None else table
    if not body:
        raise InputFileError(f"{path} has a header but no rows of values")
    for i, r in enumerate(body):
        if len(r) != width:
            raise InputFileError(f"{path}: row {i + 1 + (header is not None)} has {len(r)} columns, the first row "
                                 f"{width}")
    columns = list(range(width))
    time_index = None
    if time_column is not None:
        if header is not None and time_column in header:
            time_index = header.index(time_column)
        elif time_column.isdigit() and 1 <= int(time_column) <= width:
            time_index = int(time_column) - 1
        else:
            named = f"; the header has {', '.join(header[:8])}" if header else ""
            raise ConfigError(f"--time-column {time_column!r} is neither a column of {path} (1..{width}) nor a "
                              f"header name{named}")
        columns.remove(time_index)
    names = [header[c] for c in columns] if header is not None else None
    if joints is None:
        if names is None:
            raise ConfigError(f"{path} has no header: give --joints N (the number of joint columns before the "
                              "x, y, z columns)")
        joints = next((k for k in range(len(names)) if _triple_prefix(names, k) is not None), None)
        if joints is None:
            raise InputFileError(f"{path}: no columns named like <marker>_x, <marker>_y, <marker>_z in the header "
                                 f"({', '.join(names[:8])}); give --joints N")
    if joints < 1 or joints >= len(columns) or (len(columns) - joints) % 3:
        raise ConfigError(f"{path}: {len(columns)} value columns cannot be {joints} joint(s) followed by x, y, z "
                          "per marker; check --joints (and --time-column)")
    n_markers = (len(columns) - joints) // 3
    j_names = joint_names or ([names[k] for k in range(joints)] if names is not None else
                              [f"joint_{i + 1}" for i in range(joints)])
    if names is not None and parts is None:
        prefixes = [_triple_prefix(names, joints + 3 * i) for i in range(n_markers)]
        parts = [p if p else f"marker_{i + 1}" for i, p in enumerate(prefixes)]
    p_names = parts or [f"marker_{i + 1}" for i in range(n_markers)]
    if len(j_names) != joints:
        raise ConfigError(f"--joint-names gives {len(j_names)} names for {joints} joint columns")
    if len(p_names) != n_markers:
        raise ConfigError(f"--parts gives {len(p_names)} names for {n_markers} markers (x, y, z column triples)")
    _check_names(j_names, "joint")
    _check_names(p_names, "part")
    scale = CSV_UNITS[unit]
    line0 = 1 + (header is not None)

    def value(r: list[str], i: int, c: int) -> float:
        cell = r[c].strip()
        if cell == "":
            return math.nan
        try:
            return float(cell)
        except ValueError:
            column = f"'{header[c]}'" if header is not None else str(c + 1)
            raise InputFileError(f"{path}: row {line0 + i}, column {column}: {cell[:20]!r} is not a number") from None

    rows: dict[str, list[Any]] = {f.name: [] for f in C.OBSERVATIONS}
    actions, stamps = [], []
    last = -math.inf
    for i, r in enumerate(body):
        t = value(r, i, time_index) if time_index is not None else float(i)
        if not math.isfinite(t) or t <= last:
            raise InputFileError(f"{path}: row {line0 + i}: time {t} is not finite or does not increase")
        last = t
        q = [value(r, i, columns[k]) for k in range(joints)]
        bad = [j_names[k] for k, v in enumerate(q) if not math.isfinite(v)]
        if bad:
            raise InputFileError(f"{path}: row {line0 + i}: joint {bad[0]} is not a finite number (every row needs "
                                 "its joint values)")
        t_ns = int(round(t * 1e9))
        for m, part in enumerate(p_names):
            xyz = [value(r, i, columns[joints + 3 * m + a]) * scale for a in range(3)]
            finite = [math.isfinite(v) for v in xyz]
            if not any(finite):
                continue  # not seen at this step
            if not all(finite):
                raise InputFileError(f"{path}: row {line0 + i}: marker {part} has {sum(finite)} of its x, y, z "
                                     "(all three, or none for a marker not seen)")
            if math.sqrt(sum(v * v for v in xyz)) > MAX_POSE_DISTANCE_M:
                raise InputFileError(f"{path}: row {line0 + i}: marker {part} lies {math.dist(xyz, (0, 0, 0)):.3g} m "
                                     f"from the origin; are the positions in {unit}? (--unit)")
            for name, v in zip(("step", "t_ns", "part", "tx", "ty", "tz", "qx", "qy", "qz", "qw", "n_markers",
                                "reprojection_px", "sigma_t_m", "sigma_r_rad"),
                               (i, t_ns, part, *xyz, math.nan, math.nan, math.nan, math.nan, 0, math.nan, math.nan,
                                math.nan)):
                rows[name].append(v)
        actions.append(q)
        stamps.append(t_ns)
    if not rows["part"]:
        raise InputFileError(f"{path}: no marker has a position in any row")
    counts = {p: rows["part"].count(p) for p in p_names}
    never = [p for p, c in counts.items() if c == 0]
    if never:
        raise InputFileError(f"{path}: marker {never[0]} has no position in any row")
    observations = pa.table({f.name: pa.array(rows[f.name], type=f.type) for f in C.OBSERVATIONS},
                            schema=C.OBSERVATIONS)
    a = np.array(actions)
    columns_out = {"step": pa.array(np.arange(len(body)), pa.int64()), "t_ns": pa.array(stamps, pa.int64())}
    columns_out.update({n: pa.array(a[:, k], pa.float64()) for k, n in enumerate(j_names)})
    summary = C.ExtractSummary(
        provenance=C.Provenance(stage="import-measurements", input=str(path), input_sha256=file_digest(path),
                                params={"format": "csv", "joints": joints, "parts": p_names, "joint_names": j_names,
                                        "time_column": time_column, "unit": unit}),
        source="measurements", frames_read=len(body), steps=len(body), truncated=False, joints=j_names,
        parts=p_names, detection_rate={p: counts[p] / len(body) for p in p_names})
    return ExtractResult(observations, pa.table(columns_out, schema=C.actions_schema(j_names)), summary)


def _check_names(names: list[str], what: str) -> None:
    from pipeline.transforms import CAMERA_FRAME

    if len(set(names)) != len(names):
        raise ConfigError(f"{what} names must be distinct: {', '.join(names)}")
    bad = [n for n in names if not n.strip() or n in C.RESERVED_COLUMNS or n == CAMERA_FRAME]
    if bad:
        raise ConfigError(f"{what} name {bad[0]!r} is empty or reserved ({', '.join(C.RESERVED_COLUMNS)}, "
                          f"{CAMERA_FRAME})")
