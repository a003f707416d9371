"""Visual self-perception: from a camera frame to 6D poses of the arm's body parts (ArUco markers).

The flow for one frame (all pure functions, no file I/O):

1. `detect_markers`: OpenCV's ArUco detector finds and decodes the marker quads; ids that are not
   in the layout are dropped; the corners are refined to sub-pixel accuracy (by default with our
   own edge-line fit, see `refine_corners_on_edges`) and a measured per-method pixel offset is
   removed, so that they are unbiased projections of the true corners.
2. `estimate_part_poses`: all corners of one part's markers go into one PnP problem.  A part seen
   through several markers is initialised from the single-marker IPPE solutions (both flips, biggest
   marker first), refined with Levenberg-Marquardt on the markers that agree with it, and the
   hypothesis explaining the most markers wins: a misread marker, a marker decoded in the wrong
   orientation or a single bad corner is an outlier that cannot corrupt the pose.  A part seen
   through one marker is posed with IPPE (planar square); its two-fold flip ambiguity is resolved by
   the cube's other faces in the image where they are visible (`_face_evidence`), else by
   reprojection error, and a coin toss between two far-apart flips is dropped rather than guessed.

Measured on rendered ``sturm6`` frames (two 200-frame logs, seeds 0 and 1; markers of 75-90 mm,
20-35 px wide at 1.2-1.7 m; ``benchmarks/bench_perception.py``), per-corner error against the exact
projection of the ground-truth corners:

=====================  =======  =========  ========  ====================  ====================
refinement             corners  median px  p95 px    mean shift (u, v) px  mean radial px (+out)
=====================  =======  =========  ========  ====================  ====================
NONE                   4123     0.81       1.68      (-0.03, -0.03)        -0.72
SUBPIX                 4119     0.57       1.35      (-0.06, -0.05)        -0.28
CONTOUR                4122     0.68       1.17      (-0.00, +0.02)        -0.69
APRILTAG               3527     0.63       1.05      (+0.44, +0.45)        -0.01
APRILTAG, offset fixed 3527     0.12       0.51      (-0.00, +0.00)        -0.01
EDGES (ours)           4120     0.13       0.51      (-0.00, +0.02)        +0.01
=====================  =======  =========  ========  ====================  ====================

NONE/SUBPIX/CONTOUR put the corners inside the true square (a marker that looks smaller looks
farther away: depth biased long by 1-3 %); that is a scale error, not a shift, and no constant
offset removes it.  APRILTAG is unbiased in scale but shifted by +0.45 px in u and v (the pixel-centre
convention of its quad fit; the intrinsics put pixel centres at integer coordinates, checked to 0.03
px by rendering); `CORNER_OFFSETS_PX` removes that shift, after which it is as accurate as ours but
finds 14 % fewer markers and is slower.  The edge-line fit (on OpenCV's unrefined quads) is unbiased
in both.  Its limit: an edge exactly parallel to the pixel grid in an image without anti-aliasing
carries no sub-pixel information (every profile crosses at the same place), so a static head-on
marker keeps an error of up to half a pixel per edge (sturm2's base markers: 23 mm in depth).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from pipeline.checks import check_fields
from pipeline.errors import ConfigError
from pipeline.transforms import invert, matrix_from_pose, rotation_angle

#: the only marker frame convention we read (see the module docstring of recorder.fiducials)
MARKER_FRAME = "opencv-aruco"


# --- layout -----------------------------------------------------------------------------------
class PartKind(str, Enum):
    """How a body part carries its markers."""

    CUBE = "cube"  # a cube with one marker on each of several faces
    MARKER = "marker"  # a single flat marker
    BUNDLE = "bundle"  # markers stuck anywhere on one rigid part, their poses learned (`pipeline.perception.bundles`)


def square_corners(size: float) -> np.ndarray:
    """``(4, 3)`` corners (m) of a square marker of side `size` in its own frame, ArUco order.

    Top-left, top-right, bottom-right, bottom-left: x right, y up in the marker image, z out of it.
    This is also the object-point order that ``cv2.SOLVEPNP_IPPE_SQUARE`` requires.
    """
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True, eq=False)
class MarkerSpec:
    """One marker on a part: `part_from_marker` ``(4, 4)``; `corners_in_part` ``(4, 3)`` m, ArUco order."""

    marker_id: int
    size: float  # side of the black square, m
    part_from_marker: np.ndarray = field(repr=False)
    corners_in_part: np.ndarray = field(repr=False)
    marker_from_part: np.ndarray = field(repr=False, init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "marker_from_part", invert(self.part_from_marker))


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

    if data is None:
        raise ConfigError(f"no {source} layout: the log has no fiducial layout attachment (was it written by "
                          "`recorder record`?)")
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


# --- markers as parts (no layout) ---------------------------------------------------------------
#: AprilTag families as the ROS detectors (apriltag_ros, isaac_ros) name them, and OpenCV's dictionaries
APRILTAG_FAMILIES = {"16h5": "DICT_APRILTAG_16h5", "25h9": "DICT_APRILTAG_25h9", "36h10": "DICT_APRILTAG_36h10",
                     "36h11": "DICT_APRILTAG_36h11"}
#: the part name of a marker that the names file does not name
MARKER_PART_PREFIX = "marker_"


def resolve_dictionary(name: str, *, option: str = "--dictionary") -> str:
    """OpenCV's predefined dictionary for `name`: an OpenCV name (``DICT_4X4_50``,
    ``DICT_APRILTAG_36h11``) or an AprilTag family as the ROS detectors write it (``tag36h11``,
    ``36h11``); a `ConfigError` naming `option` otherwise."""
    text = str(name).strip()
    family = text.lower().removeprefix("tag").removeprefix("_")
    if family in APRILTAG_FAMILIES:
        return APRILTAG_FAMILIES[family]
    if text.startswith("DICT_") and hasattr(cv2.aruco, text) and isinstance(getattr(cv2.aruco, text), int):
        return text
    known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and not n.endswith(("H5", "H9", "H10", "H11",
                                                                                          "H12")))
    raise ConfigError(f"{option} {name!r} is not an OpenCV marker dictionary; expected one of {', '.join(known)} "
                      "(or an AprilTag family such as tag36h11)")


def dictionary_size(dictionary: str) -> int:
    """How many marker ids an OpenCV predefined dictionary holds (ids are 0 .. size - 1)."""
    return int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)).bytesList.shape[0])


@dataclass(frozen=True)
class MarkerNames:
    """What a marker-names file says: a part name and a marker size (m) per marker id, where given
    (markers named alike are one part, their bundle learned: `pipeline.perception.bundles`)."""

    names: Mapping[int, str] = field(default_factory=dict)
    sizes: Mapping[int, float] = field(default_factory=dict)


def marker_names_from_yaml(data: Any, *, source: str) -> MarkerNames:
    """`MarkerNames` from a decoded names file: a mapping ``id: name`` or ``id: {name: NAME, size: M}``
    (either key may be left out). A `ConfigError` names `source` and the entry for an id that is not
    a non-negative integer, an empty or repeated name, the camera frame's name, or a size that is not
    a positive number of metres."""
    from pipeline.transforms import CAMERA_FRAME

    if data is None:
        return MarkerNames()
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a mapping of marker id to part name (e.g. '7: gripper'), got "
                          f"{type(data).__name__}")
    names: dict[int, str] = {}
    sizes: dict[int, float] = {}
    for key, value in data.items():
        if isinstance(key, bool) or not isinstance(key, (int, str)) or not str(key).strip().isdigit():
            raise ConfigError(f"{source}: key {key!r} is not a marker id (a non-negative integer)")
        marker_id = int(str(key).strip())
        name: Any = value
        if isinstance(value, Mapping):
            unknown = sorted(str(k) for k in value if k not in ("name", "size"))
            if unknown:
                raise ConfigError(f"{source}: marker {marker_id}: unknown key {unknown[0]!r} (known: name, size)")
            name = value.get("name")
            if "size" in value:
                size = value["size"]
                if isinstance(size, bool) or not isinstance(size, (int, float)) or not math.isfinite(size) \
                        or size <= 0:
                    raise ConfigError(f"{source}: marker {marker_id}: size must be a positive number of metres, "
                                      f"got {size!r}")
                sizes[marker_id] = float(size)
        if name is None:
            continue
        if not isinstance(name, (str, int)) or isinstance(name, bool) or not str(name).strip():
            raise ConfigError(f"{source}: marker {marker_id}: expected a part name, got {name!r}")
        name = str(name).strip()
        if name == CAMERA_FRAME:
            raise ConfigError(f"{source}: marker {marker_id}: {name!r} is the camera's frame, not a part")
        names[marker_id] = name
    return MarkerNames(names, sizes)


def marker_parts_layout(dictionary: str, size: float, names: MarkerNames | None = None, *,
                        source: str = "the marker names") -> FiducialLayout:
    """A layout in which every marker id of `dictionary` is a part of its own (kind ``marker``), posed
    in the marker's own frame (`square_corners`): named ``marker_<id>`` unless `names` names it, of
    side `size` (m) unless `names` gives its size. An id of `names` beyond the dictionary, or a name
    that another marker's default name already is, is a `ConfigError`."""
    if not (isinstance(size, (int, float)) and math.isfinite(size) and size > 0):
        raise ConfigError(f"--marker-size must be a positive number of metres, got {size!r}")
    names = names or MarkerNames()
    n = dictionary_size(dictionary)
    beyond = sorted(i for i in {*names.names, *names.sizes} if i >= n)
    if beyond:
        raise ConfigError(f"{source}: marker id {beyond[0]} is not in {dictionary} (ids 0..{n - 1})")
    default_names = {f"{MARKER_PART_PREFIX}{i}": i for i in range(n) if i not in names.names}
    clash = sorted(name for name in names.names.values() if name in default_names)
    if clash:
        raise ConfigError(f"{source}: {clash[0]!r} is the default name of marker {default_names[clash[0]]}; "
                          "choose another name")
    taken: dict[str, int] = {}
    for marker_id, name in sorted(names.names.items()):
        if name in taken:
            raise ConfigError(f"{source}: markers {taken[name]} and {marker_id} are both named {name!r}; "
                              "without bundle learning (--no-bundles) one marker is one part")
        taken[name] = marker_id
    parts = []
    index = {}
    for i in range(n):
        side = names.sizes.get(i, float(size))
        marker = MarkerSpec(i, side, np.eye(4), square_corners(side))
        parts.append(PartSpec(names.names.get(i, f"{MARKER_PART_PREFIX}{i}"), PartKind.MARKER, (marker,)))
        index[i] = (i, 0)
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
#: (3527 APRILTAG markers, two logs); it is subtracted from the detected corners.  Only APRILTAG's is worth removing; the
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
    # OpenCV's adaptive thresholding: window sizes (px, odd) tried from min to max in steps.  Two
    # windows, 5 and 15 px (a marker cell is 3-6 px at 1-1.7 m, a marker 20-35 px), find as many
    # markers on rendered sturm6 frames as OpenCV's default three (3, 13, 23) in 35 % less time.
    adaptive_window_min: int = 5
    adaptive_window_max: int = 15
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
    #: a marker whose best three corners' RMS error under its cluster's pose exceeds this is an outlier
    max_marker_rms_px: float = 2.0
    #: a corner whose error under its cluster's pose exceeds this is left out (p99 of good ones: 1.2 px)
    max_corner_px: float = 1.5
    #: hypothesis stage: markers within this RMS (px) of an unrefined single-marker pose count as support
    support_rms_px: float = 6.0
    #: single marker: the two IPPE flips are "close" when their error ratio exceeds this; both are
    #: then refined with Levenberg-Marquardt and the lower error wins
    flip_refine_ratio: float = 0.5
    #: single marker whose flip the other faces did not decide: dropped when the chosen flip's error
    #: is more than this fraction of the other's (1 keeps every pose)
    max_flip_ratio: float = 0.6
    #: ...unless the two flips are within this angle of each other (a marker seen nearly head-on)
    flip_tolerance_deg: float = 10.0
    #: single cube face: prefer the flip that the cube's other faces in the image support by this much
    #: (0 switches the check off); faces more oblique than the angle are not looked at
    face_evidence_margin: float = 0.3
    #: ...and drop the pose when they prefer the other flip by more than this, but less than the margin
    face_evidence_veto: float = 0.1
    face_evidence_max_angle_deg: float = 80.0
    #: several markers of one part that split into equally large disagreeing groups: drop the part
    reject_conflicts: bool = True
    #: px: floor of the corner noise in the pose uncertainty (the fit's own RMS where larger; EDGES' median
    #: corner error is 0.13 px: with 0.15 the median error is 0.4 sigma and 1 % of poses exceed 3 sigma)
    corner_sigma_px: float = 0.15

    def __post_init__(self) -> None:
        check_fields(self, "perception parameter")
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
        for name in ("max_rms_px", "max_marker_rms_px", "max_corner_px", "support_rms_px", "edge_band_cells",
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
@dataclass(frozen=True, eq=False)
class MarkerDetection:
    """A decoded marker of the layout: `corners` ``(4, 2)`` px, ArUco order, refined and offset-corrected."""

    marker_id: int
    corners: np.ndarray = field(repr=False)


class PoseMethod(str, Enum):
    """How a part's pose was found."""

    SINGLE_MARKER = "single-marker"  # IPPE on one square, flip chosen by reprojection error
    SINGLE_MARKER_FACES = "single-marker-faces"  # IPPE on one square, flip chosen by the part's other faces
    CLUSTER = "cluster"  # several markers of one rigid part in one Levenberg-Marquardt PnP


@dataclass(frozen=True, eq=False)
class PartObservation:
    """A body part's pose in one frame.

    `cam_from_part` ``(4, 4)`` maps part-frame points (m) to the camera's optical frame;
    `reprojection_px` is the RMS reprojection error over the `n_corners` corners of the `marker_ids` used.
    `flip_ratio` (single markers only, else 0) is the ratio of the chosen to the rejected IPPE
    solution's reprojection error: near 1 the corners alone barely resolve the planar flip, above 1
    the cube's other faces overruled them (`method` is then SINGLE_MARKER_FACES).
    """

    part: str
    cam_from_part: np.ndarray = field(repr=False)
    n_markers: int
    n_corners: int
    reprojection_px: float
    method: PoseMethod
    marker_ids: tuple[int, ...]
    flip_ratio: float = 0.0
    sigma_t: float = float("nan")  # m: 1-sigma 3D position uncertainty of the part's origin (from the PnP)
    sigma_r: float = float("nan")  # rad: 1-sigma 3D orientation uncertainty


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
    bad = np.asarray(~np.isfinite(out).all(-1))
    bad |= np.linalg.norm(np.where(bad[..., None], 0.0, out - c), axis=-1) > max_shift_px
    out[bad] = c[bad]
    return out


# --- pose -------------------------------------------------------------------------------------
_SQRT2 = float(np.sqrt(2.0))


def undistort_points(points: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """Pixels ``(..., 2)`` as an ideal pinhole camera with intrinsics `K` would see them."""
    if dist is None or not np.any(dist):
        return points
    return cv2.undistortPoints(points.reshape(-1, 1, 2), K, dist, P=K).reshape(points.shape)


_undistort = undistort_points


def _project(cam_from_obj: np.ndarray, obj: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``(..., n, 2)`` of points ``(n, 3)`` under transform(s) ``(..., 4, 4)``; NaN behind the camera."""
    M = K @ cam_from_obj[..., :3, :]  # (..., 3, 4)
    p = obj @ np.swapaxes(M[..., :3], -1, -2) + M[..., None, :, 3]
    z = p[..., 2:3]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(z > 1e-9, p[..., :2] / z, np.nan)


def _marker_rms(cam_from_part: np.ndarray, obj: np.ndarray, img: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Per-marker RMS reprojection error (px), ``(..., m)``, for ``(4m, 3)`` / ``(4m, 2)`` stacked corners."""
    sq = ((_project(cam_from_part, obj, K) - img) ** 2).sum(-1)
    sq = sq.reshape(sq.shape[:-1] + (-1, 4)).mean(-1)
    return np.sqrt(np.where(np.isfinite(sq), sq, np.inf))


def _rms(cam_from_part: np.ndarray, obj: np.ndarray, img: np.ndarray, K: np.ndarray) -> float:
    sq = float(((_project(cam_from_part, obj, K) - img) ** 2).sum(-1).mean())
    return float(np.sqrt(sq)) if np.isfinite(sq) else float("inf")


def _matrix(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    out[:3, 3] = np.asarray(tvec, dtype=np.float64).ravel()
    return out


def pose_uncertainty(cam_from_part: np.ndarray, obj: np.ndarray, img: np.ndarray, K: np.ndarray,
                     sigma_px: float) -> tuple[float, float]:
    """1-sigma 3D uncertainty of a PnP pose: position of the part's origin (m) and orientation (rad),
    from the reprojection Jacobian at the solution, ``sigma_px^2 (J^T J)^-1``, for object points
    ``obj (n, 3)`` (part frame, m) seen at ``img (n, 2)`` (px, undistorted) with intrinsics `K`.

    A pose perturbed by ``exp([dtheta]) R, t + dt`` moves a point ``p = R X + t`` by
    ``dtheta x (R X) + dt``: ``dt`` is exactly the origin's displacement."""
    R, tr = cam_from_part[:3, :3], cam_from_part[:3, 3]
    rx = obj @ R.T  # (n, 3)
    p = rx + tr
    z = p[:, 2]
    if len(obj) < 3 or np.any(z <= 1e-9) or not np.all(np.isfinite(p)):
        return float("nan"), float("nan")
    fx, fy = K[0, 0], K[1, 1]
    du = np.stack([fx / z, np.zeros_like(z), -fx * p[:, 0] / z**2], axis=1)  # (n, 3)
    dv = np.stack([np.zeros_like(z), fy / z, -fy * p[:, 1] / z**2], axis=1)
    skew = np.zeros((len(obj), 3, 3))  # d(dtheta x rx)/d dtheta = -[rx]x
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = rx[:, 2], -rx[:, 1], rx[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = -rx[:, 2], rx[:, 1], -rx[:, 0]
    dp = np.concatenate([skew, np.broadcast_to(np.eye(3), (len(obj), 3, 3))], axis=2)  # (n, 3, 6): [dtheta, dt]
    J = np.concatenate([np.einsum("nk,nkj->nj", du, dp), np.einsum("nk,nkj->nj", dv, dp)])  # (2n, 6)
    try:
        cov = sigma_px**2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return float("inf"), float("inf")
    return float(np.sqrt(max(np.trace(cov[3:, 3:]), 0.0))), float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0)))


def _refine_lm(cam_from_part: np.ndarray, obj: np.ndarray, img: np.ndarray, K: np.ndarray) -> np.ndarray:
    rvec = cv2.Rodrigues(cam_from_part[:3, :3])[0]
    tvec = cam_from_part[:3, 3].reshape(3, 1).copy()
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
    return _matrix(rvec, tvec)


def _ippe_part_poses(spec: MarkerSpec, corners: np.ndarray, K: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """Both IPPE solutions of one marker as ``cam_from_part``, with their RMS error (px), best first."""
    n, rvecs, tvecs, errors = cv2.solvePnPGeneric(square_corners(spec.size), corners.reshape(4, 1, 2), K, None,
                                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    marker_from_part = spec.marker_from_part
    sols = []
    for r, t, e in zip(rvecs[:n], tvecs[:n], np.asarray(errors).ravel()[:n]):
        if not (np.isfinite(r).all() and np.isfinite(t).all() and float(np.ravel(t)[2]) > 0):
            continue  # a degenerate quad
        # OpenCV's error is sqrt(sum of squared residuals / 2N); ours is per corner, sqrt(.. / N)
        sols.append((_matrix(r, t) @ marker_from_part, float(e) * _SQRT2))
    if not sols:
        # IPPE's homography decomposition breaks down for an exactly head-on square (NaN); SQPnP does
        # not, and head-on there is no flip to choose
        obj = square_corners(spec.size)
        ok, r, t = cv2.solvePnP(obj, corners.reshape(4, 1, 2), K, None, flags=cv2.SOLVEPNP_SQPNP)
        if ok and np.isfinite(r).all() and np.isfinite(t).all() and float(np.ravel(t)[2]) > 0:
            cam_from_marker = _matrix(r, t)
            sols.append((cam_from_marker @ marker_from_part, _rms(cam_from_marker, obj, corners, K)))
    sols.sort(key=lambda s: s[1])
    return sols


def _normals_and_centres(specs: Sequence[MarkerSpec]) -> tuple[np.ndarray, np.ndarray]:
    """Marker normals and centres ``(m, 3)`` in the part frame."""
    frames = np.array([s.part_from_marker for s in specs])
    return frames[:, :3, 2], frames[:, :3, 3]


def _facing(cam_from_part: np.ndarray, normals: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Cosine ``(..., m)`` between each marker's normal and its direction to the camera (> 0: facing it)."""
    Rt = np.swapaxes(cam_from_part[..., :3, :3], -1, -2)
    n_cam = normals @ Rt
    c_cam = centres @ Rt + cam_from_part[..., None, :3, 3]
    return -(n_cam * c_cam).sum(-1) / np.sqrt((c_cam * c_cam).sum(-1))


@lru_cache(maxsize=1024)
def _marker_template(dictionary: str, marker_id: int, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres ``(60, 3)`` (marker frame, m) and expected intensities ``(60,)`` (0 black, 1 white)
    of a marker with the usual one-cell white quiet zone: its 6x6 cells and the ring around them,
    without the ring's four corner cells (they overlap a neighbouring face's margin most easily)."""
    bits = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)),
                                         marker_id, 6)
    cells = np.pad(bits, 1, constant_values=255).astype(np.float64) / 255.0  # (8, 8), row 0 at the top
    cell = size / 6.0
    rows, cols = np.mgrid[0:8, 0:8]
    points = np.stack([(cols - 3.5) * cell, (3.5 - rows) * cell, np.zeros_like(cols, dtype=float)], -1)
    keep = np.ones((8, 8), dtype=bool)
    keep[[0, 0, 7, 7], [0, 7, 0, 7]] = False
    return points[keep], cells[keep]


def _face_evidence(gray: np.ndarray, cam_from_part: np.ndarray, dictionary: str, specs: Sequence[MarkerSpec],
                   K: np.ndarray, dist: np.ndarray | None, min_cos: float) -> np.ndarray:
    """How well the image shows the (undetected) markers `specs` where each of the poses
    `cam_from_part` ``(h, 4, 4)`` puts them: ``(h,)``.

    Sum over the markers facing the camera (cosine > `min_cos`) and inside the image of the square
    root of the cosine times the correlation between the image sampled at the marker's projected cell
    centres and the marker's known black/white pattern: near 0 where nothing (or an occluder) is, up
    to sqrt(cosine) where the marker is.  (Of the weightings tried on rendered logs this one separated
    right from wrong flips best; an unweighted sum trusts specks of texture on oblique faces too much.)
    It resolves the flip of a single detected cube face: the two IPPE solutions put the neighbouring
    faces on opposite sides of it.
    """
    poses = np.asarray(cam_from_part).reshape(-1, 4, 4)
    out = np.zeros(len(poses))
    if not specs:
        return out
    h, w = gray.shape
    cos = _facing(poses, *_normals_and_centres(specs))  # (h, m)
    templates = [_marker_template(dictionary, s.marker_id, s.size) for s in specs]
    jobs = [(i, j) for i in range(len(poses)) for j in range(len(specs)) if cos[i, j] > min_cos]
    if not jobs:
        return out
    uvs = []
    for i, j in jobs:
        cam_from_marker = poses[i] @ specs[j].part_from_marker
        points = templates[j][0]
        if dist is None or not np.any(dist):
            uvs.append(_project(cam_from_marker, points, K))
        else:
            rvec = cv2.Rodrigues(cam_from_marker[:3, :3])[0]
            uvs.append(cv2.projectPoints(points, rvec, cam_from_marker[:3, 3], K, dist)[0].reshape(-1, 2))
    uv = np.array(uvs)  # (jobs, 60, 2)
    inside = (np.isfinite(uv).all(-1) & (uv >= 0).all(-1) & (uv[..., 0] <= w - 1) & (uv[..., 1] <= h - 1)).all(-1)
    uv32 = np.where(np.isfinite(uv), uv, 0).astype(np.float32)
    seen = cv2.remap(gray, uv32[..., 0], uv32[..., 1], cv2.INTER_LINEAR).astype(np.float64)  # (jobs, 60)
    expected = np.array([templates[j][1] for _, j in jobs])
    seen_c = seen - seen.mean(1, keepdims=True)
    exp_c = expected - expected.mean(1, keepdims=True)
    denom = np.sqrt((seen_c**2).mean(1) * (exp_c**2).mean(1))
    corr = np.where(inside & (denom > 1e-6), (seen_c * exp_c).mean(1) / np.maximum(denom, 1e-12), 0.0)
    for (i, j), c in zip(jobs, corr):
        out[i] += np.sqrt(cos[i, j]) * c
    return out


@dataclass(frozen=True, eq=False)
class _Frame:
    """What the pose stage knows about the frame (for the face evidence)."""

    K: np.ndarray
    dist: np.ndarray | None
    gray: np.ndarray | None
    dictionary: str


def _pose_single(part: PartSpec, det: MarkerDetection, spec: MarkerSpec, frame: _Frame,
                 params: PerceptionParams) -> PartObservation | None:
    K = frame.K
    sols = _ippe_part_poses(spec, det.corners, K)
    if not sols:
        return None
    method = PoseMethod.SINGLE_MARKER
    if len(sols) == 2:
        obj = spec.corners_in_part
        if sols[0][1] > params.flip_refine_ratio * sols[1][1]:
            # close call: polish both flips (each is a local minimum) and compare again
            polished = [_refine_lm(T, obj, det.corners, K) for T, _ in sols]
            sols = sorted(((T, _rms(T, obj, det.corners, K)) for T in polished), key=lambda s: s[1])
        others = [m for m in part.markers if m.marker_id != spec.marker_id]
        if frame.gray is not None and others and params.face_evidence_margin > 0:
            min_cos = float(np.cos(np.radians(params.face_evidence_max_angle_deg)))
            evidence = _face_evidence(frame.gray, np.array([T for T, _ in sols]), frame.dictionary, others, K,
                                      frame.dist, min_cos)
            lean = evidence[1] - evidence[0]  # > 0: the faces prefer the flip that fits the corners worse
            if abs(lean) > params.face_evidence_margin:
                method = PoseMethod.SINGLE_MARKER_FACES
                if lean > 0:
                    sols = [sols[1], sols[0]]
            elif lean > params.face_evidence_veto:
                return None  # corners and faces disagree, neither clearly
    (cam_from_part, rms), other_rms = sols[0], (sols[1][1] if len(sols) == 2 else float("inf"))
    if not rms <= params.max_rms_px:
        return None
    ratio = rms / other_rms if other_rms > 0 else 1.0
    if method is PoseMethod.SINGLE_MARKER and ratio > params.max_flip_ratio and len(sols) == 2:
        apart = float(np.degrees(rotation_angle(sols[0][0][:3, :3].T @ sols[1][0][:3, :3])))
        if apart > params.flip_tolerance_deg:
            return None  # a coin toss between poses this far apart: no pose is better than a wrong one
    st, sr = pose_uncertainty(cam_from_part, spec.corners_in_part, det.corners, K, max(rms, params.corner_sigma_px))
    return PartObservation(part.name, cam_from_part, 1, 4, rms, method, (det.marker_id,), ratio, st, sr)


def _fit_cluster(T: np.ndarray, inliers: np.ndarray, obj: np.ndarray, img: np.ndarray, K: np.ndarray,
                 geometry: tuple[np.ndarray, np.ndarray], params: PerceptionParams
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg-Marquardt from `T` on the `inliers` markers, re-deciding inliers until stable.

    A marker is an inlier when it faces the camera and the RMS error of its best three corners is
    below ``max_marker_rms_px``; an inlier's corner is used when its error is below ``max_corner_px``,
    and a marker with fewer than three usable corners is an outlier.  Returns the pose, the inlier
    markers ``(m,)`` and the corners used ``(4m,)``.
    """
    corners = np.repeat(inliers, 4)
    for _ in range(5):
        if corners.sum() < 4:
            break  # one marker's three corners: the caller poses that marker on its own
        T = _refine_lm(T, obj[corners], img[corners], K)
        resid = np.linalg.norm(_project(T, obj, K) - img, axis=-1)
        resid = np.where(np.isfinite(resid), resid, np.inf).reshape(-1, 4)
        best3 = np.sqrt((np.sort(resid, axis=1)[:, :3] ** 2).mean(1))
        good = resid < params.max_corner_px
        new_inliers = (best3 < params.max_marker_rms_px) & (_facing(T, *geometry) > 0) & (good.sum(1) >= 3)
        new_corners = (good & new_inliers[:, None]).reshape(-1)
        if not new_inliers.any() or (np.array_equal(new_inliers, inliers) and np.array_equal(new_corners, corners)):
            return T, new_inliers, new_corners
        inliers, corners = new_inliers, new_corners
    return T, inliers, corners


def _pose_cluster(part: PartSpec, dets: Sequence[MarkerDetection], specs: Sequence[MarkerSpec], frame: _Frame,
                  params: PerceptionParams) -> PartObservation | None:
    K = frame.K
    obj = np.concatenate([s.corners_in_part for s in specs])
    img = np.concatenate([d.corners for d in dets])
    geometry = _normals_and_centres(specs)
    # hypotheses: both IPPE flips of each marker, biggest marker first, as part poses scored by the
    # markers they explain; a marker that an evaluated hypothesis already explains adds nothing new
    areas = [abs(float(cv2.contourArea(d.corners.astype(np.float32)))) for d in dets]
    results: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]] = []  # inliers, pose, corners, rms
    for j in (int(i) for i in np.argsort(areas)[::-1]):
        if any(r[0][j] for r in results):
            if results[0][0].all():
                break  # everything is explained
            continue
        for T0, _ in _ippe_part_poses(specs[j], dets[j].corners, K):
            support = (_marker_rms(T0, obj, img, K) < params.support_rms_px) & (_facing(T0, *geometry) > 0)
            # a hypothesis supported only by markers an evaluated one already explains cannot beat it
            if not support.any() or any(not np.any(support & ~r[0]) for r in results):
                continue
            T, inliers, corners = _fit_cluster(T0, support, obj, img, K, geometry, params)
            if inliers.any() and corners.sum() >= 4:
                results.append((inliers, T, corners, _rms(T, obj[corners], img[corners], K)))
        results.sort(key=lambda r: (-int(r[0].sum()), r[3]))
    if not results:
        return None
    inliers, T, corners, err = results[0]
    if params.reject_conflicts and any(int(r[0].sum()) == int(inliers.sum()) and not np.any(r[0] & inliers)
                                       for r in results[1:]):
        return None  # e.g. two markers of one part that disagree: we cannot tell which one is misread
    used = [int(j) for j in np.flatnonzero(inliers)]
    if len(used) == 1:
        # one marker left: pose it as such (flip resolution, flip ratio)
        return _pose_single(part, dets[used[0]], specs[used[0]], frame, params)
    if not err <= params.max_rms_px:
        return None
    st, sr = pose_uncertainty(T, obj[corners], img[corners], K, max(err, params.corner_sigma_px))
    return PartObservation(part.name, T, len(used), int(corners.sum()), err, PoseMethod.CLUSTER,
                           tuple(dets[j].marker_id for j in used), 0.0, st, sr)


def estimate_part_poses(detections: Sequence[MarkerDetection], K: np.ndarray, dist: np.ndarray | None,
                        layout: FiducialLayout, params: PerceptionParams | None = None,
                        gray: np.ndarray | None = None) -> list[PartObservation]:
    """One pose per part with usable markers, in the order of ``layout.parts``.

    `K` ``(3, 3)`` intrinsics and `dist` OpenCV distortion coefficients (or None) of the image the
    corners came from; `gray`, that image, lets a single detected cube face's flip be checked against
    the cube's other faces (see `_face_evidence`).  Parts without markers, whose best pose exceeds
    ``params.max_rms_px``, or whose markers disagree with no majority, are absent.
    """
    params = params or PerceptionParams()
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    dist_arr = None if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    frame = _Frame(K, dist_arr, gray, layout.dictionary)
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
            obs = _pose_single(part, pairs[0][0], pairs[0][1], frame, params)
        else:
            obs = _pose_cluster(part, [d for d, _ in pairs], [s for _, s in pairs], frame, params)
        if obs is not None:
            out.append(obs)
    return out


def detect_parts(gray: np.ndarray, K: np.ndarray, dist: np.ndarray | None, layout: FiducialLayout,
                 params: PerceptionParams | None = None) -> list[PartObservation]:
    """6D poses of the body parts seen in a ``(h, w)`` uint8 grey frame (see the module docstring)."""
    params = params or PerceptionParams()
    return estimate_part_poses(detect_markers(gray, layout, params), K, dist, layout, params, gray)


class ImageDetector:
    """One camera's perception with its layout and parameters bound: frames in, part poses out.

    `layout` is a `FiducialLayout` or the decoded ``fiducials.json`` attachment (None: a `ConfigError`
    saying the log has none).
    """

    def __init__(self, layout: FiducialLayout | Mapping[str, Any] | None,
                 params: PerceptionParams | None = None) -> None:
        self.layout = layout if isinstance(layout, FiducialLayout) else layout_from_json(layout)
        self.params = params or PerceptionParams()

    def detect(self, gray: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None) -> list[PartObservation]:
        return detect_parts(gray, K, dist, self.layout, self.params)

    def detect_frame(self, gray: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None) -> FrameResult:
        """The markers found in a ``(h, w)`` uint8 frame and the part poses made of them."""
        markers = detect_markers(gray, self.layout, self.params)
        return FrameResult(tuple(markers), tuple(estimate_part_poses(markers, K, dist, self.layout, self.params, gray)))

    def detect_compressed(self, data: bytes, K: np.ndarray, dist: np.ndarray | None = None
                          ) -> list[PartObservation] | None:
        """Poses from PNG/JPEG bytes (a ``sensor_msgs/CompressedImage``'s data); None if undecodable."""
        from pipeline.perception.images import decode_gray

        gray = decode_gray(data)
        return None if gray is None else self.detect(gray, K, dist)


@dataclass(frozen=True)
class FrameResult:
    """What perception found in one frame."""

    markers: tuple[MarkerDetection, ...]
    parts: tuple[PartObservation, ...]
