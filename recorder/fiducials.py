"""Fiducial geometry: marker frames on parts, textures and quad meshes to render them.

Marker frame (OpenCV ArUco convention): origin at the centre of the black square, x to the
right and y up in the marker image, z out of the face.  Its corners, in ArUco's order, are
top-left, top-right, bottom-right, bottom-left: (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.io.files import safe_file_name
from pipeline.transforms import pose_from_matrix

from .arms import ARUCO_DICTIONARY, QUIET_CELLS, FiducialKind, FiducialSpec

PIXELS_PER_CELL = 24

# cube faces: (normal, marker x axis, marker y axis) in the part (cube) frame; no marker on -z
_CUBE_FACES = (
    ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),
    ((-1, 0, 0), (0, -1, 0), (0, 0, 1)),
    ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
    ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
)


def marker_corners(size: float) -> np.ndarray:
    """``(4, 3)`` corners of a marker in its own frame, ArUco order."""
    h = size / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def part_from_markers(fid: FiducialSpec) -> list[np.ndarray]:
    """Pose of each marker of a fiducial in the part frame, in the order of ``fid.ids``."""
    if fid.kind is FiducialKind.MARKER:
        return [np.eye(4)]
    half = fid.face_size / 2
    out = []
    for normal, x_axis, y_axis in _CUBE_FACES:
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2] = x_axis, y_axis, normal
        m[:3, 3] = np.array(normal, dtype=float) * half
        out.append(m)
    return out


def layout(fiducials: tuple[FiducialSpec, ...]) -> dict[str, Any]:
    """The perception layout (``fiducials.json``): what extraction needs, nothing about links."""
    parts = []
    for fid in fiducials:
        markers = []
        for marker_id, m in zip(fid.ids, part_from_markers(fid)):
            t, q = pose_from_matrix(m)
            markers.append({"id": int(marker_id), "size": fid.marker_size,
                            "part_from_marker": {"t": t.round(9).tolist(), "q": q.round(12).tolist()}})
        parts.append({"name": fid.part, "kind": fid.kind.value, "markers": markers})
    return {"dictionary": ARUCO_DICTIONARY, "marker_frame": "opencv-aruco", "parts": parts}


def _marker_tile(marker_id: int) -> np.ndarray:
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, ARUCO_DICTIONARY))
    img = cv2.aruco.generateImageMarker(dictionary, marker_id, 6 * PIXELS_PER_CELL)
    pad = int(round(QUIET_CELLS * PIXELS_PER_CELL))
    return cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)


def visual_mesh(fid: FiducialSpec, workdir: Path) -> tuple[dict[str, Any], Path]:
    """Mesh (vertices, indices, uvs, normals in the part frame) and texture atlas of a fiducial."""
    tiles = [_marker_tile(i) for i in fid.ids]
    tile = tiles[0].shape[0]
    cols = len(tiles)
    atlas = np.full((tile, tile * (cols + 1)), 255, np.uint8)  # last tile stays white (cube bottom)
    for k, t in enumerate(tiles):
        atlas[:, k * tile:(k + 1) * tile] = t
    texture = workdir / safe_file_name(f"fiducial_{fid.part}", ".png")  # part names are the spec's: never paths
    cv2.imwrite(str(texture), cv2.cvtColor(atlas, cv2.COLOR_GRAY2BGR))
    half = fid.face_size / 2
    frames = part_from_markers(fid)
    vertices: list[list[float]] = []
    uvs: list[list[float]] = []
    normals: list[list[float]] = []
    indices: list[int] = []
    n_tiles = cols + 1

    def add_quad(frame: np.ndarray, tile_index: int) -> None:
        base = len(vertices)
        # corners of the face with its quiet zone: TL, TR, BR, BL (texture v grows upwards)
        for (cx, cy), (u, v) in zip(((-1, 1), (1, 1), (1, -1), (-1, -1)), ((0, 1), (1, 1), (1, 0), (0, 0))):
            p = frame[:3, :3] @ np.array([cx * half, cy * half, 0.0]) + frame[:3, 3]
            vertices.append(p.tolist())
            uvs.append([(tile_index + u) / n_tiles, float(v)])
            normals.append(frame[:3, 2].tolist())
        indices.extend([base, base + 2, base + 1, base, base + 3, base + 2])

    for k, frame in enumerate(frames):
        add_quad(frame, k)
    if fid.kind is FiducialKind.CUBE:
        bottom = np.eye(4)
        bottom[:3, 0], bottom[:3, 1], bottom[:3, 2] = (1, 0, 0), (0, -1, 0), (0, 0, -1)
        bottom[:3, 3] = (0, 0, -half)
        add_quad(bottom, cols)
    return {"vertices": vertices, "indices": indices, "uvs": uvs, "normals": normals}, texture
