"""Stage `control`: joint angles for a target from a learned body schema, and the control error of
a following log (``recorder follow``) against its ground truth."""
from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from . import logs as L
from .errors import InputFileError, LogFormatError
from .schema import BodySchema
from .transforms import invert, poses_from_tf


def load_schema(directory: Path) -> BodySchema:
    """The body schema in `directory`: a ``schema.json`` (`pipeline select`, `pipeline analytic`)
    or a monitor state (``pipeline detect --state``; its current tree)."""
    from .monitor import STATE_JSON, Monitor

    if not directory.is_dir():
        raise InputFileError(f"{directory}: no such directory; expected a schema (pipeline select) or a monitor state")
    if (directory / "schema.json").is_file():
        return BodySchema.load(directory)
    if (directory / STATE_JSON).is_file():
        return Monitor.load(directory).current_schema()
    raise InputFileError(f"{directory} has neither schema.json nor {STATE_JSON}; run `pipeline select` or "
                         "`pipeline detect --state` into it first")


def frame_from_part(cam_from: Mapping[str, np.ndarray], frame: str, part: str) -> np.ndarray | None:
    """`part`'s pose in `frame` from camera-frame poses by name (the camera's own: the identity);
    None if either is missing."""
    if part not in cam_from or (frame != L.CAMERA_FRAME and frame not in cam_from):
        return None
    return cam_from[part] if frame == L.CAMERA_FRAME else invert(cam_from[frame]) @ cam_from[part]


def control_error(log: Path) -> dict[str, Any]:
    """Per waypoint of a following log, the ground-truth distance of the steered part to the target
    (the last attempt at each waypoint), and the statistics over the waypoints (m)."""
    reader = L.open_log(log)
    records = []
    truth: dict[int, dict[str, np.ndarray]] = {}
    for m in reader.messages([L.TOPIC_WAYPOINTS, L.TOPIC_GROUND_TRUTH]):
        if m.topic == L.TOPIC_WAYPOINTS:
            try:
                records.append((m.log_time_ns, json.loads(m.message.data)))
            except (json.JSONDecodeError, AttributeError):
                raise LogFormatError(f"{log}: a {L.TOPIC_WAYPOINTS} message is not a JSON record") from None
        else:
            truth[m.log_time_ns] = poses_from_tf(m.message)
    if not records:
        raise LogFormatError(f"{log} has no {L.TOPIC_WAYPOINTS} messages: it is not a following log "
                             "(record one with `recorder follow`)")
    last: dict[int, tuple[int, dict[str, Any]]] = {}
    for t_ns, r in records:
        last[int(r["waypoint"])] = (t_ns, r)
    rows = []
    for w in sorted(last):
        t_ns, r = last[w]
        pose = frame_from_part(truth.get(t_ns, {}), r["frame"], r["part"])
        if pose is None:
            raise LogFormatError(f"{log}: no ground truth of {r['part']} at waypoint {w}; control error needs a "
                                 "simulated log with /fiducials/ground_truth")
        target = np.asarray(r["target"], dtype=np.float64)
        rows.append({"waypoint": w, "step": r["step"], "attempts": r["attempt"] + 1, "converged": r["converged"],
                     "error_m": float(np.linalg.norm(pose[:3, 3] - target)),
                     "predicted_error_m": float(np.linalg.norm(np.asarray(r["predicted"]) - pose[:3, 3])),
                     "ik_error_m": r["ik_error_m"]})
    e = np.array([r["error_m"] for r in rows])
    return {"log": str(log), "part": last[min(last)][1]["part"], "frame": last[min(last)][1]["frame"],
            "waypoints": len(rows), "converged": int(sum(bool(r["converged"]) for r in rows)),
            "mean_m": float(e.mean()), "std_m": float(e.std()), "median_m": float(np.median(e)),
            "max_m": float(e.max()), "rows": rows}
