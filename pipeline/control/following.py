"""Following a trajectory with a body schema: a part's pose in any frame, and the control error of a
following log (``recorder follow``) against its ground truth."""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from pipeline.errors import LogFormatError
from pipeline.transforms import CAMERA_FRAME, invert


def frame_from_part(cam_from: Mapping[str, np.ndarray], frame: str, part: str) -> np.ndarray | None:
    """`part`'s pose in `frame` from camera-frame poses by name (the camera's own: the identity);
    None if either is missing."""
    if part not in cam_from or (frame != CAMERA_FRAME and frame not in cam_from):
        return None
    return cam_from[part] if frame == CAMERA_FRAME else invert(cam_from[frame]) @ cam_from[part]


def control_errors(records: Sequence[tuple[int, Mapping[str, Any]]], truth: Mapping[int, Mapping[str, np.ndarray]],
                   *, source: str) -> dict[str, Any]:
    """Per waypoint, the ground-truth distance of the steered part to the target (the last attempt at
    each waypoint), and the statistics over the waypoints (m). `records`: ``(t_ns, waypoint record)``
    in log order; `truth`: ground-truth camera-frame poses by log time; `source` names the log."""
    if not records:
        raise LogFormatError(f"{source} has no waypoint records: it is not a following log "
                             "(record one with `recorder follow`)")
    last: dict[int, tuple[int, Mapping[str, Any]]] = {}
    try:
        for t_ns, r in records:
            last[int(r["waypoint"])] = (t_ns, r)
        rows = []
        for w in sorted(last):
            t_ns, r = last[w]
            pose = frame_from_part(truth.get(t_ns, {}), r["frame"], r["part"])
            if pose is None:
                raise LogFormatError(f"{source}: no ground truth of {r['part']} at waypoint {w}; control error needs a "
                                     "simulated log with /fiducials/ground_truth")
            target = np.asarray(r["target"], dtype=np.float64)
            rows.append({"waypoint": w, "step": r["step"], "attempts": r["attempt"] + 1, "converged": r["converged"],
                         "error_m": float(np.linalg.norm(pose[:3, 3] - target)),
                         "predicted_error_m": float(np.linalg.norm(np.asarray(r["predicted"]) - pose[:3, 3])),
                         "ik_error_m": r["ik_error_m"]})
    except (KeyError, TypeError, ValueError) as exc:
        raise LogFormatError(f"{source}: a waypoint record is incomplete ({type(exc).__name__}: {exc})") from None
    e = np.array([r["error_m"] for r in rows])
    first = last[min(last)][1]
    return {"log": source, "part": first["part"], "frame": first["frame"],
            "waypoints": len(rows), "converged": int(sum(bool(r["converged"]) for r in rows)),
            "mean_m": float(e.mean()), "std_m": float(e.std()), "median_m": float(np.median(e)),
            "max_m": float(e.max()), "rows": rows}
