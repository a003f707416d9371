"""How visible fiducials are: predicted from geometry, measured on rendered frames, or in a recorded log.

- `predicted_visibility`: whether perception can be expected to pose each part at a configuration,
  from the markers' geometry in the image (projected size, viewing angle, occlusion by the arm and by
  the other fiducials); `DetectionLimits` holds what it asks of a marker, calibrated against rendered
  frames (``benchmarks/bench_placement.py``).
- `rendered_visibility`: render configurations with the recorder's camera and run the pipeline's
  perception (`pipeline.perception.markers.ImageDetector`, what ``pipeline extract`` runs) on them.
- `marker_visibility`: a recorded log's markers by plain OpenCV ArUco detection against ground truth
  (a dataset check: the paper's Table 1 reports per-part visibility), not the pipeline's perception.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from pipeline.errors import LogFormatError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.transforms import matrix_from_pose, poses_from_tf

from .arms import FiducialKind, FiducialSpec
from .fiducials import marker_corners, part_from_markers

if TYPE_CHECKING:
    from .sim import CameraModel, Simulation


@dataclass(frozen=True)
class DetectionLimits:
    """How likely perception is to find and pose a marker, from how it looks in the image.

    A marker in the image, facing the camera within `max_angle_deg` and not hidden is found with a
    chance that grows linearly with its shortest projected side from 0 at `min_side_px` to
    `marker_rate` at `sure_side_px`: a 4x4 marker under about 9 px has cells of 1.5 px and is rarely
    decoded, and even a large one is lost now and then (a neighbouring cube's pattern against its
    border, a single face's pose dropped as an ambiguous flip). A part is posed when any of its
    markers is. The defaults are the best of 300 settings against the pipeline's perception on 60
    rendered 640x480 TinyRenderer frames of each of ten arms, seed 0 (``benchmarks/bench_placement.py
    --configurations 60 --seed 0`` prints the calibration; its figures are measured on seed 1).
    """

    min_side_px: float = 9.0
    sure_side_px: float = 16.0
    marker_rate: float = 0.95
    max_angle_deg: float = 70.0
    margin_px: float = 3.0  # the corners must lie this far inside the image

    @property
    def min_facing_cos(self) -> float:
        return float(np.cos(np.radians(self.max_angle_deg)))

    def marker_chance(self, side_px: float) -> float:
        """The chance that a visible marker with this shortest projected side (px) is found."""
        ramp = (side_px - self.min_side_px) / max(self.sure_side_px - self.min_side_px, 1e-9)
        return self.marker_rate * float(np.clip(ramp, 0.0, 1.0))

    def part_chance(self, views: Sequence[tuple[float, float]]) -> float:
        """The chance that a part is posed, from its visible markers' (side px, viewing angle deg)."""
        missed = 1.0
        for side, angle in views:
            if angle <= self.max_angle_deg:
                missed *= 1.0 - self.marker_chance(side)
        return 1.0 - missed


#: the calibrated defaults
DETECTION_LIMITS = DetectionLimits()


#: where a marker is tested for occlusion, in half marker sides: a 3 x 3 grid over its black square (the
#: detector needs the square's whole border; five points, the centre and near the corners, missed links
#: and markers covering one edge; a grid reaching into the white quiet zone hid markers whose quiet zones
#: only overlap, white on white, which the detector does not mind)
_PROBE = 0.95 * np.array([[x, y, 0.0] for x in (-1.0, 0.0, 1.0) for y in (-1.0, 0.0, 1.0)])


def _fiducial_half_extents(fid: FiducialSpec) -> np.ndarray:
    """``(3,)`` half extents (m) of the box a fiducial fills in its part frame (a flat marker: a thin plate)."""
    half = fid.face_size / 2
    return np.array([half, half, half if fid.kind is FiducialKind.CUBE else 1e-3])


def _blocked_by_boxes(points_cam: np.ndarray, cam_from_boxes: Sequence[np.ndarray], halves: Sequence[np.ndarray]
                      ) -> bool:
    """Whether a segment from the camera centre to any of `points_cam` ``(k, 3)`` passes through one of the
    boxes (`cam_from_boxes` ``(4, 4)`` each, half extents `halves`) before reaching its point (slab test)."""
    for cam_from_box, half in zip(cam_from_boxes, halves):
        box_from_cam = np.linalg.inv(cam_from_box)
        origin = box_from_cam[:3, 3]
        d = points_cam @ box_from_cam[:3, :3].T  # segment directions in the box frame: origin + s * d, s in [0, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - origin) / d
            t2 = (half - origin) / d
        near = np.nanmax(np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2)), axis=1)
        far = np.nanmin(np.where(np.isnan(t1), np.inf, np.maximum(t1, t2)), axis=1)
        # a zero direction component outside the slab misses the box: its t's are +-inf of the same sign
        outside = (np.abs(d) < 1e-12) & (np.abs(origin) > half)
        hit = (near <= far) & (far > 0) & (near < 1.0 - 1e-6) & ~outside.any(axis=1)
        if np.any(hit):
            return True
    return False


def visible_markers(camera: CameraModel, fiducials: Sequence[FiducialSpec], cam_from_parts: Sequence[np.ndarray],
                    hidden_by_arm: Callable[[np.ndarray], bool] | None = None,
                    limits: DetectionLimits = DETECTION_LIMITS) -> list[list[tuple[float, float]]]:
    """Per fiducial: (shortest projected side in px, viewing angle in degrees) of each of its markers that
    would count but for its size.

    A marker is listed when its corners are inside the image by ``limits.margin_px``, it faces the camera
    within ``limits.max_angle_deg``, and neither the other fiducials (boxes of their faces) nor the arm
    hide any of nine points over its square and quiet zone: `hidden_by_arm` takes those points ``(9, 3)`` in the
    camera frame (None: the arm hides nothing). `cam_from_parts` ``(4, 4)`` per fiducial, in the camera's
    optical frame.
    """
    halves = [_fiducial_half_extents(f) for f in fiducials]
    out = []
    for k, (fid, cam_from_part) in enumerate(zip(fiducials, cam_from_parts)):
        others = [m for i, m in enumerate(cam_from_parts) if i != k]
        other_halves = [h for i, h in enumerate(halves) if i != k]
        corners = marker_corners(fid.marker_size)
        sides = []
        for part_from_marker in part_from_markers(fid):
            cam_from_marker = cam_from_part @ part_from_marker
            pts = corners @ cam_from_marker[:3, :3].T + cam_from_marker[:3, 3]
            if np.any(pts[:, 2] <= camera.near):
                continue
            centre = cam_from_marker[:3, 3]
            facing = float(-cam_from_marker[:3, 2] @ centre / np.linalg.norm(centre))
            if facing < limits.min_facing_cos:
                continue
            uv = camera.project(pts)
            m = limits.margin_px
            if not np.all((uv[:, 0] > m) & (uv[:, 0] < camera.width - m) & (uv[:, 1] > m) & (uv[:, 1] < camera.height - m)):
                continue
            probe = _PROBE * (fid.marker_size / 2) @ cam_from_marker[:3, :3].T + centre
            if _blocked_by_boxes(probe, others, other_halves) or (hidden_by_arm is not None and hidden_by_arm(probe)):
                continue
            sides.append((float(np.min(np.linalg.norm(np.roll(uv, -1, axis=0) - uv, axis=1))),
                          float(np.degrees(np.arccos(min(facing, 1.0))))))
        out.append(sides)
    return out


def predicted_visibility(camera: CameraModel, fiducials: Sequence[FiducialSpec], cam_from_parts: Sequence[np.ndarray],
                         hidden_by_arm: Callable[[np.ndarray], bool] | None = None,
                         limits: DetectionLimits = DETECTION_LIMITS) -> list[float]:
    """Per fiducial: the chance that perception poses it (`DetectionLimits.part_chance` of the markers
    `visible_markers` lists)."""
    return [limits.part_chance(views) for views in visible_markers(camera, fiducials, cam_from_parts, hidden_by_arm,
                                                                   limits)]


def rendered_visibility(sim: Simulation, configurations: Sequence[dict[str, float]]) -> np.ndarray:
    """``(len(configurations), n_fiducials)`` bool: whether the pipeline's perception poses each part in
    the frame the recorder renders at each configuration (commanded joint -> rad or m).

    The arm is placed as ``recorder record --motion teleport`` places it (the joints set, then settled
    under position control); the frame is rendered with the simulation's camera (TinyRenderer) and
    perceived with `ImageDetector` on the recorder's fiducial layout and the intrinsics the recorder
    writes in ``/camera/camera_info``, as ``pipeline extract`` does (the recorder's PNG is lossless).
    """
    from pipeline.perception.markers import ImageDetector

    from .babble import camera_info
    from .fiducials import layout

    detector = ImageDetector(layout(sim.arm.fiducials))
    k_matrix = np.array(camera_info(0, sim.camera)["k"]).reshape(3, 3)
    parts = [f.part for f in sim.arm.fiducials]
    out = np.zeros((len(configurations), len(parts)), dtype=bool)
    for n, q in enumerate(configurations):
        sim.drive(q, teleport=True)
        gray = cv2.cvtColor(sim.render(), cv2.COLOR_RGB2GRAY)
        posed = {o.part for o in detector.detect(gray, k_matrix)}
        out[n] = [p in posed for p in parts]
    return out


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
