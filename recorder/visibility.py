"""How visible a recorded log's fiducials are: plain OpenCV ArUco detection against ground truth.

A dataset check (the paper's Table 1 reports per-part visibility), not the pipeline's perception.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import LogFormatError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.transforms import matrix_from_pose, poses_from_tf


@dataclass(frozen=True)
class Visibility:
    frames: int
    rate: dict[str, float]  # per part: fraction of frames with at least one of its markers detected
    corner_offsets_px: np.ndarray
    """``(n, 2)`` detected minus projected corner (u, v): their mean is a principal point's error (the
    detector's inward bias cancels over a marker's four corners)"""

    @property
    def corner_errors_px(self) -> np.ndarray:
        """``(n,)`` distance of each detected corner to its ground-truth projection."""
        return np.linalg.norm(self.corner_offsets_px, axis=1)

    @property
    def mean_rate(self) -> float:
        return float(np.mean(list(self.rate.values())))


def marker_visibility(path: Path) -> Visibility:
    reader = L.LogReader(path)
    layout = reader.header().json_attachment(C.ATTACHMENT_FIDUCIALS)
    if layout is None:
        raise LogFormatError(f"{path} has no {C.ATTACHMENT_FIDUCIALS} attachment: record it with the recorder")
    markers = {}
    for part in layout["parts"]:
        for m in part["markers"]:
            pose = matrix_from_pose(m["part_from_marker"]["t"], m["part_from_marker"]["q"])
            markers[m["id"]] = (part["name"], pose, m["size"])
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, layout["dictionary"]))
    detector = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters())
    k: np.ndarray | None = None
    truth: dict[str, np.ndarray] = {}
    frames = 0
    seen = {p["name"]: 0 for p in layout["parts"]}
    offsets: list[np.ndarray] = []
    for m in reader.messages([C.TOPIC_CAMERA_INFO, C.TOPIC_GROUND_TRUTH, C.TOPIC_IMAGE]):
        if m.topic == C.TOPIC_CAMERA_INFO:
            k = np.array(m.message.k).reshape(3, 3)
        elif m.topic == C.TOPIC_GROUND_TRUTH:
            truth = poses_from_tf(m.message)
        else:
            gray = cv2.imdecode(np.frombuffer(m.message.data, np.uint8), cv2.IMREAD_GRAYSCALE)
            if gray is None or k is None:
                continue
            frames += 1
            corners, ids, _ = detector.detectMarkers(gray)
            here = set()
            for c, marker_id in zip(corners, [] if ids is None else ids.ravel()):
                if marker_id not in markers:
                    continue
                part, part_from_marker, size = markers[marker_id]
                here.add(part)
                h = size / 2
                corners3d = np.array([[-h, h, 0, 1], [h, h, 0, 1], [h, -h, 0, 1], [-h, -h, 0, 1]]).T
                p = k @ (truth[part] @ part_from_marker @ corners3d)[:3]
                offsets.append(c[0] - (p[:2] / p[2]).T)
            for part in here:
                seen[part] += 1
    rate = {p: n / max(frames, 1) for p, n in seen.items()}
    return Visibility(frames, rate, np.concatenate(offsets) if offsets else np.zeros((0, 2)))
