"""The contracts between stages: every table and every JSON document they exchange, declared once.

Tables are Parquet files with the pyarrow schemas below; JSON documents are pydantic models (typed,
checked on read and on write). Every document carries its ``format`` and ``format_version``; a
reader refuses a document of another format or version with one line that names the file, instead
of misreading it. `pipeline.io.files` reads and writes them atomically; the reference page of the
docs (docs/reference/contracts.md) is generated from this module (`contracts_markdown`) and a test
checks that it is up to date.

Conventions (the project's): a pose is ``tx, ty, tz, qx, qy, qz, qw`` (metres, ROS quaternion
order) in a named frame; time is integer nanoseconds ``t_ns``; lengths in JSON are metres unless a
key ends in ``_mm``; angles are radians unless a key ends in ``_deg``.
"""
from __future__ import annotations

import json
import typing
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import pyarrow as pa
from pydantic import BaseModel, ConfigDict, Field, model_validator

from pipeline import __version__
from pipeline.errors import LogFormatError
from pipeline.io.topics import TOPIC_CAMERA_INFO as TOPIC_CAMERA_INFO
from pipeline.io.topics import TOPIC_COMMAND as TOPIC_COMMAND
from pipeline.io.topics import TOPIC_EVENTS as TOPIC_EVENTS
from pipeline.io.topics import TOPIC_GROUND_TRUTH as TOPIC_GROUND_TRUTH

# --- the log ---------------------------------------------------------------------------------------
# MCAP files (or ROS bags) with ROS 2 messages of standard types; the recorder writes them, extract
# reads them. A real robot's log needs only the command topic and either images with camera info
# or part poses (see docs/reference/logs.md).
from pipeline.io.topics import (  # the log's topics, declared where a command's defaults can read them cheaply
    TOPIC_IMAGE as TOPIC_IMAGE,
)
from pipeline.io.topics import TOPIC_JOINT_STATE as TOPIC_JOINT_STATE
from pipeline.io.topics import TOPIC_OBSERVED as TOPIC_OBSERVED
from pipeline.io.topics import TOPIC_ROBOT_DESCRIPTION as TOPIC_ROBOT_DESCRIPTION
from pipeline.io.topics import TOPIC_TARGET as TOPIC_TARGET
from pipeline.io.topics import TOPIC_TF as TOPIC_TF
from pipeline.io.topics import TOPIC_TF_STATIC as TOPIC_TF_STATIC
from pipeline.io.topics import TOPIC_WAYPOINTS as TOPIC_WAYPOINTS

TYPE_COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
TYPE_IMAGE = "sensor_msgs/msg/Image"
TYPE_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TYPE_JOINT_STATE = "sensor_msgs/msg/JointState"
TYPE_TF = "tf2_msgs/msg/TFMessage"
TYPE_STRING = "std_msgs/msg/String"
TYPE_POSE_ARRAY = "geometry_msgs/msg/PoseArray"
TYPE_POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TYPE_MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
TYPE_ROS_LOG = "rcl_interfaces/msg/Log"

#: topics that carry ground truth: the learning stages never read them.
GROUND_TRUTH_TOPICS = (TOPIC_JOINT_STATE, TOPIC_GROUND_TRUTH, TOPIC_EVENTS, TOPIC_TF, TOPIC_TF_STATIC,
                       TOPIC_ROBOT_DESCRIPTION)
#: the world frame of ``/tf`` and ``/tf_static``: the URDF's root link hangs from it, and so does the camera
WORLD_FRAME = "world"

# --- annotations (``pipeline detect --annotations``): the results, time-aligned with the input log --
ANNOTATIONS_FILE = "annotations.mcap"
#: the learned tree's prediction of every body part, as frames ``predicted/<part>`` under ``camera_optical``
PREDICTED_FRAME_PREFIX = "predicted/"
TOPIC_DETECT_EVENTS = "/detect/events"  # std_msgs/String: one JSON EventDoc per event change
TOPIC_DETECT_LOG = "/detect/log"  # rcl_interfaces/Log: the same in words, for Foxglove's Log panel
TOPIC_DETECT_MARKERS = "/detect/markers"  # visualization_msgs/MarkerArray: the tree's edges, failing ones red
TOPIC_DETECT_STATUS = "/detect/status"  # std_msgs/String: JSON per step (tree valid, tree id, errors)
TOPIC_DETECT_EE_ERROR = "/detect/end_effector_error"  # std_msgs/Float64 (m, NaN where unseen), for the Plot panel
TYPE_FLOAT64 = "std_msgs/msg/Float64"

#: MCAP metadata record describing the recording (string values; JSON where structured).
METADATA_RECORDING = "recording"

#: attachments; those in GROUND_TRUTH_ATTACHMENTS are for evaluation only.
ATTACHMENT_URDF = "robot.urdf"
ATTACHMENT_FIDUCIALS = "fiducials.json"
ATTACHMENT_CAMERA = "camera.json"
ATTACHMENT_ARM_SPEC = "arm.yaml"
ATTACHMENT_SCENARIO = "scenario.yaml"
ATTACHMENT_GROUND_TRUTH = "ground_truth.json"
GROUND_TRUTH_ATTACHMENTS = (ATTACHMENT_URDF, ATTACHMENT_ARM_SPEC, ATTACHMENT_SCENARIO, ATTACHMENT_GROUND_TRUTH)


@dataclass(frozen=True)
class LogMessage:
    topic: str
    typename: str
    log_time_ns: int
    message: Any


@dataclass(frozen=True)
class LogGap:
    """Where a log reader had to skip messages (a damaged chunk, an undecodable message), in stream
    order: `lost` counts the messages per topic where the file still tells, None where it does not."""

    lost: dict[str, int] | None
    reason: str


@dataclass
class LogHeader:
    """What a log says about itself before its first message."""

    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    damaged: dict[str, str] = field(default_factory=dict)  # attachment name -> what is wrong ("": unknown name)

    def recording(self) -> dict[str, str]:
        return self.metadata.get(METADATA_RECORDING, {})

    def attachment(self, name: str) -> bytes | None:
        """An attachment's bytes (None if the log has none of that name); a damaged one is a
        `LogFormatError` naming it."""
        data = self.attachments.get(name)
        if data is None and name in self.damaged:
            raise LogFormatError(f"the log's {name} attachment is {self.damaged[name]}")
        if data is None and "" in self.damaged:
            raise LogFormatError(f"the log has no {name} attachment that could be read: the records before its first "
                                 "chunk are damaged (it may have been one of them)")
        return data

    def json_attachment(self, name: str) -> Any | None:
        """A JSON attachment decoded (None if the log has none of that name); a damaged one is a
        `LogFormatError` naming it."""
        data = self.attachment(name)
        if data is None:
            return None
        try:
            return json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
            raise LogFormatError(f"the log's {name} attachment is not valid JSON (a damaged file?)") from None


# --- tables ------------------------------------------------------------------------------------
RESERVED_COLUMNS = ("step", "t_ns")

#: ``observations.parquet`` (extract): one row per (step, observed body part); the pose is
#: cam_from_part in ``camera_optical``. A part not seen at a step has no row. The translation is
#: always finite; the quaternion is a unit quaternion or all NaN (a position without orientation:
#: a part with such a row is a position-only part, whose models predict its origin alone and which
#: hangs as a leaf of the body schema from a part whose orientation is observed).
OBSERVATIONS = pa.schema([
    pa.field("step", pa.int64(), metadata={"doc": "step index (0-based, in log order)"}),
    pa.field("t_ns", pa.int64(), metadata={"doc": "log time of the frame (ns)"}),
    pa.field("part", pa.string(), metadata={"doc": "body part name"}),
    pa.field("tx", pa.float64(), metadata={"doc": "translation x (m)"}),
    pa.field("ty", pa.float64(), metadata={"doc": "translation y (m)"}),
    pa.field("tz", pa.float64(), metadata={"doc": "translation z (m)"}),
    pa.field("qx", pa.float64(),
             metadata={"doc": "quaternion x; all four NaN: the orientation is not observed (a position only, e.g. a "
                              "motion-capture marker); the part is then learned from its positions alone"}),
    pa.field("qy", pa.float64(), metadata={"doc": "quaternion y"}),
    pa.field("qz", pa.float64(), metadata={"doc": "quaternion z"}),
    pa.field("qw", pa.float64(), metadata={"doc": "quaternion w (>= 0)"}),
    pa.field("n_markers", pa.int32(), metadata={"doc": "markers fused into this pose (0: given as a pose by the log)"}),
    pa.field("reprojection_px", pa.float64(),
             metadata={"doc": "RMS reprojection error of the fused PnP (NaN: not from images)"}),
    pa.field("sigma_t_m", pa.float64(),
             metadata={"doc": "1-sigma 3D position uncertainty of the pose, from the PnP's reprojection Jacobian "
                              "(NaN: unknown, e.g. a pose given by the log)"}),
    pa.field("sigma_r_rad", pa.float64(), metadata={"doc": "1-sigma 3D orientation uncertainty (NaN: unknown)"}),
])
#: the columns an observations table needs (older extractions lack the uncertainty columns)
OBSERVATIONS_REQUIRED = pa.schema([f for f in OBSERVATIONS if f.name not in ("sigma_t_m", "sigma_r_rad")])

#: ``actions.parquet`` (extract): one row per step, the requested value of each commanded joint
#: (rad, or m for a prismatic joint) in columns named by the joints, after ``step`` and ``t_ns``.
ACTIONS_HEAD = pa.schema([
    pa.field("step", pa.int64(), metadata={"doc": "step index"}),
    pa.field("t_ns", pa.int64(), metadata={"doc": "log time of the frame the command is paired with (ns)"}),
])


def actions_schema(joints: typing.Iterable[str]) -> pa.Schema:
    """``actions.parquet`` with a float64 column per commanded joint."""
    return pa.schema(list(ACTIONS_HEAD) + [pa.field(j, pa.float64()) for j in joints])


#: ``candidates.parquet`` (fit; also written by detect for the schema it learned): one row per
#: candidate local model (a pair of parts and an action subset).
CANDIDATES = pa.schema([
    pa.field("part_a", pa.string(), metadata={"doc": "the model predicts a_from_b (Z_a->b)"}),
    pa.field("part_b", pa.string(), metadata={"doc": "second part"}),
    pa.field("actions", pa.list_(pa.string()), metadata={"doc": "the action subset (joint names)"}),
    pa.field("complexity", pa.int32(), metadata={"doc": "number of actions"}),
    pa.field("kind", pa.string(), metadata={"doc": "the kind chosen: kinematic, corrected or gp"}),
    pa.field("n_train", pa.int32(), metadata={"doc": "training samples (steps where both parts were seen)"}),
    pa.field("n_test", pa.int32(), metadata={"doc": "held-out samples"}),
    pa.field("error_t", pa.float64(), metadata={"doc": "mean held-out translational error (m)"}),
    pa.field("error_r", pa.float64(), metadata={"doc": "mean held-out rotational error (rad)"}),
    pa.field("error_eq6", pa.float64(), metadata={"doc": "the paper's Eq. 6 error"}),
    pa.field("valid", pa.bool_(), metadata={"doc": "both errors below the thresholds, enough samples"}),
    pa.field("log_q", pa.float64(), metadata={"doc": "the paper's model quality (Eq. 8)"}),
    pa.field("model_file", pa.string(), metadata={"doc": "the .npz holding the model, relative to the directory"}),
    pa.field("model_index", pa.int32(), metadata={"doc": "the model's index in that file"}),
    pa.field("alt_kinds", pa.list_(pa.string()), metadata={"doc": "every kind fitted for this candidate"}),
    pa.field("alt_error_t", pa.list_(pa.float64()), metadata={"doc": "their held-out translational errors (m)"}),
    pa.field("alt_error_r", pa.list_(pa.float64()), metadata={"doc": "their held-out rotational errors (rad)"}),
    pa.field("translation_only", pa.bool_(),
             metadata={"doc": "part_b is seen as positions only: the model predicts its origin in part_a's frame, "
                              "error_r is NaN and validity judges the translation alone"}),
])
#: the columns a candidates table needs (older tables lack the kinds and the translation-only flag)
CANDIDATES_REQUIRED = pa.schema([f for f in CANDIDATES if f.name not in ("kind", "alt_kinds", "alt_error_t",
                                                                          "alt_error_r", "translation_only")])

#: one tree edge's status in a timeline row
TIMELINE_EDGE = pa.struct([
    pa.field("label", pa.string()), pa.field("error_t", pa.float64()), pa.field("error_r", pa.float64()),
    pa.field("window_t", pa.float64()), pa.field("window_r", pa.float64()), pa.field("valid", pa.bool_()),
    # what the test judges (the window means m / rad, or the CUSUM statistics) and the edge's thresholds
    pa.field("statistic_t", pa.float64()), pa.field("statistic_r", pa.float64()),
    pa.field("threshold_t", pa.float64()), pa.field("threshold_r", pa.float64()),
])

#: ``timeline.parquet`` (detect): one row per replayed step, what the monitor knew after it.
TIMELINE = pa.schema([
    pa.field("step", pa.int64(), metadata={"doc": "the log's step"}),
    pa.field("learning", pa.bool_(), metadata={"doc": "still buffering steps to learn the first schema"}),
    pa.field("tree_valid", pa.bool_(), metadata={"doc": "a valid tree holds after the step"}),
    pa.field("tree_id", pa.int32(), metadata={"doc": "the tree in use (trees.json; -1 while learning)"}),
    pa.field("invalid_run", pa.int32(), metadata={"doc": "consecutive steps without a valid tree"}),
    pa.field("n_models", pa.int32(), metadata={"doc": "local models held"}),
    pa.field("n_training", pa.int32(), metadata={"doc": "of which still learning"}),
    pa.field("end_effector_error_t", pa.float64(), metadata={"doc": "prediction error of the end-effector (m)"}),
    pa.field("end_effector_error_r", pa.float64(), metadata={"doc": "(rad); NaN where it was not seen"}),
    pa.field("edges", pa.list_(TIMELINE_EDGE),
             metadata={"doc": "the tree's edges: label, this step's and the window's errors, verdict"}),
])

#: ``markers.parquet`` (extract, rendered logs): the marker corners perception found, one row per
#: (step, marker), so that the report can draw them without detecting again.
MARKERS = pa.schema([
    pa.field("step", pa.int64(), metadata={"doc": "step index"}),
    pa.field("marker_id", pa.int32(), metadata={"doc": "fiducial id"}),
    pa.field("part", pa.string(), metadata={"doc": "the body part it belongs to"}),
    pa.field("corners_px", pa.list_(pa.float64(), 8),
             metadata={"doc": "the four corners u0, v0, ..., u3, v3 (px), ArUco order"}),
])

#: ``fleet.parquet`` (detect with several inputs): one row per input, written at the end of the run;
#: a log that failed has status ``failed`` and its error, and nulls where it has no figure.
FLEET = pa.schema([
    pa.field("input", pa.string(), metadata={"doc": "the log (or extraction) as given"}),
    pa.field("output", pa.string(), metadata={"doc": "its run directory"}),
    pa.field("arm", pa.string(), metadata={"doc": "the arm named by the log's recording metadata (null: unknown)"}),
    pa.field("status", pa.string(), metadata={"doc": "ok or failed"}),
    pa.field("error", pa.string(), metadata={"doc": "the one-line error of a failed input (null: ok)"}),
    pa.field("steps", pa.int64(), metadata={"doc": "steps replayed"}),
    pa.field("detections", pa.int32(), metadata={"doc": "events detected"}),
    pa.field("detected_steps", pa.list_(pa.int64()), metadata={"doc": "detected_step of each event"}),
    pa.field("delays", pa.list_(pa.int64()),
             metadata={"doc": "detection delay (steps) of each ground-truth event that was detected"}),
    pa.field("false_detections", pa.int32(), metadata={"doc": "detections before the first ground-truth event"}),
    pa.field("valid_tree_fraction", pa.float64(), metadata={"doc": "fraction of steps with a valid tree"}),
    pa.field("end_effector_error_median_m", pa.float64(),
             metadata={"doc": "median end-effector prediction error over the log (m)"}),
    pa.field("seconds", pa.float64(), metadata={"doc": "wall-clock time of the task"}),
    pa.field("peak_rss_mb", pa.float64(),
             metadata={"doc": "peak resident memory of the worker process after the task (MB)"}),
    pa.field("worker", pa.string(), metadata={"doc": "where the task ran (host:pid, or a Dask worker address)"}),
])

TABLES: dict[str, pa.Schema] = {"observations.parquet": OBSERVATIONS, "actions.parquet": ACTIONS_HEAD,
                                "candidates.parquet": CANDIDATES, "timeline.parquet": TIMELINE,
                                "markers.parquet": MARKERS, "fleet.parquet": FLEET}


# --- documents ---------------------------------------------------------------------------------
class Part(BaseModel):
    """A nested part of a document (no format of its own)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Document(Part):
    """A JSON file of its own: declares its ``format`` and ``format_version``."""

    FORMAT: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    FILE: ClassVar[str] = ""  # the usual file name
    WRITER: ClassVar[str] = ""  # what writes it (for error messages)
    WHAT: ClassVar[str] = "document"  # what it is, in words

    format: str = ""
    format_version: int = 0

    @model_validator(mode="before")
    @classmethod
    def _stamp(cls, data: Any) -> Any:
        if isinstance(data, dict):
            data = dict(data)
            data.setdefault("format", cls.FORMAT)
            data.setdefault("format_version", cls.VERSION)
        return data

    @model_validator(mode="after")
    def _check_format(self) -> Document:
        if self.format != self.FORMAT:
            raise ValueError(f"format is {self.format!r}, expected {self.FORMAT!r} ({self.FILE} written by "
                             f"{self.WRITER})")
        if self.format_version != self.VERSION:
            raise ValueError(f"format_version is {self.format_version}, this pipeline reads version {self.VERSION}; "
                             f"rerun {self.WRITER}")
        return self


class Provenance(Part):
    """Where a file came from: the stage, its input and the parameters it ran with."""

    version: str = __version__
    stage: str
    input: str
    input_sha256: str | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    upstream: list[Provenance] = Field(default_factory=list)  # the provenance of the inputs, if known


class ErrorStats(Part):
    median: float
    p95: float


class ErrorVsTruth(Part):
    """Observations against the log's ground truth (evaluation only)."""

    translation_mm: ErrorStats
    rotation_deg: ErrorStats | None = None  # None: no observation had an orientation


class LatencyDoc(Part):
    """How the camera's latency (exposure to stamp) was found (`pipeline.perception.timing`)."""

    method: Literal["estimated", "given", "none"]  # none: commands held, or too little motion (latency 0)
    note: str = ""
    #: RMS of the positions' residuals in windows of the log, at the latency and at 0 (estimated only)
    residual_mm: float | None = None
    residual_at_zero_mm: float | None = None


class DamageDoc(Part):
    """What extract could not read from a damaged log, and what it dropped as invalid (all zero for
    an intact log; `pipeline extract --strict` fails instead of skipping anything)."""

    total: int = 0  # chunks + records + messages skipped + unaccounted, + 1 if the data section's CRC does not match
    chunks_skipped: int = 0
    records_skipped: int = 0  # other records (attachments, metadata, indexes, records inside a chunk)
    messages_skipped: int = 0  # undecodable messages of the topics read
    bytes_skipped: int = 0
    data_crc: Literal["ok", "mismatch", "absent", "unchecked"] = "absent"  # unchecked: damage came first
    summary_section: str = "absent"  # "used", "absent", or "ignored: why" (then the file was scanned)
    topics: dict[str, int] = Field(default_factory=dict)  # messages lost per topic, where the file still tells
    unknown_losses: int = 0  # skipped spans whose content the file no longer tells
    out_of_place: int = 0  # records skipped (of records_skipped) that stand where the format puts none
    unaccounted: int = 0  # message counts that disagree with the summary's statistics (1 each way)
    steps_lost: int | None = 0  # frames lost to damage (None: unknown, later steps are renumbered)
    invalid: dict[str, int] = Field(default_factory=dict)  # valid messages with invalid content, by kind
    reasons: list[str] = Field(default_factory=list)  # the first few, one line each

    @property
    def skipped(self) -> int:
        """Everything `--strict` refuses: damage and invalid content."""
        return self.total + sum(self.invalid.values())


class BundleDoc(Part):
    """A part learned as a bundle of markers (or tag ids) that move rigidly together: its markers
    (the first one's frame is the part's) and each one's median residual in it (None: never seen
    with another of them)."""

    markers: list[str]
    residual_mm: dict[str, float | None]
    residual_deg: dict[str, float | None]


class ExtractSummary(Document):
    """``summary.json`` beside extract's tables (also written by `import-measurements`)."""

    FORMAT: ClassVar[str] = "bodyschema.extract"
    FILE: ClassVar[str] = "summary.json"
    WRITER: ClassVar[str] = "`pipeline extract`"
    WHAT: ClassVar[str] = "extraction summary"

    provenance: Provenance
    source: Literal["images", "poses", "measurements"]
    frames_read: int
    steps: int
    truncated: bool
    frames_without_command: int = 0
    undecodable_images: int = 0
    non_finite_poses_dropped: int = 0
    damage: DamageDoc = Field(default_factory=DamageDoc)
    joints: list[str]
    parts: list[str]
    detection_rate: dict[str, float]
    #: parts found in the log (marker or tag ids) but seen in fewer than ``min_visibility`` of the steps,
    #: left out of the tables: part -> fraction of steps seen
    parts_left_out: dict[str, float] = Field(default_factory=dict)
    error_vs_ground_truth: ErrorVsTruth | None = None
    ground_truth_events: list[dict[str, Any]] | None = None  # the log's scenario events (evaluation only)
    #: parts learned as bundles of several markers (marker mode, tag detections): part -> its bundle;
    #: the learned layout is ``layout.json`` beside the tables (camera frames)
    bundles: dict[str, BundleDoc] = Field(default_factory=dict)
    #: markers left out of a bundle they did not move rigidly with, named markers never seen
    bundle_warnings: list[str] = Field(default_factory=list)
    #: s from a frame's exposure to its stamp: frames were paired with the commands at ``stamp - latency``
    camera_latency_s: float = 0.0
    blurred_poses_dropped: int = 0  # poses smeared over more than ``max_blur_mm`` during the exposure
    camera_latency: LatencyDoc | None = None
    #: what the user should know about the log's commands (a command topic that looks measured)
    warnings: list[str] = Field(default_factory=list)
    tables: dict[str, str] = Field(default_factory=dict)  # file name -> sha256: the set belongs together


class NoiseEstimate(Part):
    """The observation noise estimated from the best candidate of every part (`--theta auto`); the
    rotation is None when no part's orientation is observed (positions only)."""

    translation_rms_3d_m: float
    rotation_rms_3d_rad: float | None
    mean_best_error_t_m: float
    mean_best_error_r_rad: float | None
    #: parts seen far more rarely than the median part (`--theta auto` leaves them out of the estimate)
    left_out: list[str] = Field(default_factory=list)
    #: parts no candidate can explain (moved by more actions than any candidate has): their best
    #: error is a weak model's, not the noise, and is left out of the estimate
    weak_left_out: list[str] = Field(default_factory=list)


class FitDiagnostics(Part):
    joints_not_excited: list[str] = Field(default_factory=list)
    visibility: dict[str, float] = Field(default_factory=dict)
    #: parts that every pair they form shows moved by more actions than max_complexity (from the data,
    #: a linear test per action): part -> the fewest actions moving one of its pairs
    needs_more_actions: dict[str, list[str]] = Field(default_factory=dict)


class FitInfo(Document):
    """``fit.json``: what `pipeline fit` learned from and decided (thresholds, noise)."""

    FORMAT: ClassVar[str] = "bodyschema.fit"
    FILE: ClassVar[str] = "fit.json"
    WRITER: ClassVar[str] = "`pipeline fit`"
    WHAT: ClassVar[str] = "fit summary"

    provenance: Provenance
    parts: list[str]
    joints: list[str]
    joint_ranges: dict[str, tuple[float, float]]
    theta_t_m: float = Field(gt=0)
    theta_r_rad: float = Field(gt=0)
    theta_source: Literal["auto", "params"]
    noise_estimate: NoiseEstimate
    n_steps: int
    n_train: int
    n_test: int
    n_candidates: int
    n_valid: int
    #: the fit's time, for the command's message; never stored (fit.json is the same on every run of the
    #: same input, so DVC sees no change)
    fit_seconds: float | None = None
    diagnostics: FitDiagnostics = Field(default_factory=FitDiagnostics)
    position_only: list[str] = Field(default_factory=list)  # parts seen as positions only (leaves of the tree)
    #: file -> sha256 of its content (a model file: of its arrays): the set belongs together
    files: dict[str, str] = Field(default_factory=dict)


class Thresholds(Part):
    theta_t_m: float
    theta_r_rad: float


class PoseDoc(Part):
    """A transform as translation ``t`` (m) and quaternion ``q`` (x, y, z, w)."""

    t: tuple[float, float, float]
    q: tuple[float, float, float, float]


class JointDoc(Part):
    """One joint of a learned kinematic model, at command 0, in the frame of the part it was fitted
    from (``fitted_as[0]``): what a reader (or a URDF export) needs."""

    kind: Literal["revolute", "prismatic"]
    action: str
    axis: tuple[float, float, float]
    point: tuple[float, float, float] | None = None  # a point on a revolute joint's axis (m)
    scale: float  # rad (or m) per unit of command


class ModelRef(Part):
    """A learned local model stored in a file of the schema's directory: a Gaussian process (``gp``),
    a kinematic model (``kinematic``: rigid, a joint or a chain) or a kinematic model with a GP on
    its residual (``corrected``)."""

    kind: Literal["gp", "kinematic", "corrected"] = "gp"
    file: str
    index: int = Field(ge=0)
    inverted: bool
    fitted_as: tuple[str, str] | None = None
    joints: list[JointDoc] | None = None  # kinematic and corrected models: their joints

    @model_validator(mode="after")
    def _inside(self) -> ModelRef:
        check_relative_file(self.file)
        return self


class AnalyticModelDoc(Part):
    """A fixed chain ``fixed[0] @ J(a_1) @ fixed[1] @ ...`` of joints about ``axes``."""

    kind: Literal["analytic"] = "analytic"
    fixed: list[PoseDoc]
    axes: list[tuple[float, float, float]]
    joint_types: list[Literal["revolute", "prismatic"]] | None = None  # None: all revolute
    inverted: bool = False

    @model_validator(mode="after")
    def _sizes(self) -> AnalyticModelDoc:
        if len(self.fixed) != len(self.axes) + 1:
            raise ValueError(f"an analytic model needs one more fixed transform than axes; got {len(self.fixed)} "
                             f"and {len(self.axes)}")
        if self.joint_types is not None and len(self.joint_types) != len(self.axes):
            raise ValueError("joint_types must give one type per axis")
        return self


class RefinedErrors(Part):
    """Median errors of a part's predicted pose (from the camera along the tree) against its observations."""

    before_t: float
    before_r: float
    after_t: float
    after_r: float


class RefinementDoc(Part):
    """Whole-tree refinement in `select`: every parametric edge refined against every observation."""

    n_parameters: int
    iterations: int
    converged: bool
    translation_median_before: float
    translation_median_after: float
    rotation_median_before: float
    rotation_median_after: float


class SchemaEdgeDoc(Part):
    parent: str
    child: str
    actions: list[str]
    model: ModelRef | AnalyticModelDoc = Field(union_mode="left_to_right")
    error_t: float | None = None
    error_r: float | None = None
    error_eq6: float | None = None
    log_q: float | None = None
    complexity: int | None = None
    n_train: int | None = None
    n_test: int | None = None
    refined: RefinedErrors | None = None  # the child's errors against its observations, before and after
    translation_only: bool = False  # the child is seen as positions only: the model predicts its origin alone


class SchemaDoc(Document):
    """``schema.json``: the body schema, a tree of local models rooted at the camera."""

    FORMAT: ClassVar[str] = "bodyschema.schema"
    FILE: ClassVar[str] = "schema.json"
    WRITER: ClassVar[str] = "`pipeline select`, `pipeline analytic` or `pipeline calibrate`"
    WHAT: ClassVar[str] = "body schema"

    root: str
    layer: int | None = None
    joints: list[str]
    valid: bool = True
    thresholds: Thresholds | None = None
    edges: list[SchemaEdgeDoc]
    structure: list[str] = Field(default_factory=list)
    end_effector: str | None = None
    joint_ranges: dict[str, tuple[float, float]] | None = None
    diagnostics: FitDiagnostics | None = None
    refinement: RefinementDoc | None = None
    provenance: Provenance | None = None
    #: refined model file -> sha256 of its arrays (`pipeline select`): the set belongs together
    files: dict[str, str] = Field(default_factory=dict)


class PoseErrorsDoc(Part):
    """Errors of predicted against observed poses: translation (m) and geodesic rotation (rad)."""

    n: int
    translation_median: float | None
    translation_p95: float | None
    rotation_median: float | None
    rotation_p95: float | None


class HeldOutDoc(Part):
    """K-fold held-out errors (step k in fold k mod folds), pooled over the folds: the nominal model
    (camera and parts fitted, joints as the URDF says) and the calibrated one."""

    folds: int
    nominal: PoseErrorsDoc
    calibrated: PoseErrorsDoc
    per_part: dict[str, tuple[PoseErrorsDoc, PoseErrorsDoc]] = Field(default_factory=dict)  # (nominal, calibrated)


class JointCorrectionDoc(Part):
    """One refined joint: its origin (parent_from_joint at position 0) before and after, and the
    correction ``nominal_origin^-1 · calibrated_origin`` as translation (mm) and rotation vector (deg)."""

    joint: str
    nominal_origin: PoseDoc
    calibrated_origin: PoseDoc
    translation_mm: tuple[float, float, float]
    rotation_deg: tuple[float, float, float]


class CalibrationDoc(Document):
    """``calibration.json`` (calibrate): what was refined from which nominal URDF, the noise, the
    errors, the camera and the parts' placements; ``schema.json`` and ``calibrated.urdf`` beside it."""

    FORMAT: ClassVar[str] = "bodyschema.calibration"
    FILE: ClassVar[str] = "calibration.json"
    WRITER: ClassVar[str] = "`pipeline calibrate`"
    WHAT: ClassVar[str] = "calibration"

    provenance: Provenance
    robot: str
    urdf: str
    urdf_sha256: str
    parametrisation: Literal["full joint origins"] = "full joint origins"
    parts: dict[str, str]  # part -> link
    joints: list[str]  # the joints whose origins were refined
    held_at_zero: list[str] = Field(default_factory=list)  # movable joints on the chains without values: at 0
    loss: Literal["soft_l1", "huber", "linear"]
    f_scale: float
    sigma_t_m: float
    sigma_r_rad: float
    noise_estimated: bool
    prior_t_m: float
    prior_r_rad: float
    n_observations: int
    n_parameters: int
    evaluations: int
    converged: bool
    fit: PoseErrorsDoc
    heldout: HeldOutDoc | None = None
    cam_from_root: PoseDoc
    link_from_part: dict[str, PoseDoc]
    corrections: list[JointCorrectionDoc]


class EdgeRefDoc(Part):
    label: str
    parent: str
    child: str
    actions: list[str]
    model_id: int


class ReplacementDoc(Part):
    replaced: str
    source: Literal["history", "new"]
    edge: EdgeRefDoc
    step: int
    candidates_tried: int


class EvidenceDoc(Part):
    """What the test judged of a mismatching edge when it was found failing (`pipeline.monitor.Evidence`)."""

    label: str
    step: int
    #: "switch": a remembered model replaced the edge by the switch test (its statistics are the CUSUMs
    #: of the log-likelihood ratio of the remembered model against the edge)
    test: Literal["window", "cusum", "switch"]
    statistic_t: float
    statistic_r: float
    threshold_t: float
    threshold_r: float
    #: "switch": the CUSUM of the two ratios summed (the joint likelihood ratio of translation and
    #: rotation), against the same threshold; whichever of the three reached it fired the switch
    statistic_joint: float | None = None


class EventDoc(Part):
    """A detected change of the body (or of the camera) and how it was repaired."""

    index: int
    kind: Literal["body-change", "camera-moved"]
    trigger: Literal["no-valid-tree", "recalled"]
    detected_step: int
    first_invalid_step: int | None
    mismatching: list[EdgeRefDoc]
    replacements: list[ReplacementDoc] = Field(default_factory=list)
    recovered_step: int | None = None
    evidence: list[EvidenceDoc] = Field(default_factory=list)


class MatchedEvent(Part):
    """A ground-truth event of the log with the first detection in its interval (evaluation only)."""

    step: int
    action: str | None = None
    kind: str | None = None
    fault: str | None = None
    repeat: bool = False
    detected: bool
    detected_step: int | None = None
    delay: int | None = None
    localised: list[str] = Field(default_factory=list)
    recovered_step: int | None = None
    recovery_time: int | None = None
    # the detection opened before this step whose replacement at detected_step acted on it (none of its own)
    carried_by: int | None = None


class GroundTruthEval(Part):
    matched: list[MatchedEvent]
    false_detections: int
    false_detection_steps: list[int] = Field(default_factory=list)


class EventsDoc(Document):
    """``events.json`` (detect)."""

    FORMAT: ClassVar[str] = "bodyschema.events"
    FILE: ClassVar[str] = "events.json"
    WRITER: ClassVar[str] = "`pipeline detect`"
    WHAT: ClassVar[str] = "list of events"

    events: list[EventDoc]
    ground_truth: GroundTruthEval | None = None
    provenance: Provenance


class TreeEdgeDoc(Part):
    label: str
    parent: str
    child: str
    actions: list[str]
    model_id: int
    origin: str
    kind: str
    created_step: int | None = None
    interval: tuple[int, int] | None = None


class TreeDoc(Part):
    id: int
    first_step: int
    edges: list[TreeEdgeDoc]


class TestDoc(Part):
    """The test detect judged the tree's edges by, with the thresholds in force."""

    test: Literal["window", "cusum"]
    #: window: the mean errors of a valid model (m, deg) in force (estimated with theta auto; an edge
    #: between two observed parts gets sqrt(2) more); cusum: what new candidates were fitted against
    theta_t_m: float
    theta_r_deg: float
    d_test: int
    #: cusum: the mean steps between false alarms per edge asked for, the statistics' threshold and the
    #: per-axis noise of one observation assumed where extract gave none (mm, deg)
    false_alarm_steps: float | None = None
    cusum_threshold: float | None = None
    noise_t_mm: float | None = None
    noise_r_deg: float | None = None
    #: cusum: whether remembered models replace an edge by the switch test (before its own alarm), with
    #: the same threshold
    switch: bool | None = None


class TreesDoc(Document):
    """``trees.json`` (detect): every tree the monitor used, and the thresholds it judged them by."""

    FORMAT: ClassVar[str] = "bodyschema.trees"
    FILE: ClassVar[str] = "trees.json"
    WRITER: ClassVar[str] = "`pipeline detect`"
    WHAT: ClassVar[str] = "list of trees"

    end_effector: str | None
    parts: list[str]
    joints: list[str]
    theta_t: float
    theta_r_deg: float
    trees: list[TreeDoc]
    test: TestDoc | None = None  # None: written before the test was recorded (the window test)


class RunInputs(Part):
    """Where the files a detect run read are, as given and relative to the run directory."""

    log: str | None = None
    log_from_run: str | None = None
    extraction: str
    extraction_from_run: str
    extraction_reused: bool = False
    initial: str | None = None  # the schema it started from (start "initial")
    candidates: str | None = None  # candidates.parquet of the first schema, relative to the run (None: none)


class Verdict(Part):
    """Whether a detect run holds a body schema worth believing (`pipeline.report.verdict`): unreliable
    when the tree was valid on fewer than half of the steps after learning, the end-effector's median
    prediction error is above 3 times the observation noise the run's thresholds stand for
    (``theta_t / 3``) or above half of how far the end-effector moves, fewer steps were left after
    learning than the test window, or the median part was seen in fewer than half of the steps."""

    reliable: bool
    reasons: list[str] = Field(default_factory=list)  # one sentence per rule broken, with the measured value
    advice: list[str] = Field(default_factory=list)  # what to do about it, one sentence each
    valid_tree_fraction_after_learning: float | None = None  # None: the monitor never finished learning
    end_effector_error_median_m: float | None = None
    noise_m: float | None = None  # the observation noise (3D RMS) the thresholds stand for: theta_t / 3
    #: how far the end-effector moves: median distance of its observed positions from their mean
    end_effector_spread_m: float | None = None
    median_visibility: float | None = None  # the median part's fraction of the steps seen


class DetectSummary(Document):
    """``summary.json`` of a detect run."""

    FORMAT: ClassVar[str] = "bodyschema.detect"
    FILE: ClassVar[str] = "summary.json"
    WRITER: ClassVar[str] = "`pipeline detect`"
    WHAT: ClassVar[str] = "detect run summary"

    provenance: Provenance
    start: Literal["scratch", "initial", "state"]
    inputs: RunInputs
    steps: int
    #: the replay's time, for the command's message; never stored (summary.json is the same on every run of
    #: the same input, so DVC sees no change)
    replay_seconds: float | None = None
    steps_per_second: float | None = None
    n_events: int
    events: list[EventDoc]
    valid_tree_fraction: float
    end_effector_error_median_m: float | None = None
    visibility: dict[str, float] = Field(default_factory=dict)
    ground_truth: GroundTruthEval | None = None
    learned_on_steps: tuple[int, int] | None = None  # the steps the first schema was learned from (scratch)
    verdict: Verdict | None = None  # None: written before the verdict existed (the report judges the run itself)
    test: TestDoc | None = None  # the test and thresholds in force (None: written before they were recorded)


class StructureMetrics(Part):
    found: bool | None
    mismatched_pairs: int | None


class PredictionMetrics(Part):
    error_mm: float | None
    observation_noise_mm: float | None


class EventMetric(Part):
    delay: int | None
    recovery_time: int | None


class DetectionMetrics(BaseModel):
    """``false_detections`` and, per ground-truth event named by action and step (``fault_100``), its
    detection delay and recovery time."""

    model_config = ConfigDict(extra="allow", frozen=True)
    __pydantic_extra__: dict[str, EventMetric] = Field(init=False)  # type: ignore[assignment]

    false_detections: int


class MonitorMetrics(Part):
    valid_tree_fraction: float | None
    end_effector_error_mm: float | None
    models_held_max: int


class MetricsDoc(Document):
    """``metrics.json`` (metrics): the headline figures of a run, for ``dvc metrics show``."""

    FORMAT: ClassVar[str] = "bodyschema.metrics"
    FILE: ClassVar[str] = "metrics.json"
    WRITER: ClassVar[str] = "`pipeline metrics`"
    WHAT: ClassVar[str] = "metrics file"

    structure: StructureMetrics
    prediction: PredictionMetrics
    detection: DetectionMetrics
    monitor: MonitorMetrics


class CurveDoc(Part):
    label: str
    x: list[float]
    y: list[float]
    x_label: str = ""
    y_label: str = ""

    @model_validator(mode="after")
    def _lengths(self) -> CurveDoc:
        if len(self.x) != len(self.y):
            raise ValueError(f"curve {self.label!r}: x has {len(self.x)} values, y {len(self.y)}")
        return self


Cell = str | float | int | bool | None


class BenchmarkResult(Document):
    """``reports/benchmarks/NAME.json``: one benchmark's table (and curves) for the report and
    docs/results.md; benchmark scripts write it with ``--json``."""

    FORMAT: ClassVar[str] = "bodyschema.benchmark"
    FILE: ClassVar[str] = "NAME.json"
    WRITER: ClassVar[str] = "a benchmark script (--json)"
    WHAT: ClassVar[str] = "benchmark result"

    name: str
    title: str
    command: str
    columns: list[str]
    rows: list[list[Cell]]
    notes: list[str] = Field(default_factory=list)
    curves: list[CurveDoc] = Field(default_factory=list)
    figures: dict[str, Any] = Field(default_factory=dict)  # machine-readable headline numbers

    @model_validator(mode="after")
    def _row_lengths(self) -> BenchmarkResult:
        for k, r in enumerate(self.rows):
            if len(r) != len(self.columns):
                raise ValueError(f"row {k} has {len(r)} cells for {len(self.columns)} columns")
        return self


class HeldModelDoc(Part):
    """A local model held by a monitor (its arrays are in ``monitor.npz`` under ``m<id>.``)."""

    id: int
    a: str
    b: str
    actions: list[str]
    origin: str
    created_step: int
    has_fit: bool
    has_analytic: bool
    training: bool
    prior_valid: bool
    in_history: bool
    interval: tuple[int, int] | None
    window: list[tuple[int, float, float]]
    has_kinematic: bool = False
    has_corrected: bool = False
    learns: Literal["gp", "kinematic"] = "gp"
    joint_kinds: list[Literal["revolute", "prismatic"]] = Field(default_factory=list)
    noise: tuple[float, float] = (0.01, 0.02)
    #: the sequential test's statistics, latched alarm step and latest whitened residuals
    cusum: tuple[float, float] = (0.0, 0.0)
    alarm_step: int | None = None
    whitened: list[tuple[float, float]] = Field(default_factory=list)
    noise_scale: tuple[float, float] = (1.0, 1.0)  # variance factors of the sequential test (translation, rotation)
    #: the switch test against the tree edge of the model's pair: its two CUSUMs and the edge's model id
    switch: tuple[float, float] = (0.0, 0.0)
    switch_joint: float = 0.0  # and the CUSUM of the two ratios summed
    switch_against: int | None = None
    #: the sequential test's change-point estimate: per statistic the first step of its run above zero,
    #: and the step of the change estimated at the alarm
    cusum_since: tuple[int | None, int | None] = (None, None)
    change_step: int | None = None
    #: the end ("a" or "b") at which a candidate re-anchors the failing model it replaces (its arrays
    #: under ``m<id>.prior.kin.``); None: it learns on its own
    anchor: Literal["a", "b"] | None = None


class RepairDoc(Part):
    failing: int
    a: str
    b: str
    queue: list[list[str]]
    position: int
    candidate: int | None
    tried: int


class MonitorState(Document):
    """``monitor.json`` (detect --state): a monitor's whole state; arrays in ``monitor.npz``."""

    FORMAT: ClassVar[str] = "bodyschema.monitor"
    FILE: ClassVar[str] = "monitor.json"
    WRITER: ClassVar[str] = "`pipeline detect --state` or `Monitor` state files"
    WHAT: ClassVar[str] = "monitor state"

    params: dict[str, Any]
    thresholds: tuple[float, float] | None = None  # (theta_t m, theta_r rad) in force, once learned
    parts: list[str]
    joints: list[str]
    end_effector: str | None
    wanted_parts: list[str] | None
    learning: bool
    learn_at: int
    buffer_parts: list[list[str]]
    last_step: int | None
    next_id: int
    joint_lo: list[float | None]
    joint_hi: list[float | None]
    models: list[HeldModelDoc]
    tree: list[int]
    tree_ids: list[tuple[list[int], int]]
    repairs: list[RepairDoc]
    events: list[EventDoc]
    open_event: int | None
    invalid_run: int
    invalid_since: int | None
    valid_since: int | None
    joint_kinds: dict[str, Literal["revolute", "prismatic"]] = Field(default_factory=dict)
    noise: tuple[float, float] | None = None
    #: the parts seen at each of the latest steps a new candidate is seeded with (arrays ``recent.*``)
    recent_parts: list[list[str]] = Field(default_factory=list)


DOCUMENTS: tuple[type[Document], ...] = (ExtractSummary, FitInfo, SchemaDoc, EventsDoc, TreesDoc, DetectSummary,
                                         MetricsDoc, MonitorState, BenchmarkResult, CalibrationDoc)


def check_relative_file(name: str) -> str:
    """A file name from a document that must stay inside the document's directory."""
    from pathlib import PurePosixPath

    p = PurePosixPath(name)
    if not name or p.is_absolute() or ".." in p.parts or "\\" in name or ":" in name:
        raise ValueError(f"file {name!r} must be a relative path inside the directory (no '..', not absolute)")
    return name


# --- the reference page ------------------------------------------------------------------------
def _type_name(annotation: Any) -> str:
    text = str(annotation).replace("typing.", "").replace("pipeline.io.contracts.", "")
    return text.replace("NoneType", "None").replace("<class '", "").replace("'>", "")


def _rows(model: type[BaseModel], prefix: str = "") -> Iterator[tuple[str, str]]:
    for name, f in model.model_fields.items():
        if name in ("format", "format_version"):
            continue
        yield f"{prefix}{name}", _type_name(f.annotation)
        args = [a for a in typing.get_args(f.annotation) if isinstance(a, type)] or (
            [f.annotation] if isinstance(f.annotation, type) else [])
        for a in args:
            for inner in typing.get_args(a) or (a,):
                if isinstance(inner, type) and issubclass(inner, Part) and not issubclass(inner, Document) \
                        and inner is not Provenance and not prefix.count(".") > 2:
                    yield from _rows(inner, f"{prefix}{name}.")


def contracts_markdown() -> str:
    """The contracts as a Markdown page (docs/reference/contracts.md)."""
    out = ["# File contracts", "",
           "Generated from `pipeline/io/contracts.py` by `python -m pipeline.io.contracts > "
           "docs/reference/contracts.md`; a test checks that it is up to date. Lengths are metres and angles "
           "radians unless a name ends in `_mm` or `_deg`; time is integer nanoseconds.", "", "## Tables", ""]
    for name, schema in TABLES.items():
        out += [f"### `{name}`", "", "| column | type | meaning |", "|---|---|---|"]
        for f in schema:
            doc = (f.metadata or {}).get(b"doc", b"").decode()
            out.append(f"| `{f.name}` | {f.type} | {doc} |")
        if name == "actions.parquet":
            out.append("| *joint name* | double | the requested value of that joint (rad; m if prismatic) |")
        out.append("")
    out += ["## JSON documents", "",
            "Every document has `format` and `format_version`; readers refuse another format or version.", ""]
    for cls in DOCUMENTS:
        doc = " ".join((cls.__doc__ or "").split())
        out += [f"### `{cls.FILE}` (format `{cls.FORMAT}`, version {cls.VERSION})", "", doc, "",
                "| key | type |", "|---|---|"]
        out += [f"| `{k}` | `{t}` |" for k, t in _rows(cls)]
        out.append("")
    out += ["`provenance` everywhere: " + ", ".join(f"`{k}` ({t})" for k, t in _rows(Provenance)) + ".", ""]
    return "\n".join(out)


if __name__ == "__main__":
    print(contracts_markdown(), end="")
