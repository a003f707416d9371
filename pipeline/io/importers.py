"""Importers: real measurement sets in other formats, into the `extract` stage's two tables.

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
