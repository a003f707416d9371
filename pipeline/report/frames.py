"""Camera frames for the report: what perception found, drawn onto the frame with OpenCV.

Pure: an image, the camera intrinsics and what extract found in it (marker corners from
``markers.parquet``, part poses from ``observations.parquet``) in, PNG bytes out; nothing is detected
again. The frame is cropped to the markers
and scaled up; markers are outlined (`cv2.aruco.drawDetectedMarkers`), every posed part gets its
axes (`cv2.drawFrameAxes`: x red, y green, z blue) and its name.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AnnotatedFrame:
    png: bytes
    width: int
    height: int
    markers: int  # markers detected
    parts: tuple[str, ...]  # parts posed, in layout order
    crop: tuple[int, int, int, int]  # (x0, y0, w, h) of the source frame shown


def crop_box(points: np.ndarray, width: int, height: int, *, margin: float = 0.15, pad_px: float = 24.0
             ) -> tuple[int, int, int, int]:
    """``(x0, y0, w, h)``: the region around ``points (n, 2)`` px with a margin, at the image's aspect
    ratio, inside the image (the whole image when there are no points)."""
    if len(points) == 0:
        return 0, 0, width, height
    lo, hi = points.min(axis=0), points.max(axis=0)
    size = (hi - lo) * (1 + 2 * margin) + 2 * pad_px
    aspect = width / height
    w = max(size[0], size[1] * aspect, width / 4)
    w = min(w, width)
    h = min(w / aspect, height)
    w = h * aspect
    centre = (lo + hi) / 2
    x0 = int(round(np.clip(centre[0] - w / 2, 0, width - w)))
    y0 = int(round(np.clip(centre[1] - h / 2, 0, height - h)))
    return x0, y0, int(round(w)), int(round(h))


def annotate_frame(bgr: np.ndarray, K: np.ndarray, dist: np.ndarray | None, markers: Sequence[np.ndarray],
                   poses: Sequence[tuple[str, np.ndarray]], *, axis_length_m: float = 0.06,
                   out_width: int = 640) -> AnnotatedFrame:
    """Draw the markers found (corners ``(4, 2)`` px each) and the parts posed (name, cam_from_part
    ``(4, 4)``) onto a ``(h, w, 3)`` uint8 BGR frame, cropped to the arm and scaled to `out_width`
    (the intrinsics follow the crop and the scale)."""
    height, width = bgr.shape[:2]
    corners = np.concatenate([np.asarray(m, dtype=np.float64).reshape(4, 2) for m in markers]) if len(markers) \
        else np.zeros((0, 2))
    x0, y0, w, h = crop_box(corners, width, height)
    scale = out_width / w
    out = cv2.resize(bgr[y0:y0 + h, x0:x0 + w], (out_width, int(round(h * scale))), interpolation=cv2.INTER_CUBIC)
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    K_out = np.diag([scale, scale, 1.0]) @ np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ K
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    if len(markers):
        quads = [((np.asarray(m, dtype=np.float64).reshape(1, 4, 2) - [x0, y0]) * scale).astype(np.float32)
                 for m in markers]
        cv2.aruco.drawDetectedMarkers(out, quads, None, borderColor=(0, 200, 255))
    for part, cam_from_part in poses:
        rvec, _ = cv2.Rodrigues(np.asarray(cam_from_part[:3, :3], dtype=np.float64))
        tvec = np.asarray(cam_from_part[:3, 3], dtype=np.float64)
        cv2.drawFrameAxes(out, K_out, d, rvec, tvec, axis_length_m, 2)
        origin, _ = cv2.projectPoints(np.zeros((1, 3)), rvec, tvec, K_out, d)
        u, v = (int(round(c)) for c in origin.reshape(2))
        for colour, thickness in (((255, 255, 255), 4), ((30, 30, 30), 1)):
            cv2.putText(out, part, (u + 8, v - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, thickness, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", out, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise RuntimeError("OpenCV could not encode a PNG")
    return AnnotatedFrame(png.tobytes(), out.shape[1], out.shape[0], len(markers), tuple(p for p, _ in poses),
                          (x0, y0, w, h))
