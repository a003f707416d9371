"""Visual self-perception: from a camera frame to 6D poses of the arm's body parts (ArUco markers).

The flow for one frame (all pure functions, no file I/O):

1. `detect_markers`: OpenCV's ArUco detector finds and decodes the marker quads; ids that are not
   in the layout are dropped; the corners are refined to sub-pixel accuracy (by default with our
   own edge-line fit, see `refine_corners_on_edges`) and a measured per-method pixel offset is
   removed, so that they are unbiased projections of the true corners.
2. `estimate_part_poses`: all corners of one part's markers go into one PnP problem.  A part seen
   through one marker is posed with IPPE (planar square) and its two-fold flip ambiguity resolved by
   reprojection error; a part seen through several markers is initialised from every single-marker
   IPPE solution (both flips), refined with Levenberg-Marquardt on the markers that agree with it,
   and the hypothesis explaining the most markers wins, so a misread marker is an outlier that
   cannot corrupt the pose.

Measured on rendered ``sturm6`` frames (markers of 75-90 mm, 20-35 px wide at about 1 m; see
``benchmarks/bench_perception.py``), per-corner error against the exact projection of the ground
truth corners:

==============  =========  ========  =======================  ==========================
refinement      median px  p95 px    mean shift (u, v) px     mean radial px (+ = out)
==============  =========  ========  =======================  ==========================
NONE            0.81       1.68      (-0.03, -0.03)           -0.73
SUBPIX          0.57       1.34      (-0.06, -0.06)           -0.28
CONTOUR         0.68       1.16      (+0.00, +0.02)           -0.69
APRILTAG        0.63       1.05      (+0.44, +0.45)           -0.01
EDGES (ours)    0.13       0.52      (-0.00, +0.02)           +0.01
==============  =========  ========  =======================  ==========================

NONE/SUBPIX/CONTOUR put the corners inside the true square (a marker that looks smaller looks
farther away: depth biased long by 1-3 %); that is a scale error, not a shift, and no constant
offset removes it.  APRILTAG is unbiased in scale but shifted by +0.45 px in u and v (the pixel-centre
convention of its quad fit: the intrinsics put pixel centres at integer coordinates, checked to 0.03
px by rendering); `CORNER_OFFSETS_PX` removes that shift.  The edge-line fit is unbiased in both.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from .errors import ConfigError
from .transforms import invert, matrix_from_pose

#: the only marker frame convention we read (see the module docstring of recorder.fiducials)
MARKER_FRAME = "opencv-aruco"


# --- layout -----------------------------------------------------------------------------------
class PartKind(str, Enum):
    """How a body part carries its markers."""

    CUBE = "cube"  # a cube with one marker on each of several faces
    MARKER = "marker"  # a single flat marker


def square_corners(size: float) -> np.ndarray:
    """``(4, 3)`` corners (m) of a square marker of side `size` in its own frame, ArUco order.

    Top-left, top-right, bottom-right, bottom-left: x right, y up in the marker image, z out of it.
    This is also the object-point order that ``cv2.SOLVEPNP_IPPE_SQUARE`` requires.
    """
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class MarkerSpec:
    """One marker on a part: `part_from_marker` ``(4, 4)``; `corners_in_part` ``(4, 3)`` m, ArUco order."""

    marker_id: int
    size: float  # side of the black square, m
    part_from_marker: np.ndarray = field(repr=False)
    corners_in_part: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class PartSpec:
    name: str
    kind: PartKind
    markers: tuple[MarkerSpec, ...]


@dataclass(frozen=True)
class FiducialLayout:
    """Which marker sits where on which part; parsed from the ``fiducials.json`` attachment."""

    dictionary: str  # an OpenCV predefined dictionary name, e.g. "DICT_4X4_50"
    parts: tuple[PartSpec, ...]
    #: marker id -> (index into `parts`, index into that part's `markers`)
    index: Mapping[int, tuple[int, int]] = field(repr=False)

    def part_of(self, marker_id: int) -> PartSpec | None:
        where = self.index.get(int(marker_id))
        return None if where is None else self.parts[where[0]]

    def marker(self, marker_id: int) -> MarkerSpec | None:
        where = self.index.get(int(marker_id))
        return None if where is None else self.parts[where[0]].markers[where[1]]

    @property
    def part_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parts)


def layout_from_json(data: Any, *, source: str = "fiducials.json") -> FiducialLayout:
    """Typed layout from the decoded ``fiducials.json`` (see the log contract in the README).

    Raises `ConfigError` naming `source` and the offending entry when a key is missing, a value has
    the wrong type, the dictionary is unknown to OpenCV, or a marker id is used twice.
    """

    def fail(where: str, what: str) -> ConfigError:
        return ConfigError(f"{source}: {where}: {what}")

    if not isinstance(data, Mapping):
        raise fail("top level", f"expected an object with 'dictionary' and 'parts', got {type(data).__name__}")
    dictionary = data.get("dictionary")
    if not isinstance(dictionary, str) or not dictionary.startswith("DICT_") or not hasattr(cv2.aruco, dictionary):
        raise fail("dictionary", f"expected an OpenCV ArUco dictionary name such as 'DICT_4X4_50', got {dictionary!r}")
    frame = data.get("marker_frame", MARKER_FRAME)
    if frame != MARKER_FRAME:
        raise fail("marker_frame", f"only {MARKER_FRAME!r} marker frames are supported, got {frame!r}")
    raw_parts = data.get("parts")
    if not isinstance(raw_parts, Sequence) or isinstance(raw_parts, str) or not raw_parts:
        raise fail("parts", "expected a non-empty list of parts")
    parts: list[PartSpec] = []
    index: dict[int, tuple[int, int]] = {}
    for i, raw in enumerate(raw_parts):
        where = f"parts[{i}]"
        try:
            name = str(raw["name"])
            kind = PartKind(raw.get("kind", PartKind.CUBE.value))
            raw_markers = raw["markers"]
        except KeyError as exc:
            raise fail(where, f"missing key {exc.args[0]!r}") from None
        except (TypeError, AttributeError):
            raise fail(where, "expected an object with 'name', 'kind' and 'markers'") from None
        except ValueError:
            raise fail(where, f"kind must be one of {[k.value for k in PartKind]}, got {raw.get('kind')!r}") from None
        if not raw_markers:
            raise fail(where, f"part {name!r} has no markers")
        markers: list[MarkerSpec] = []
        for j, m in enumerate(raw_markers):
            mwhere = f"{where} ({name}).markers[{j}]"
            try:
                marker_id = int(m["id"])
                size = float(m["size"])
                pose = m["part_from_marker"]
                part_from_marker = matrix_from_pose(pose["t"], pose["q"])
            except KeyError as exc:
                raise fail(mwhere, f"missing key {exc.args[0]!r}") from None
            except (TypeError, ValueError):
                raise fail(mwhere, "expected id (int), size (m) and part_from_marker {t: [x,y,z], q: [x,y,z,w]}") from None
            if size <= 0:
                raise fail(mwhere, f"size must be positive (metres), got {size}")
            if marker_id in index:
                other = parts[index[marker_id][0]].name if index[marker_id][0] < len(parts) else name
                raise fail(mwhere, f"marker id {marker_id} is used twice (also on part {other!r})")
            index[marker_id] = (i, j)
            corners = (part_from_marker[:3, :3] @ square_corners(size).T).T + part_from_marker[:3, 3]
            markers.append(MarkerSpec(marker_id, size, part_from_marker, corners))
        parts.append(PartSpec(name, kind, tuple(markers)))
    names = [p.name for p in parts]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise fail("parts", f"part names must be distinct, {dup} appear more than once")
    return FiducialLayout(dictionary, tuple(parts), index)


# --- parameters -------------------------------------------------------------------------------
class CornerRefinement(str, Enum):
    """How detected marker corners are refined to sub-pixel accuracy."""

    EDGES = "edges"  # ours: OpenCV quads without refinement, then a line fit to each edge
    APRILTAG = "apriltag"  # OpenCV's CORNER_REFINE_APRILTAG (plus its measured offset)
    SUBPIX = "subpix"  # OpenCV's CORNER_REFINE_SUBPIX (biased inwards; a baseline)
    CONTOUR = "contour"  # OpenCV's CORNER_REFINE_CONTOUR (biased inwards; a baseline)
    NONE = "none"  # the polygon approximation's vertices (biased inwards; a baseline)


#: mean (detected - exact projection) corner offset in px, (u, v), measured on rendered sturm6 frames
#: (3000+ markers); it is subtracted from the detected corners.  Only APRILTAG's is worth removing; the
#: others' errors are an inward scale bias (module docstring) that no constant offset fixes.
CORNER_OFFSETS_PX: Mapping[CornerRefinement, tuple[float, float]] = {
    CornerRefinement.EDGES: (0.0, 0.0),
    CornerRefinement.APRILTAG: (0.445, 0.445),
    CornerRefinement.SUBPIX: (0.0, 0.0),
    CornerRefinement.CONTOUR: (0.0, 0.0),
    CornerRefinement.NONE: (0.0, 0.0),
}

_OPENCV_REFINEMENT = {
    CornerRefinement.EDGES: "CORNER_REFINE_NONE",
    CornerRefinement.APRILTAG: "CORNER_REFINE_APRILTAG",
    CornerRefinement.SUBPIX: "CORNER_REFINE_SUBPIX",
    CornerRefinement.CONTOUR: "CORNER_REFINE_CONTOUR",
    CornerRefinement.NONE: "CORNER_REFINE_NONE",
}


@dataclass(frozen=True)
class PerceptionParams:
    """Parameters of marker detection and part pose estimation (the ``perception`` block)."""

    refinement: CornerRefinement = CornerRefinement.EDGES
    #: (u, v) px subtracted from detected corners; None: `CORNER_OFFSETS_PX` of the refinement method
    corner_offset_px: tuple[float, float] | None = None
    # OpenCV's adaptive thresholding: window sizes (px, odd) tried from min to max in steps
    adaptive_window_min: int = 3
    adaptive_window_max: int = 23
    adaptive_window_step: int = 10
    #: smallest marker perimeter accepted, as a fraction of the image's larger side
    min_marker_perimeter_rate: float = 0.03
    # edge-line refinement (EDGES): samples per side, passes, half search band in marker cells
    edge_samples: int = 24
    edge_passes: int = 2
    edge_band_cells: float = 0.4
    edge_min_contrast: float = 20.0  # grey levels between the black square and its white margin
    #: a part pose whose RMS reprojection error over its markers' corners exceeds this is dropped
    max_rms_px: float = 2.0
    #: a marker whose corners' RMS error under its cluster's pose exceeds this is an outlier
    max_marker_rms_px: float = 2.0
    #: hypothesis stage: markers within this RMS (px) of an unrefined single-marker pose count as support
    support_rms_px: float = 6.0
    #: single marker: the two IPPE flips are "close" when their error ratio exceeds this; both are
    #: then refined with Levenberg-Marquardt and the lower error wins
    flip_refine_ratio: float = 0.5
    #: several markers of one part that split into equally large disagreeing groups: drop the part
    reject_conflicts: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.refinement, CornerRefinement):
            try:
                object.__setattr__(self, "refinement", CornerRefinement(self.refinement))
            except ValueError:
                raise ConfigError(f"perception.refinement must be one of {[m.value for m in CornerRefinement]}, "
                                  f"got {self.refinement!r}") from None
        if self.corner_offset_px is not None:
            if len(self.corner_offset_px) != 2:
                raise ConfigError(f"perception.corner_offset_px must be [du, dv] in px, got {self.corner_offset_px!r}")
            object.__setattr__(self, "corner_offset_px", (float(self.corner_offset_px[0]),
                                                          float(self.corner_offset_px[1])))
        windows = (self.adaptive_window_min, self.adaptive_window_max)
        if not (3 <= windows[0] <= windows[1]) or self.adaptive_window_step < 1:
            raise ConfigError("perception.adaptive_window_min/max/step must satisfy 3 <= min <= max and step >= 1, "
                              f"got {windows[0]}/{windows[1]}/{self.adaptive_window_step}")
        for name in ("edge_samples", "edge_passes"):
            if getattr(self, name) < (3 if name == "edge_samples" else 0):
                raise ConfigError(f"perception.{name} is too small: {getattr(self, name)}")
        for name in ("max_rms_px", "max_marker_rms_px", "support_rms_px", "edge_band_cells",
                     "min_marker_perimeter_rate"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"perception.{name} must be positive, got {getattr(self, name)}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> PerceptionParams:
        """Parameters from a ``params.yaml`` block; an unknown key is an error that names it."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"perception: unknown parameter(s) {unknown}; known: {sorted(known)}")
        return cls(**dict(values))

    @property
    def offset_px(self) -> tuple[float, float]:
        return CORNER_OFFSETS_PX[self.refinement] if self.corner_offset_px is None else self.corner_offset_px


# --- results ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class MarkerDetection:
    """A decoded marker of the layout: `corners` ``(4, 2)`` px, ArUco order, refined and offset-corrected."""

    marker_id: int
    corners: np.ndarray = field(repr=False)


class PoseMethod(str, Enum):
    SINGLE_MARKER = "single-marker"  # IPPE on one square, flip chosen by reprojection error
    CLUSTER = "cluster"  # several markers of one rigid part in one Levenberg-Marquardt PnP


@dataclass(frozen=True)
class PartObservation:
    """A body part's pose in one frame.

    `cam_from_part` ``(4, 4)`` maps part-frame points (m) to the camera's optical frame;
    `rms_px` is the RMS reprojection error over the `n_corners` corners of the `marker_ids` used.
    `flip_ratio` (single markers only, else 0) is the ratio of the chosen to the rejected IPPE
    solution's error: near 1 the planar flip ambiguity was barely resolved.
    """

    part: str
    cam_from_part: np.ndarray = field(repr=False)
    n_markers: int
    n_corners: int
    rms_px: float
    method: PoseMethod
    marker_ids: tuple[int, ...]
    flip_ratio: float = 0.0


# --- detection --------------------------------------------------------------------------------
@lru_cache(maxsize=16)
def _detector(dictionary: str, params: PerceptionParams) -> cv2.aruco.ArucoDetector:
    prm = cv2.aruco.DetectorParameters()
    prm.cornerRefinementMethod = getattr(cv2.aruco, _OPENCV_REFINEMENT[params.refinement])
    prm.adaptiveThreshWinSizeMin = params.adaptive_window_min
    prm.adaptiveThreshWinSizeMax = params.adaptive_window_max
    prm.adaptiveThreshWinSizeStep = params.adaptive_window_step
    prm.minMarkerPerimeterRate = params.min_marker_perimeter_rate
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), prm)


def decode_gray(data: bytes) -> np.ndarray:
    """``(h, w)`` uint8 grey image from compressed image bytes (PNG, JPEG)."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError("image bytes could not be decoded (not a PNG or JPEG image?)")
    return img


def detect_markers(gray: np.ndarray, layout: FiducialLayout, params: PerceptionParams | None = None
                   ) -> list[MarkerDetection]:
    """Markers of `layout` in a ``(h, w)`` uint8 image, with refined, offset-corrected corners.

    Ids not in the layout are dropped here.  The same id may appear twice (a misread): both are
    returned and left to the pose stage's outlier rejection.
    """
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"expected a (h, w) uint8 grey image, got shape {gray.shape} dtype {gray.dtype}")
    params = params or PerceptionParams()
    corners, ids, _ = _detector(layout.dictionary, params).detectMarkers(gray)
    if ids is None or len(ids) == 0:
        return []
    ids_flat = ids.ravel()
    keep = np.array([int(i) in layout.index for i in ids_flat], dtype=bool)
    if not keep.any():
        return []
    quads = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)[keep]
    if params.refinement is CornerRefinement.EDGES:
        for _ in range(params.edge_passes):
            quads = refine_corners_on_edges(gray, quads, samples=params.edge_samples,
                                            band_cells=params.edge_band_cells, min_contrast=params.edge_min_contrast)
    du, dv = params.offset_px
    if du or dv:
        quads = quads - np.array([du, dv])
    return [MarkerDetection(int(i), q) for i, q in zip(ids_flat[keep], quads)]


def refine_corners_on_edges(gray: np.ndarray, quads: np.ndarray, *, samples: int = 24, band_cells: float = 0.4,
                            min_contrast: float = 20.0, end_margin: float = 0.03, max_shift_px: float = 3.0
                            ) -> np.ndarray:
    """Sub-pixel corners ``(m, 4, 2)`` of marker quads ``(m, 4, 2)`` by intersecting fitted edge lines.

    Along each side, `samples` intensity profiles across the edge (bilinear, pixel centres at integer
    coordinates, a band of +-`band_cells` of the marker's cell size) give the points where the
    intensity crosses halfway between the black square and its white margin; a line fitted to them
    (least squares, one pass of outlier rejection) is intersected with its neighbours.  A halfway
    crossing is where the edge is for any symmetric blur, and averaging many crossings along a slanted
    aliased edge removes the staircase, so the corners are unbiased; a corner that cannot be
    refined (low contrast, image border) keeps its input position.
    """
    c = np.asarray(quads, dtype=np.float64).reshape(-1, 4, 2)
    m = len(c)
    if m == 0:
        return c.copy()
    a = c
    b = np.roll(c, -1, axis=1)  # side k runs from corner k to corner k+1
    e = b - a
    length = np.linalg.norm(e, axis=2, keepdims=True)
    u = e / np.maximum(length, 1e-9)
    # corners run clockwise in the image (y down), so the outward normal is u rotated by -90 deg
    n = np.stack([u[..., 1], -u[..., 0]], axis=-1)
    mid = (a + b) / 2
    width = np.abs(((mid - np.roll(mid, 2, axis=1)) * n).sum(-1))  # across the square, (m, 4)
    band = np.clip(band_cells * width / 6.0, 1.0, 3.0)  # 6 cells across a 4x4 marker with its border
    t = np.linspace(end_margin, 1.0 - end_margin, samples)
    n_offsets = 7
    unit = np.linspace(-1.0, 1.0, n_offsets)
    offsets = band[..., None] * unit  # (m, 4, o)
    base = a[:, :, None, :] + t[None, None, :, None] * e[:, :, None, :]  # (m, 4, s, 2)
    pts = base[:, :, :, None, :] + offsets[:, :, None, :, None] * n[:, :, None, None, :]  # (m, 4, s, o, 2)
    flat = pts.reshape(-1, n_offsets, 2).astype(np.float32)
    prof = cv2.remap(gray, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    prof = prof.astype(np.float64)
    lo = prof.min(axis=1)
    hi = prof.max(axis=1)
    half = (lo + hi) / 2
    above = prof >= half[:, None]
    k = np.clip(np.argmax(above, axis=1), 1, n_offsets - 1)  # first sample at or above halfway
    rows = np.arange(len(prof))
    p0 = prof[rows, k - 1]
    p1 = prof[rows, k]
    step = np.repeat(band.reshape(-1) * (unit[1] - unit[0]), samples)
    offs_flat = np.repeat(offsets.reshape(-1, n_offsets), samples, axis=0)
    dp = p1 - p0
    d = offs_flat[rows, k - 1] + (half - p0) / np.where(dp == 0, 1.0, dp) * step
    ok = (hi - lo > min_contrast) & ~above[:, 0] & above[:, -1]
    d = d.reshape(m, 4, samples)
    ok = ok.reshape(m, 4, samples)
    # the refined edge is d(t) = alpha + beta t along the normal: a straight line
    w = ok.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        for _ in range(2):
            sw, st, stt = w.sum(-1), (w * t).sum(-1), (w * t * t).sum(-1)
            sd, std = (w * d).sum(-1), (w * t * d).sum(-1)
            det = sw * stt - st * st
            det = np.where(np.abs(det) < 1e-9, np.nan, det)
            beta = (sw * std - st * sd) / det
            alpha = (sd - beta * st) / np.where(sw == 0, np.nan, sw)
            resid = d - (alpha[..., None] + beta[..., None] * t)
            w = (ok & (np.abs(resid) < 0.75)).astype(np.float64)
        p_start = a + alpha[..., None] * n
        p_end = b + (alpha + beta)[..., None] * n
        ones = np.ones((m, 4, 1))
        lines = np.cross(np.concatenate([p_start, ones], -1), np.concatenate([p_end, ones], -1))
        x = np.cross(np.roll(lines, 1, axis=1), lines)  # corner k is on sides k-1 and k
        out = x[..., :2] / x[..., 2:3]
    bad = ~np.isfinite(out).all(-1)
    bad |= np.linalg.norm(np.where(bad[..., None], 0.0, out - c), axis=-1) > max_shift_px
    out[bad] = c[bad]
    return out


# --- pose -------------------------------------------------------------------------------------
def _undistort(points: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    if dist is None or not np.any(dist):
        return points
    return cv2.undistortPoints(points.reshape(-1, 1, 2), K, dist, P=K).reshape(points.shape)


def _project(cam_from_obj: np.ndarray, obj: np.ndarray, K: np.ndarray) -> np.ndarray:
    p = obj @ cam_from_obj[:3, :3].T + cam_from_obj[:3, 3]
    z = np.where(p[:, 2:3] > 1e-9, p[:, 2:3], np.nan)  # behind the camera: an infinite error
    return (p[:, :2] / z) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]]) + \
        (p[:, 1:2] / z) * np.array([K[0, 1], 0.0])


def _marker_rms(cam_from_part: np.ndarray, obj: np.ndarray, img: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Per-marker RMS reprojection error (px) for ``(4m, 3)`` / ``(4m, 2)`` stacked corners."""
    sq = ((_project(cam_from_part, obj, K) - img) ** 2).sum(-1).reshape(-1, 4).mean(-1)
    return np.sqrt(np.where(np.isfinite(sq), sq, np.inf))


def _matrix(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    out[:3, 3] = np.asarray(tvec, dtype=np.float64).ravel()
    return out


def _refine_lm(cam_from_part: np.ndarray, obj: np.ndarray, img: np.ndarray, K: np.ndarray) -> np.ndarray:
    rvec = cv2.Rodrigues(cam_from_part[:3, :3])[0]
    tvec = cam_from_part[:3, 3].reshape(3, 1).copy()
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
    return _matrix(rvec, tvec)


def _ippe_square(size: float, img: np.ndarray, K: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """Both IPPE solutions ``cam_from_marker`` with their RMS error (px), best first."""
    obj = square_corners(size)
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img.reshape(4, 1, 2), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    sols = []
    for r, t in zip(rvecs[:n], tvecs[:n]):
        T = _matrix(r, t)
        if T[2, 3] <= 0:
            continue
        sols.append((T, float(_marker_rms(T, obj, img, K)[0])))
    sols.sort(key=lambda s: s[1])
    return sols


def _faces_camera(cam_from_part: np.ndarray, markers: Sequence[MarkerSpec]) -> np.ndarray:
    """Whether each marker's face points towards the camera under `cam_from_part`."""
    out = np.empty(len(markers), dtype=bool)
    for i, spec in enumerate(markers):
        cam_from_marker = cam_from_part @ spec.part_from_marker
        out[i] = float(cam_from_marker[:3, 2] @ cam_from_marker[:3, 3]) < 0.0
    return out


def _pose_single(part: PartSpec, det: MarkerDetection, spec: MarkerSpec, K: np.ndarray,
                 params: PerceptionParams) -> PartObservation | None:
    sols = _ippe_square(spec.size, det.corners, K)
    if not sols:
        return None
    ratio = 0.0
    if len(sols) == 2:
        ratio = sols[0][1] / max(sols[1][1], 1e-12)
        if ratio > params.flip_refine_ratio:
            # close call: polish both flips (each is a local minimum) and compare again
            obj = square_corners(spec.size)
            polished = []
            for T, _ in sols:
                T2 = _refine_lm(T, obj, det.corners, K)
                polished.append((T2, float(_marker_rms(T2, obj, det.corners, K)[0])))
            polished.sort(key=lambda s: s[1])
            sols = polished
            ratio = sols[0][1] / max(sols[1][1], 1e-12)
    cam_from_marker, rms = sols[0]
    if not rms <= params.max_rms_px:
        return None
    cam_from_part = cam_from_marker @ invert(spec.part_from_marker)
    return PartObservation(part.name, cam_from_part, 1, 4, rms, PoseMethod.SINGLE_MARKER, (det.marker_id,),
                           min(ratio, 1.0))


def _pose_cluster(part: PartSpec, dets: Sequence[MarkerDetection], specs: Sequence[MarkerSpec], K: np.ndarray,
                  params: PerceptionParams) -> PartObservation | None:
    obj = np.concatenate([s.corners_in_part for s in specs])
    img = np.concatenate([d.corners for d in dets])
    # hypotheses: both IPPE flips of every marker, as part poses, with their support
    hyps: list[tuple[int, float, np.ndarray, np.ndarray]] = []
    for det, spec in zip(dets, specs):
        for cam_from_marker, _ in _ippe_square(spec.size, det.corners, K):
            cam_from_part = cam_from_marker @ invert(spec.part_from_marker)
            rms = _marker_rms(cam_from_part, obj, img, K)
            support = (rms < params.support_rms_px) & _faces_camera(cam_from_part, specs)
            if support.any():
                hyps.append((int(support.sum()), float(rms[support].mean()), support, cam_from_part))
    hyps.sort(key=lambda h: (-h[0], h[1]))
    results: list[tuple[np.ndarray, np.ndarray, float]] = []  # (inliers, cam_from_part, rms)
    for _, _, support, cam_from_part in hyps:
        # a hypothesis supported only by markers an evaluated one already explains cannot beat it
        if any(not np.any(support & ~done) for done, _, _ in results):
            continue
        inliers = support
        T = cam_from_part
        for _ in range(3):
            sel = np.repeat(inliers, 4)
            T = _refine_lm(T, obj[sel], img[sel], K)
            rms = _marker_rms(T, obj, img, K)
            new = (rms < params.max_marker_rms_px) & _faces_camera(T, specs)
            if not new.any() or np.array_equal(new, inliers):
                break
            inliers = new
        inliers = inliers & (rms < params.max_marker_rms_px)
        if not inliers.any():
            continue
        sel = np.repeat(inliers, 4)
        err = float(np.sqrt(((_project(T, obj[sel], K) - img[sel]) ** 2).sum(-1).mean()))
        results.append((inliers, T, err))
    if not results:
        return None
    results.sort(key=lambda r: (-int(r[0].sum()), r[2]))
    inliers, T, err = results[0]
    if params.reject_conflicts and any(int(o.sum()) == int(inliers.sum()) and not np.any(o & inliers)
                                       for o, _, _ in results[1:]):
        return None  # e.g. two markers of one part that disagree: we cannot tell which one is misread
    if not err <= params.max_rms_px:
        return None
    used = [d.marker_id for d, ok in zip(dets, inliers) if ok]
    if len(used) == 1:
        # one marker left: report it as such, with its flip ratio
        j = int(np.flatnonzero(inliers)[0])
        return _pose_single(part, dets[j], specs[j], K, params)
    return PartObservation(part.name, T, len(used), 4 * len(used), err, PoseMethod.CLUSTER, tuple(used))


def estimate_part_poses(detections: Sequence[MarkerDetection], K: np.ndarray, dist: np.ndarray | None,
                        layout: FiducialLayout, params: PerceptionParams | None = None
                        ) -> list[PartObservation]:
    """One pose per part with usable markers, in the order of ``layout.parts``.

    `K` ``(3, 3)`` intrinsics and `dist` OpenCV distortion coefficients (or None) of the image the
    corners came from.  Parts without markers, or whose best pose exceeds ``params.max_rms_px``, or
    whose markers disagree with no majority, are absent.
    """
    params = params or PerceptionParams()
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    dist_arr = None if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    by_part: dict[int, list[tuple[MarkerDetection, MarkerSpec]]] = {}
    for det in detections:
        where = layout.index.get(det.marker_id)
        if where is None:
            continue
        corners = _undistort(np.asarray(det.corners, dtype=np.float64).reshape(4, 2), K, dist_arr)
        by_part.setdefault(where[0], []).append((MarkerDetection(det.marker_id, corners),
                                                 layout.parts[where[0]].markers[where[1]]))
    out: list[PartObservation] = []
    for p in sorted(by_part):
        part = layout.parts[p]
        pairs = by_part[p]
        if len(pairs) == 1:
            obs = _pose_single(part, pairs[0][0], pairs[0][1], K, params)
        else:
            obs = _pose_cluster(part, [d for d, _ in pairs], [s for _, s in pairs], K, params)
        if obs is not None:
            out.append(obs)
    return out


def detect_parts(gray: np.ndarray, K: np.ndarray, dist: np.ndarray | None, layout: FiducialLayout,
                 params: PerceptionParams | None = None) -> list[PartObservation]:
    """6D poses of the body parts seen in a ``(h, w)`` uint8 grey frame (see the module docstring)."""
    params = params or PerceptionParams()
    return estimate_part_poses(detect_markers(gray, layout, params), K, dist, layout, params)
