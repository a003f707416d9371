"""``annotations.mcap``: what `detect` found, as an MCAP file that Foxglove opens beside the input log.

Every message is stamped with the log time of the step it belongs to (the input log's own clock), so
the two files play back together. ROS 2 (CDR) messages of standard types, like the log:

- ``/tf`` (``tf2_msgs/msg/TFMessage``): per step the learned tree as frames ``predicted/<part>``,
  each under its parent in the tree (the root's children under ``camera_optical``), with the pose
  the tree in use predicts from the step's actions; the recorded log's ``/tf`` places
  ``camera_optical`` in the world, so the predicted parts appear beside the real arm;
- ``/detect/markers`` (``visualization_msgs/msg/MarkerArray``): the tree's edges as lines between
  the predicted parts, green while valid, red and labelled while failing;
- ``/detect/events`` (``std_msgs/msg/String``): an `EventDoc` as JSON whenever an event is opened or
  changes (a replacement, the recovery);
- ``/detect/log`` (``rcl_interfaces/msg/Log``): the same in words, for Foxglove's Log panel;
- ``/detect/status`` (``std_msgs/msg/String``): per step a JSON object (tree valid, tree id,
  end-effector error);
- ``/detect/end_effector_error`` (``std_msgs/msg/Float64``): per step the tree's end-effector
  prediction error (m, NaN where the end-effector was not seen), for the Plot panel.

The file is written to a temporary name beside its place and renamed when complete.
"""
from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.transforms import CAMERA_FRAME, invert, transform_to_ros

#: rcl_interfaces/msg/Log levels
INFO, WARN = 20, 30
MARKER_LINE_LIST, MARKER_TEXT = 5, 9
VALID_RGBA = (0.1, 0.8, 0.2, 0.9)
FAILING_RGBA = (0.95, 0.1, 0.1, 1.0)


def predicted_frame(part: str) -> str:
    return CAMERA_FRAME if part == CAMERA_FRAME else f"{C.PREDICTED_FRAME_PREFIX}{part}"


@dataclass(frozen=True)
class TreeEdgeState:
    """One edge of the tree in use at a step: ``parent -> child`` and its verdict."""

    label: str
    parent: str
    child: str
    valid: bool


class AnnotationWriter:
    """Writes ``annotations.mcap`` step by step (chunk by chunk: memory stays flat in log length)."""

    def __init__(self, path: Path, *, chunk_steps: int = 50) -> None:
        self.path = Path(path)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._writer = L.LogWriter(self._tmp, force=True)
        self._writer.add_metadata("annotations", {"writer": "pipeline detect --annotations",
                                                  "frames": f"{C.PREDICTED_FRAME_PREFIX}<part> under "
                                                            f"{CAMERA_FRAME}"})
        self._chunk_steps = chunk_steps
        self._steps = 0
        self._shown: set[int] = set()  # marker ids on screen (deleted when their edge leaves the tree)

    def step(self, t_ns: int, step: int, cam_from_part: Mapping[str, np.ndarray],
             edges: Sequence[TreeEdgeState], status: Mapping[str, Any]) -> None:
        """One step: the predicted parts (`cam_from_part`, empty while the monitor is learning), the
        tree's edges and the step's status (JSON-able values)."""
        w = self._writer
        if cam_from_part:
            transforms = []
            for e in edges:
                if (e.parent not in cam_from_part and e.parent != CAMERA_FRAME) or e.child not in cam_from_part:
                    continue
                cam_from_parent = np.eye(4) if e.parent == CAMERA_FRAME else cam_from_part[e.parent]
                transforms.append({"header": L.header(t_ns, predicted_frame(e.parent)),
                                   "child_frame_id": predicted_frame(e.child),
                                   "transform": transform_to_ros(invert(cam_from_parent) @ cam_from_part[e.child])})
            w.write(C.TOPIC_TF, C.TYPE_TF, {"transforms": transforms}, t_ns)
            w.write(C.TOPIC_DETECT_MARKERS, C.TYPE_MARKER_ARRAY, {"markers": self._markers(t_ns, cam_from_part, edges)},
                    t_ns)
        clean = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in status.items()}
        w.write(C.TOPIC_DETECT_STATUS, C.TYPE_STRING, {"data": json.dumps({"step": step, **clean})}, t_ns)
        ee = status.get("end_effector_error_t")
        w.write(C.TOPIC_DETECT_EE_ERROR, C.TYPE_FLOAT64, {"data": float("nan") if ee is None else float(ee)}, t_ns)
        self._steps += 1
        if self._steps % self._chunk_steps == 0:
            w.flush()

    def _markers(self, t_ns: int, cam_from_part: Mapping[str, np.ndarray],
                 edges: Sequence[TreeEdgeState]) -> list[dict[str, Any]]:
        def position(part: str) -> dict[str, float]:
            p = np.zeros(3) if part == CAMERA_FRAME else cam_from_part[part][:3, 3]
            return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}

        def marker(mid: int, kind: int, **fields: Any) -> dict[str, Any]:
            return {"header": L.header(t_ns, CAMERA_FRAME), "ns": "tree", "id": mid, "type": kind, "action": 0,
                    "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                             "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                    "frame_locked": False, **fields}

        out = []
        shown: set[int] = set()
        lines, colors = [], []
        for e in edges:
            if e.child not in cam_from_part or (e.parent != CAMERA_FRAME and e.parent not in cam_from_part):
                continue
            rgba = dict(zip("rgba", VALID_RGBA if e.valid else FAILING_RGBA))
            lines += [position(e.parent), position(e.child)]
            colors += [rgba, rgba]
        out.append(marker(0, MARKER_LINE_LIST, scale={"x": 0.012, "y": 0.0, "z": 0.0},
                          color=dict(zip("rgba", VALID_RGBA)), points=lines, colors=colors))
        shown.add(0)
        for k, e in enumerate(edges):
            if e.valid or e.child not in cam_from_part:
                continue
            a, b = position(e.parent), position(e.child)
            mid = 1 + k
            out.append(marker(mid, MARKER_TEXT, scale={"x": 0.0, "y": 0.0, "z": 0.05},
                              color=dict(zip("rgba", FAILING_RGBA)), text=f"failing: {e.label}",
                              pose={"position": {c: (a[c] + b[c]) / 2 for c in "xyz"},
                                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}))
            shown.add(mid)
        for mid in sorted(self._shown - shown):  # a label whose edge is valid again, or gone
            out.append({**marker(mid, MARKER_TEXT), "action": 2})
        self._shown = shown
        return out

    def event(self, t_ns: int, event: C.EventDoc, text: str) -> None:
        """An event opened or changed at this step, as JSON and as a log line."""
        self._writer.write(C.TOPIC_DETECT_EVENTS, C.TYPE_STRING, {"data": event.model_dump_json()}, t_ns)
        level = INFO if event.recovered_step is not None else WARN
        self._writer.write(C.TOPIC_DETECT_LOG, C.TYPE_ROS_LOG, {
            "stamp": L.stamp_from_ns(t_ns), "level": level, "name": "detect", "msg": text, "file": "",
            "function": "", "line": 0}, t_ns)

    def close(self) -> None:
        """Finish the file and move it into place."""
        self._writer.close()
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        self._writer.close()
        self._tmp.unlink(missing_ok=True)
