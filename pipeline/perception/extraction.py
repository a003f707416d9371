"""From a log's messages to the observations and actions tables (the work of stage `extract`).

Pure: the stage opens the log and passes its header, its topics and a stream of its messages.
Messages are grouped by timestamp; every frame is paired with the latest command sent at least
``settle_ms`` before it (never a later one) and turned into part poses: detected in the image, or
passed through where the log already carries poses (the recorder's fast mode, or a real robot's
tracker). Memory stays flat in the length of the log, but for the tables themselves.
"""
from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import pyarrow as pa

from pipeline.errors import LogFormatError
from pipeline.io import contracts as C
from pipeline.params import DEFAULT_DICTIONARY, ExtractParams  # noqa: F401 (re-exported: extract's parameters)
from pipeline.perception import commands as cmd
from pipeline.perception.commands import Invalid
from pipeline.perception.timing import CommandTrack, LatencyEstimate, estimate_latency
from pipeline.transforms import (
    CAMERA_FRAME,
    MAX_POSE_DISTANCE_M,
    matrix_from_pose,
    pose_errors,
    pose_from_matrix,
)

if TYPE_CHECKING:
    from pipeline.perception.markers import FiducialLayout




@dataclass(frozen=True)
class ExtractPlan:
    """Which topics an extraction reads and how (decided from the log's topics before reading)."""

    use_images: bool
    frame_topic: str
    topics: tuple[str, ...]  # the topics to stream
    #: the parts are found in the log (marker ids, tag ids), not named by a layout: rare ones are left out
    discovers_parts: bool = False
    command_kind: str = cmd.JOINT_STATE  # `pipeline.perception.commands.COMMAND_KINDS`
    command_alternatives: tuple[str, ...] = ()  # other topics of the log that could carry commands
    warnings: tuple[str, ...] = ()  # one line each, for the user (a command topic that looks measured)


@dataclass
class ExtractCounts:
    frames: int = 0
    steps: int = 0
    frames_without_command: int = 0
    undecodable_images: int = 0
    non_finite_poses: int = 0
    blurred_poses: int = 0  # dropped: the part moved more than ``max_blur_mm`` during the exposure
    per_part: dict[str, int] = field(default_factory=dict)
    steps_lost: int = 0  # frames lost to damage or dropped as invalid (their step numbers stay unused)
    steps_lost_unknown: bool = False  # a gap whose frames the log no longer tells: later steps are renumbered
    invalid: dict[str, int] = field(default_factory=dict)  # messages dropped for invalid content, by kind
    reasons: list[str] = field(default_factory=list)

    def drop(self, kind: str, why: str) -> None:
        self.invalid[kind] = self.invalid.get(kind, 0) + 1
        if len(self.reasons) < 20:
            self.reasons.append(why)


@dataclass
class Extraction:
    """The tables of one log and what was counted on the way."""

    observations: pa.Table  # contracts.OBSERVATIONS
    actions: pa.Table  # contracts.actions_schema(joints)
    markers: pa.Table | None  # contracts.MARKERS (from images only)
    source: Literal["images", "poses"]
    joints: list[str]
    parts: list[str]
    counts: ExtractCounts
    error_vs_ground_truth: C.ErrorVsTruth | None
    ground_truth_events: list[dict[str, Any]] | None  # the recorder's scenario events (evaluation only)
    #: parts found in the log but seen too rarely (below ``min_visibility``): part -> fraction of steps
    left_out: dict[str, float] = field(default_factory=dict)
    #: the camera's last valid ``(3, 3)`` intrinsics and distortion coefficients (images; None: none)
    intrinsics: tuple[np.ndarray, np.ndarray | None] | None = None
    #: the camera's latency the frames were paired with the commands by
    latency: LatencyEstimate = field(default_factory=lambda: LatencyEstimate(0.0, "none"))
    warnings: list[str] = field(default_factory=list)  # one line each, for the user


def plan_extraction(topics: Mapping[str, tuple[str, int]], params: ExtractParams, *, log: str) -> ExtractPlan:
    """Check that the log has what the extraction needs; `log` names it in errors."""
    if not topics:
        raise LogFormatError(f"{log} holds no complete messages")
    if params.command_topic not in topics:
        raise LogFormatError(f"no topic {params.command_topic} in {log}; it has {', '.join(sorted(topics)) or 'none'}; "
                             "pass --command-topic")
    use_images = params.observed_topic not in topics or params.marker_size is not None
    if use_images and params.image_topic not in topics:
        if params.marker_size is not None:
            raise LogFormatError(f"no topic {params.image_topic} in {log} to find markers in; it has "
                                 f"{', '.join(sorted(topics))}; pass --image-topic")
        tags = sorted(t for t, (typ, _) in topics.items() if typ.split("/")[-1] in OBSERVED_KINDS)
        hint = f" ({', '.join(tags[:4])} carry poses)" if tags else ""
        raise LogFormatError(f"no topic {params.image_topic} or {params.observed_topic} in {log}; it has "
                             f"{', '.join(sorted(topics))}; pass --image-topic or --observed-topic{hint}")
    _expect_type(log, topics, params.command_topic, cmd.COMMAND_KINDS, "--command-topic")
    kind = cmd.kind_of(topics[params.command_topic][0])
    wanted = [params.command_topic, C.TOPIC_GROUND_TRUTH, C.TOPIC_EVENTS]
    if kind == cmd.FLOAT_ARRAY and params.joint_names is None:
        if C.TOPIC_ROBOT_DESCRIPTION not in topics:
            raise LogFormatError(f"--command-topic {params.command_topic} in {log} carries {cmd.FLOAT_ARRAY} (values "
                                 f"without joint names) and the log has no {C.TOPIC_ROBOT_DESCRIPTION}; pass "
                                 "--joint-names a,b,c (the controller's joints, in its order)")
        wanted.append(C.TOPIC_ROBOT_DESCRIPTION)
    reasons = cmd.measured_looking(params.command_topic)
    others = tuple(cmd.command_alternatives(params.command_topic, topics))
    warnings = (cmd.measured_warning(params.command_topic, reasons, others),) if reasons else ()
    if use_images:
        _expect_type(log, topics, params.image_topic, ("CompressedImage", "Image"), "--image-topic")
        if params.camera_info_topic not in topics:
            raise LogFormatError(f"no topic {params.camera_info_topic} in {log} for the camera intrinsics; it has "
                                 f"{', '.join(sorted(topics))}; pass --camera-info-topic")
        _expect_type(log, topics, params.camera_info_topic, ("CameraInfo",), "--camera-info-topic")
        wanted += [params.image_topic, params.camera_info_topic]
    else:
        _expect_type(log, topics, params.observed_topic, OBSERVED_KINDS, "--observed-topic")
        wanted.append(params.observed_topic)
    discovers = params.marker_size is not None if use_images else \
        topics[params.observed_topic][0].split("/")[-1] == TAG_ARRAY
    return ExtractPlan(use_images, params.image_topic if use_images else params.observed_topic, tuple(wanted),
                       discovers, kind, others, warnings)


#: the last name of a tag detector's message type (apriltag_ros, isaac_ros_apriltag_interfaces)
TAG_ARRAY = "AprilTagDetectionArray"
#: message types (their last name) that carry part poses (or positions) already
OBSERVED_KINDS = ("TFMessage", "PoseArray", "PoseStamped", "PointStamped", TAG_ARRAY)
#: part name of a detected tag (a bundle of several ids: ``tag_<id>_<id>...``)
TAG_PART_PREFIX = "tag_"


def _expect_type(log: str, topics: Mapping[str, tuple[str, int]], topic: str, kinds: tuple[str, ...],
                 option: str) -> None:
    typename = topics[topic][0]
    if typename.split("/")[-1] not in kinds:
        raise LogFormatError(f"topic {topic} in {log} has type {typename}; {option} expects " + " or ".join(kinds))


def _grouped(messages: Iterable[C.LogMessage | C.LogGap]) -> Iterator[list[C.LogMessage] | C.LogGap]:
    """Runs of messages with one timestamp, and the gaps between them as they come."""
    group: list[C.LogMessage] = []
    for m in messages:
        if isinstance(m, C.LogGap):
            if group:
                yield group
                group = []
            yield m
            continue
        if group and m.log_time_ns != group[0].log_time_ns:
            yield group
            group = []
        group.append(m)
    if group:
        yield group


def intrinsics_of(msg: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """``(3, 3)`` camera matrix and distortion coefficients (None: none) of a ``CameraInfo``;
    `Invalid` if they are not finite or the matrix is not a camera's."""
    try:
        k = np.array(list(msg.k), dtype=np.float64)
        d = np.array(list(msg.d), dtype=np.float64)
    except (AttributeError, TypeError, ValueError):
        raise Invalid("the camera info has no k and d arrays") from None
    if k.shape != (9,) or d.ndim != 1:
        raise Invalid(f"the camera info's k has {k.size} values, expected 9")
    K = k.reshape(3, 3)
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(d))):
        raise Invalid("the camera info's k or d is not finite")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1 and np.allclose(K[1:, 0], 0) and K[2, 1] == 0
            and abs(K[0, 2]) < 1e6 and abs(K[1, 2]) < 1e6 and K[0, 0] < 1e7 and K[1, 1] < 1e7):
        raise Invalid(f"the camera info's k is not a camera matrix (fx, fy > 0, last row 0 0 1): {k.tolist()}")
    if d.size not in (0, 4, 5, 8, 12, 14):
        raise Invalid(f"the camera info has {d.size} distortion coefficients (OpenCV takes 4, 5, 8, 12 or 14)")
    return K, (d if d.size and np.any(d != 0) else None)


def checked_pose(cam_from_part: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Translation and quaternion of a transform; `Invalid` unless its rotation is a rotation and
    its translation lies within `MAX_POSE_DISTANCE_M`."""
    m = np.asarray(cam_from_part, dtype=np.float64)
    r = m[:3, :3]
    if not np.isfinite(m).all():
        raise Invalid("a pose is not finite")
    if np.linalg.norm(m[:3, 3]) > MAX_POSE_DISTANCE_M:
        raise Invalid(f"a pose lies {np.linalg.norm(m[:3, 3]):.3g} m from the camera")
    if not (np.allclose(r.T @ r, np.eye(3), atol=1e-6) and np.linalg.det(r) > 0):
        raise Invalid("a pose's rotation is not a rotation matrix")
    t, q = pose_from_matrix(m)
    return tuple(float(v) for v in t), tuple(float(v) for v in q)


def pose_fields(t: Any, q: Any) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Translation ``(x, y, z)`` and unit quaternion ``(x, y, z, w)`` (w >= 0) from message fields;
    NaNs if the translation is not finite (the part was not seen); a finite translation with an
    all-NaN quaternion is a position without orientation (the quaternion stays NaN); `Invalid` for a
    quaternion that is partly NaN, infinite or not unit length (to 1e-3), a pose beyond
    `MAX_POSE_DISTANCE_M` or values that are not numbers."""
    try:
        tv = tuple(float(v) for v in t)
        qv = tuple(float(v) for v in q)
    except (TypeError, ValueError):
        raise Invalid("a pose holds values that are not numbers") from None
    if len(tv) != 3 or len(qv) != 4:
        raise Invalid("a pose does not have 3 coordinates and 4 quaternion components")
    if not all(map(math.isfinite, tv)):
        return _NAN3, _NAN4
    if all(map(math.isnan, qv)):
        distance = math.sqrt(sum(v * v for v in tv))
        if distance > MAX_POSE_DISTANCE_M:
            raise Invalid(f"a position lies {distance:.3g} m from the camera")
        return tv, _NAN4
    if not all(map(math.isfinite, qv)):
        raise Invalid(f"a pose's quaternion {qv} is partly not finite (all four NaN: a position without "
                      "orientation)")
    norm = math.sqrt(sum(v * v for v in qv))
    if abs(norm - 1.0) > 1e-3:
        raise Invalid(f"a pose's quaternion has norm {norm:.3g}, expected 1")
    distance = math.sqrt(sum(v * v for v in tv))
    if distance > MAX_POSE_DISTANCE_M:
        raise Invalid(f"a pose lies {distance:.3g} m from the camera")
    sign = -1.0 if qv[3] < 0 else 1.0
    return tv, tuple(sign * v / norm for v in qv)


_NAN3: tuple[float, ...] = (math.nan,) * 3
_NAN4: tuple[float, ...] = (math.nan,) * 4


def _xyz(msg: Any, keys: str) -> list[Any]:
    return [getattr(msg, k) for k in keys]


class _MarkerRows:
    def __init__(self) -> None:
        self.rows: dict[str, list[Any]] = {f.name: [] for f in C.MARKERS}

    def add(self, step: int, marker_id: int, part: str, corners: np.ndarray) -> None:
        for key, value in zip(("step", "marker_id", "part", "corners_px"),
                              (step, marker_id, part, [float(v) for v in np.asarray(corners).reshape(8)])):
            self.rows[key].append(value)

    def table(self) -> pa.Table:
        return pa.table({f.name: pa.array(self.rows[f.name], type=f.type) for f in C.MARKERS}, schema=C.MARKERS)


@dataclass(frozen=True)
class StepSeen:
    """One step as the extraction pairs it: the command's joint values and the parts' poses seen
    (camera from part, translation and quaternion xyzw)."""

    step: int
    t_ns: int
    actions: dict[str, float]
    poses: dict[str, tuple[tuple[float, ...], tuple[float, ...]]]


def extract_messages(messages: Iterable[C.LogMessage | C.LogGap], plan: ExtractPlan, params: ExtractParams, *,
                     log: str, layout: Mapping[str, Any] | FiducialLayout | None = None, part_order: Iterable[str] = (),
                     progress: Callable[[int], None] | None = None,
                     on_step: Callable[[StepSeen], None] | None = None, jobs: int = 1) -> Extraction:
    """The tables from a stream of the plan's messages in log order; `on_step` sees each step as
    soon as it is paired (for a reader following a log while it is written). With `jobs` > 1 the
    frames of an image log are decoded and detected in that many worker processes ahead of the loop
    (`pipeline.perception.frames.FramePool`; the same tables).

    `layout`: the decoded fiducial layout (``fiducials.json``) for image logs, or a `FiducialLayout`
    (marker mode: `pipeline.perception.markers.marker_parts_layout`); `part_order`: the log's own
    order of the parts (others follow by name). Where the plan finds its parts in the log (marker
    ids, tag ids) a part seen in fewer than ``params.min_visibility`` of the steps is left out
    (`Extraction.left_out`), and parts never seen are not listed. A `LogGap` in the stream (messages the
    reader lost) keeps the step numbers of the log where it says how many frames it lost, and no
    frame after it is paired with a command sent before it. A message whose content is invalid (a
    command that is not finite or has fewer positions than names, camera intrinsics that are not a
    camera's, a pose that is not one, a frame that does not decode or goes back in time) is dropped
    and counted in ``counts.invalid``."""
    detector = None
    if plan.use_images:
        from pipeline.perception.markers import FiducialLayout, ImageDetector, layout_from_json
    if plan.use_images and isinstance(layout, FiducialLayout):
        detector = ImageDetector(layout)
    elif plan.use_images:
        if layout is None:
            raise LogFormatError(f"{log} has no {C.ATTACHMENT_FIDUCIALS} attachment describing its markers; "
                                 "pass --layout FIDUCIALS.json, or --marker-size M to make every marker a part "
                                 "of its own")
        if params.dictionary:
            from pipeline.perception.markers import resolve_dictionary

            layout = {**layout, "dictionary": resolve_dictionary(params.dictionary)} if isinstance(layout, Mapping) \
                else layout
        detector = ImageDetector(layout_from_json(layout, source=params.layout_file or f"{log} "
                                                  f"({C.ATTACHMENT_FIDUCIALS})"))
    pool = None
    if detector is not None and jobs > 1:
        from pipeline.perception.frames import FramePool

        pool = FramePool(detector.layout, jobs=jobs, frame_topic=plan.frame_topic,
                         camera_info_topic=params.camera_info_topic)
        messages = pool.feed(messages)
    try:
        return _extract(messages, plan, params, log=log, detector=detector, part_order=part_order, progress=progress,
                        on_step=on_step, pool=pool)
    finally:
        if pool is not None:
            pool.close()


def _extract(messages: Iterable[C.LogMessage | C.LogGap], plan: ExtractPlan, params: ExtractParams, *, log: str,
             detector: Any, part_order: Iterable[str], progress: Callable[[int], None] | None,
             on_step: Callable[[StepSeen], None] | None, pool: Any) -> Extraction:
    settle_ns = int(round(params.settle_ms * 1e6))
    joints: list[str] | None = None
    commands: deque[tuple[int, np.ndarray]] = deque()
    k_matrix: np.ndarray | None = None
    dist: np.ndarray | None = None
    rows: dict[str, list[Any]] = {f.name: [] for f in C.OBSERVATIONS}
    markers = _MarkerRows() if detector is not None else None
    action_rows: list[tuple[int, int, np.ndarray]] = []
    truth_pairs: list[tuple[tuple[float, ...], ...]] = []  # observed t, q and true t, q
    truth_events: list[dict[str, Any]] | None = None
    counts = ExtractCounts()
    next_step = 0  # the log's step number of the next frame (frames lost to damage keep theirs)
    last_frame_ns: int | None = None
    last_command_ns: int | None = None
    command_dropped = False  # the latest command was invalid (its frames are lost steps)
    track: list[tuple[int, np.ndarray]] = []  # every command kept, for pairing frames at their exposure time
    warnings = list(plan.warnings)
    wanted_joints = cmd.parse_joint_names(params.joint_names)
    array_joints: list[str] | None = list(wanted_joints) if wanted_joints else None

    def decode(m: C.LogMessage) -> list[tuple[int, list[str], np.ndarray]]:
        """The timed commands of one command message, in the joints of --joint-names where given."""
        nonlocal array_joints
        if plan.command_kind == cmd.FLOAT_ARRAY:
            if array_joints is None:
                raise LogFormatError(f"{log}: the {cmd.FLOAT_ARRAY} command at t={m.log_time_ns} comes before any "
                                     f"{C.TOPIC_ROBOT_DESCRIPTION} naming its joints; pass --joint-names a,b,c")
            return [(m.log_time_ns, array_joints, cmd.array_command(m.message, array_joints))]
        if plan.command_kind == cmd.TRAJECTORY:
            names, points = cmd.trajectory_commands(m.message, m.log_time_ns)
            timed = [(t, names, v) for t, v in points]
        else:
            names, positions = cmd.joint_state_command(m.message)
            if not warned_effort and _length(getattr(m.message, "effort", None)) > 0:
                warned_effort.append(True)
                warnings.append(cmd.measured_warning(params.command_topic, ["it carries efforts"],
                                                     plan.command_alternatives))
            timed = [(m.log_time_ns, names, positions)]
        if wanted_joints is None:
            return timed
        missing = [n for n in wanted_joints if n not in names]
        if missing:
            raise LogFormatError(f"{log}: joint {missing[0]!r} of --joint-names is not in the command at "
                                 f"t={m.log_time_ns}, which names {', '.join(names[:8])}")
        index = [names.index(n) for n in wanted_joints]
        return [(t, list(wanted_joints), v[index]) for t, _, v in timed]

    warned_effort: list[bool] = [True] if plan.warnings else []  # one warning about the topic is enough
    for group in _grouped(messages):
        if isinstance(group, C.LogGap):
            lost = group.lost
            if lost is None:
                counts.steps_lost_unknown = True
                commands.clear()
            else:
                n = int(lost.get(plan.frame_topic, 0))
                next_step += n
                counts.steps_lost += n
                if params.command_topic in lost or any(t.startswith("(channel") for t in lost):
                    commands.clear()
            continue
        truth: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] | None = None
        frames = []
        if array_joints is None and plan.command_kind == cmd.FLOAT_ARRAY:
            for m in group:
                if m.topic == C.TOPIC_ROBOT_DESCRIPTION:
                    found_joints = cmd.urdf_command_joints(str(getattr(m.message, "data", "")))
                    if not found_joints:
                        raise LogFormatError(f"{log}: {C.TOPIC_ROBOT_DESCRIPTION} at t={m.log_time_ns} is not a URDF "
                                             "with movable joints; pass --joint-names a,b,c")
                    array_joints = found_joints
        for m in group:
            if m.topic == params.command_topic:
                try:
                    decoded = decode(m)
                except Invalid as exc:
                    counts.drop("command", f"{params.command_topic} at t={m.log_time_ns}: {exc}")
                    commands.clear()  # never pair a frame with an older command in its place
                    command_dropped = True
                    continue
                for t_cmd, names, positions in decoded:
                    if joints is None:
                        bad = [n for n in names if n in C.RESERVED_COLUMNS]
                        if bad:
                            raise LogFormatError(f"{log}: joint named {bad[0]!r} clashes with a reserved column "
                                                 f"({', '.join(C.RESERVED_COLUMNS)})")
                        twice = sorted({n for n in names if names.count(n) > 1})
                        if twice:
                            raise LogFormatError(f"{log}: the command at t={m.log_time_ns} names joint {twice[0]!r} "
                                                 "more than once")
                        if not names or any(not n.strip() for n in names):
                            raise LogFormatError(f"{log}: the command at t={m.log_time_ns} has an empty joint name "
                                                 "(or none)")
                        joints = names
                    elif names != joints:
                        raise LogFormatError(f"{log}: the command at t={m.log_time_ns} names joints {names[:8]}, "
                                             f"earlier commands {joints[:8]}")
                    if last_command_ns is not None and t_cmd < last_command_ns:
                        if plan.command_kind != cmd.TRAJECTORY:
                            counts.drop("timestamp", f"{params.command_topic} at t={m.log_time_ns} goes back in time")
                            continue
                        # a new trajectory replaces what is left of the previous one
                        while commands and commands[-1][0] > t_cmd:
                            commands.pop()
                        while track and track[-1][0] > t_cmd:
                            track.pop()
                    last_command_ns = t_cmd
                    commands.append((t_cmd, positions))
                    track.append((t_cmd, positions))
                    command_dropped = False
            elif detector is not None and m.topic == params.camera_info_topic:
                try:
                    k_matrix, dist = intrinsics_of(m.message)
                except Invalid as exc:
                    counts.drop("camera_info", f"{params.camera_info_topic} at t={m.log_time_ns}: {exc}")
            elif m.topic == C.TOPIC_GROUND_TRUTH:
                try:
                    truth = {name: (t, q) for name, t, q, *_ in _tf_poses(m.message)[0] if math.isfinite(t[0])}
                except Invalid as exc:
                    counts.drop("ground_truth", f"{C.TOPIC_GROUND_TRUTH} at t={m.log_time_ns}: {exc}")
            elif m.topic == C.TOPIC_EVENTS:
                try:
                    event = json.loads(m.message.data)
                except (json.JSONDecodeError, TypeError, AttributeError, RecursionError):
                    counts.drop("event", f"a {C.TOPIC_EVENTS} message at t={m.log_time_ns} is not a JSON record")
                    continue
                if isinstance(event, dict) and isinstance(event.get("step"), int):
                    truth_events = [*(truth_events or []), event]
            elif m.topic == plan.frame_topic:
                frames.append(m)
        for m in frames:
            work = pool.take(m) if pool is not None else None  # taken at once: a frame skipped below leaves none
            counts.frames += 1
            if last_frame_ns is not None and m.log_time_ns <= last_frame_ns:
                counts.drop("timestamp", f"a frame at t={m.log_time_ns} does not come after the previous one "
                                         f"(t={last_frame_ns})")
                continue
            last_frame_ns = m.log_time_ns
            # the latest command sent at least settle_ns before the frame
            while len(commands) > 1 and commands[1][0] <= m.log_time_ns - settle_ns:
                commands.popleft()
            if not commands or commands[0][0] > m.log_time_ns - settle_ns:
                if command_dropped:  # its command was invalid: a step of the log without a usable action
                    next_step += 1
                    counts.steps_lost += 1
                else:
                    counts.frames_without_command += 1
                continue
            step = next_step
            next_step += 1
            if detector is not None:
                if k_matrix is None:
                    counts.drop("frame_without_intrinsics", f"a frame at t={m.log_time_ns} comes before any valid "
                                                            f"{params.camera_info_topic} message")
                    counts.steps_lost += 1
                    continue
                from pipeline.perception.frames import frame_outcome, payload_of

                kind, value = work.result() if work is not None else frame_outcome(detector, payload_of(m), k_matrix,
                                                                                   dist)
                if kind == "image":
                    counts.drop("image", f"the frame at t={m.log_time_ns} {value}")
                    counts.undecodable_images += 1
                    counts.steps_lost += 1
                    continue
                if kind == "opencv":
                    counts.drop("image", f"the frame at t={m.log_time_ns}: OpenCV: {value}")
                    counts.steps_lost += 1
                    continue
                found, checked = value
                assert markers is not None
                for det in found.markers:
                    spec = detector.layout.part_of(det.marker_id)
                    markers.add(step, det.marker_id, spec.name if spec is not None else "", det.corners)
                poses: list[Pose] = []
                for o, pose in zip(found.parts, checked):
                    if isinstance(pose, str):
                        counts.drop("pose", f"the frame at t={m.log_time_ns}: {o.part}: {pose}")
                        continue
                    poses.append((o.part, *pose, o.n_markers, o.reprojection_px, o.sigma_t, o.sigma_r))
            else:
                try:
                    poses, problems = _given_poses(m)
                except Invalid as exc:
                    counts.drop("frame", f"{m.topic} at t={m.log_time_ns}: {exc}")
                    counts.steps_lost += 1
                    continue
                for why in problems:
                    counts.drop("pose", f"{m.topic} at t={m.log_time_ns}: {why}")
            counts.steps += 1
            action_rows.append((step, m.log_time_ns, commands[0][1]))
            seen_now: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {}
            for part, t, q, n_markers, reproj, sigma_t, sigma_r in poses:
                if not math.isfinite(t[0]):
                    counts.non_finite_poses += 1
                    continue
                if part in seen_now:
                    counts.drop("pose", f"{m.topic} at t={m.log_time_ns}: part {part[:40]!r} is given twice")
                    continue
                seen_now[part] = (t, q)
                for key, value in zip(("step", "t_ns", "part", "tx", "ty", "tz", "qx", "qy", "qz", "qw",
                                       "n_markers", "reprojection_px", "sigma_t_m", "sigma_r_rad"),
                                      (step, m.log_time_ns, part, *t, *q, n_markers, reproj, sigma_t, sigma_r)):
                    rows[key].append(value)
                counts.per_part[part] = counts.per_part.get(part, 0) + 1
                if truth is not None and part in truth:
                    truth_pairs.append((t, q, *truth[part]))
            if on_step is not None:
                assert joints is not None
                on_step(StepSeen(step, m.log_time_ns, dict(zip(joints, map(float, commands[0][1]))), seen_now))
            if progress is not None:
                progress(1)
    dropped_times = counts.invalid.get("timestamp", 0)
    if dropped_times and dropped_times >= counts.steps:
        raise LogFormatError(f"{log}: the log's timestamps do not increase ({dropped_times} messages repeat or go "
                             f"back in time, {counts.steps} steps left); its clock cannot pair frames with commands")
    if joints is None or counts.steps == 0:
        why = f"; {sum(counts.invalid.values())} messages were invalid ({'; '.join(counts.reasons[:2])})" \
            if counts.invalid else ""
        raise LogFormatError(f"{log}: no frame could be paired with a command (frames {counts.frames}){why}"
                             + ("" if counts.invalid.get("command") else "; check --settle-ms"))
    if not rows["part"]:
        raise LogFormatError(f"{log}: no marker was ever seen in {counts.steps} steps")
    latency, action_rows, rows = _pair_at_exposure(track, action_rows, rows, params, counts, log=log)
    if params.exposure_ms:
        rows = _blurred(rows, params, counts)
    action_rows, rows = _implausible(action_rows, rows, counts, log=log)
    if latency.note:
        warnings.append(f"{log}: {latency.note}")
    left_out: dict[str, float] = {}
    if plan.discovers_parts:
        left_out = rare_parts(counts.per_part, counts.steps, params.min_visibility, log=log)
        if left_out:
            keep = [p not in left_out for p in rows["part"]]
            rows = {k: [v for v, ok in zip(values, keep) if ok] for k, values in rows.items()}
            for p in left_out:
                del counts.per_part[p]
    observations = pa.table({f.name: pa.array(rows[f.name], type=f.type) for f in C.OBSERVATIONS},
                            schema=C.OBSERVATIONS)
    values = np.array([a[2] for a in action_rows]).reshape(len(action_rows), len(joints))
    columns = {"step": pa.array([a[0] for a in action_rows], pa.int64()),
               "t_ns": pa.array([a[1] for a in action_rows], pa.int64())}
    columns.update({j: pa.array(values[:, i], pa.float64()) for i, j in enumerate(joints)})
    actions = pa.table(columns, schema=C.actions_schema(joints))
    order = list(dict.fromkeys(str(p) for p in part_order))
    if plan.discovers_parts:
        order = [p for p in order if p in counts.per_part]
    parts = order + sorted((p for p in counts.per_part if p not in order), key=_natural)
    truth_stats = None
    if truth_pairs:
        obs_t, obs_q, true_t, true_q = (np.array(v) for v in zip(*truth_pairs))
        oriented = np.isfinite(obs_q).all(axis=1)
        e_t = np.linalg.norm(obs_t - true_t, axis=1)
        e_r = pose_errors(matrix_from_pose(obs_t[oriented], obs_q[oriented]),
                          matrix_from_pose(true_t[oriented], true_q[oriented]))[1] if oriented.any() else None
        truth_stats = C.ErrorVsTruth(
            translation_mm=C.ErrorStats(median=float(np.median(e_t) * 1e3), p95=float(np.percentile(e_t, 95) * 1e3)),
            rotation_deg=None if e_r is None else C.ErrorStats(median=float(np.degrees(np.median(e_r))),
                                                               p95=float(np.degrees(np.percentile(e_r, 95)))))
    return Extraction(observations, actions, None if markers is None else markers.table(),
                      "images" if plan.use_images else "poses", joints, parts, counts, truth_stats, truth_events,
                      dict(sorted(left_out.items(), key=lambda kv: _natural(kv[0]))),
                      None if k_matrix is None else (k_matrix, dist), latency, warnings)


def _blurred(rows: dict[str, list[Any]], params: ExtractParams, counts: ExtractCounts) -> dict[str, list[Any]]:
    """Motion blur: each pose's position uncertainty grows by the part's travel during the exposure
    (its speed from the poses of the frames before and after, times ``exposure_ms``; a uniform smear
    of length b adds b / sqrt(12)); poses smeared over more than ``max_blur_mm`` are dropped and counted."""
    assert params.exposure_ms is not None
    n = len(rows["part"])
    t = np.array(rows["t_ns"], dtype=np.float64) * 1e-9
    p = np.column_stack([np.array(rows[k], dtype=np.float64) for k in ("tx", "ty", "tz")]) if n else np.zeros((0, 3))
    steps = np.array(rows["step"])
    speed = np.zeros(n)
    by_part: dict[str, list[int]] = {}
    for i, part in enumerate(rows["part"]):
        by_part.setdefault(part, []).append(i)
    for idx_list in by_part.values():
        idx = np.array(idx_list)
        idx = idx[np.argsort(steps[idx])]
        if len(idx) < 2:
            continue
        prev = np.concatenate([idx[:1], idx[:-1]])
        nxt = np.concatenate([idx[1:], idx[-1:]])
        dt = t[nxt] - t[prev]
        ok = dt > 0
        speed[idx[ok]] = np.linalg.norm(p[nxt[ok]] - p[prev[ok]], axis=1) / dt[ok]
    blur = speed * params.exposure_ms * 1e-3
    sigma = np.array(rows["sigma_t_m"], dtype=np.float64)
    rows["sigma_t_m"] = list(np.where(np.isfinite(sigma), np.sqrt(sigma**2 + blur**2 / 12), sigma))
    keep = blur <= params.max_blur_mm * 1e-3
    if keep.all():
        return rows
    for part, ok in zip(rows["part"], keep):
        if not ok:
            counts.per_part[part] -= 1
            counts.blurred_poses += 1
    for part in [q for q, c in counts.per_part.items() if c == 0]:
        del counts.per_part[part]
    return {k: [v for v, ok in zip(col, keep) if ok] for k, col in rows.items()}


#: semantic guards (`_implausible`): a joint command beyond this magnitude (rad or m) is not a command
MAX_COMMAND = 1e3
#: a pose farther from its part's median position than this many times the part's 90th percentile
#: distance from it, plus `WORKSPACE_MARGIN_M`, is outside the part's workspace
WORKSPACE_FACTOR = 4.0
WORKSPACE_MARGIN_M = 0.1
#: a pose that jumps away from both its neighbours in time (within `SPIKE_MAX_GAP_S`) by more than
#: `SPIKE_FACTOR` times the part's median step and at least `SPIKE_MIN_M`, while they agree with
#: each other to a quarter of that jump, is a spike no motion explains
SPIKE_MAX_GAP_S = 0.2
SPIKE_FACTOR = 10.0
SPIKE_MIN_M = 0.05


def _implausible(action_rows: list[tuple[int, int, np.ndarray]], rows: dict[str, list[Any]],
                 counts: ExtractCounts, *, log: str
                 ) -> tuple[list[tuple[int, int, np.ndarray]], dict[str, list[Any]]]:
    """Semantic guards for values no checksum covers (a bag's payload, a pose array's floats): a step
    whose command exceeds `MAX_COMMAND` is dropped (its frame's step lost); a pose outside its
    part's workspace (`WORKSPACE_FACTOR`) or a spike between two neighbours
    in time that agree (`SPIKE_FACTOR`) is dropped. Each is counted as invalid content
    (``implausible_command``, ``implausible_pose``), so it shows in ``summary.json`` and on stderr
    and ``--strict`` refuses it. What they cannot see (a value changed within what the arm could
    have done) is left to the robust fit: docs/logs.md says so."""
    bad_steps = set()
    for step, t_ns, values in action_rows:
        v = np.asarray(values, dtype=np.float64)
        if v.size and not (np.abs(v) <= MAX_COMMAND).all():
            bad_steps.add(step)
            counts.drop("implausible_command", f"the command of step {step} (t={t_ns}) holds "
                        f"{float(v[np.argmax(np.abs(v))]):.3g}, beyond {MAX_COMMAND:g} rad or m")
    if bad_steps:
        action_rows = [a for a in action_rows if a[0] not in bad_steps]
        counts.steps -= len(bad_steps)
        counts.steps_lost += len(bad_steps)
    n = len(rows["part"])
    if not n:
        return action_rows, rows
    p = np.column_stack([np.array(rows[k], dtype=np.float64) for k in ("tx", "ty", "tz")])
    t = np.array(rows["t_ns"], dtype=np.float64) * 1e-9
    steps = np.array(rows["step"])
    why: dict[int, str] = {int(i): "the step's command was dropped" for i in np.flatnonzero(np.isin(steps, list(bad_steps)))}
    by_part: dict[str, list[int]] = {}
    for row, part in enumerate(rows["part"]):
        by_part.setdefault(part, []).append(row)
    for idx_list in by_part.values():
        idx = np.array([i for i in idx_list if i not in why])
        if len(idx) < 8:
            continue
        dev = np.linalg.norm(p[idx] - np.median(p[idx], axis=0), axis=1)
        limit = WORKSPACE_FACTOR * float(np.percentile(dev, 90)) + WORKSPACE_MARGIN_M
        for k, d in zip(idx[dev > limit], dev[dev > limit]):
            why[int(k)] = f"{d:.3g} m from the part's median position (its workspace: {limit:.3g} m)"
        idx = idx[dev <= limit]
        idx = idx[np.argsort(t[idx], kind="stable")]
        if len(idx) < 3:
            continue
        step_m = np.linalg.norm(np.diff(p[idx], axis=0), axis=1)
        jump = max(SPIKE_MIN_M, SPIKE_FACTOR * float(np.median(step_m)))
        prev, mid, nxt = idx[:-2], idx[1:-1], idx[2:]
        a = np.linalg.norm(p[mid] - p[prev], axis=1)
        b = np.linalg.norm(p[mid] - p[nxt], axis=1)
        c = np.linalg.norm(p[nxt] - p[prev], axis=1)
        near = (t[mid] - t[prev] <= SPIKE_MAX_GAP_S) & (t[nxt] - t[mid] <= SPIKE_MAX_GAP_S)
        spike = near & (np.minimum(a, b) > jump) & (c < np.minimum(a, b) / 4)
        for k, d in zip(mid[spike], np.minimum(a, b)[spike]):
            why[int(k)] = f"it jumps {d:.3g} m away from both its neighbours in time, which agree"
    if not why:
        return action_rows, rows
    for i in sorted(why):
        if steps[i] not in bad_steps:
            counts.drop("implausible_pose", f"the pose of {str(rows['part'][i])[:40]!r} at step {steps[i]} "
                        f"(t={rows['t_ns'][i]}): {why[i]}")
        counts.per_part[rows["part"][i]] -= 1
    for part in [q for q, c in counts.per_part.items() if c == 0]:
        del counts.per_part[part]
    keep = [i not in why for i in range(n)]
    return action_rows, {k: [v for v, ok in zip(col, keep) if ok] for k, col in rows.items()}


def _length(values: Any) -> int:
    try:
        return len(values) if values is not None else 0
    except TypeError:
        return 0


def _pair_at_exposure(track: list[tuple[int, np.ndarray]], action_rows: list[tuple[int, int, np.ndarray]],
                      rows: dict[str, list[Any]], params: ExtractParams, counts: ExtractCounts, *, log: str
                      ) -> tuple[LatencyEstimate, list[tuple[int, int, np.ndarray]], dict[str, list[Any]]]:
    """Where the commands stream: every step's action becomes the command interpolated at its frame's
    exposure time (stamp less the latency, given or estimated), and the steps whose exposure comes
    before the first command are dropped (counted as frames without a command). Held commands keep
    the pairing of the loop (the latest command), with latency 0."""
    given = params.camera_latency_ms
    commands = CommandTrack(np.array([t for t, _ in track], dtype=np.int64),
                            np.array([v for _, v in track], dtype=np.float64).reshape(len(track), -1))
    if not commands.streams or len(track) < 2 * len(action_rows):  # a command per frame is a step's command
        note = "" if not given else (f"--camera-latency-ms {given:g} is not used: the commands are held from one "
                                     "step to the next, and a frame shows the latest")
        return LatencyEstimate(0.0, "none", note), action_rows, rows
    step_t = np.array([a[1] for a in action_rows], dtype=np.int64)
    if given is not None:
        latency = LatencyEstimate(given * 1e-3, "given")
    else:
        index_of = {a[0]: i for i, a in enumerate(action_rows)}
        by_part: dict[str, list[tuple[Any, ...]]] = {}
        for row in zip(rows["step"], rows["part"], rows["tx"], rows["ty"], rows["tz"], rows["qx"], rows["qy"],
                       rows["qz"], rows["qw"]):
            by_part.setdefault(row[1], []).append((index_of[row[0]], *row[2:]))
        poses = {p: (np.array([r[0] for r in v]), np.array([r[1:4] for r in v]), np.array([r[4:8] for r in v]))
                 for p, v in by_part.items()}
        latency = estimate_latency(commands, step_t, poses)
    values, valid = commands.at(step_t - int(round(latency.latency_s * 1e9)))
    if not valid.all():
        gone = {a[0] for a, ok in zip(action_rows, valid) if not ok}
        counts.frames_without_command += len(gone)
        counts.steps -= len(gone)
        keep = [s not in gone for s in rows["step"]]
        for part, ok in zip(rows["part"], keep):
            if not ok:
                counts.per_part[part] -= 1
        rows = {k: [v for v, ok in zip(col, keep) if ok] for k, col in rows.items()}
        for part in [p for p, n in counts.per_part.items() if n == 0]:
            del counts.per_part[part]
    out = [(a[0], a[1], v) for a, v, ok in zip(action_rows, values, valid) if ok]
    if not out:
        raise LogFormatError(f"{log}: every frame was exposed before the first command (camera latency "
                             f"{latency.latency_s * 1e3:.0f} ms)")
    return latency, out, rows


def rare_parts(per_part: Mapping[str, int], steps: int, min_visibility: float, *, log: str) -> dict[str, float]:
    """The parts (found in the log) seen in fewer than `min_visibility` of the `steps`: part ->
    fraction of steps seen; a `LogFormatError` naming `log` if that is every part."""
    left_out = {p: n / steps for p, n in per_part.items() if n < min_visibility * steps}
    if per_part and len(left_out) == len(per_part):
        best = max(left_out, key=lambda p: (left_out[p], p))
        raise LogFormatError(f"{log}: no part is seen in at least {min_visibility:.0%} of the {steps} steps (the most "
                             f"often seen, {best}, in {left_out[best]:.0%}); lower --min-visibility or record the "
                             "markers in view")
    return left_out


def _natural(name: str) -> tuple[Any, ...]:
    """Sort key that puts ``tag_2`` before ``tag_10``."""
    import re

    return tuple((0, int(t)) if t.isdigit() else (1, t) for t in re.split(r"(\d+)", name))


def _part_name(name: Any) -> str:
    part = str(name)
    if not part.strip() or part == CAMERA_FRAME:
        raise Invalid(f"a pose names part {part[:40]!r} (empty, or the camera's own frame)")
    return part


#: part, t, q, markers fused, reprojection px, 1-sigma position (m) and orientation (rad) uncertainty
Pose = tuple[str, tuple[float, ...], tuple[float, ...], int, float, float, float]


def _tf_poses(msg: Any) -> tuple[list[Pose], list[str]]:
    """The (part, t, q) of a ``TFMessage``'s transforms, and why the others are invalid."""
    out: list[Pose] = []
    problems: list[str] = []
    try:
        transforms = list(msg.transforms)
    except (AttributeError, TypeError):
        raise Invalid("the message is not a TFMessage") from None
    for t in transforms:
        try:
            tr = t.transform
            out.append((_part_name(t.child_frame_id),
                        *pose_fields(_xyz(tr.translation, "xyz"), _xyz(tr.rotation, "xyzw")), 0, math.nan, math.nan,
                        math.nan))
        except AttributeError:
            problems.append("a transform lacks its fields")
        except Invalid as exc:
            problems.append(str(exc))
    return out, problems


def _inner_pose(value: Any) -> Any:
    """The ``geometry_msgs/Pose`` inside a PoseWithCovarianceStamped, PoseWithCovariance, PoseStamped
    or Pose (the field layouts of the tag detectors)."""
    for _ in range(3):
        if hasattr(value, "position") and hasattr(value, "orientation"):
            return value
        value = getattr(value, "pose", None)
    raise AttributeError("no pose")


def _tag_ids(value: Any) -> list[int]:
    """A detection's id: one int (isaac_ros) or a list of them (apriltag_ros, a bundle if several)."""
    ids = np.asarray(value).ravel()
    if ids.size == 0 or (ids.dtype.kind not in "iu" and not (ids.dtype.kind == "f" and np.all(ids == np.round(ids)))):
        raise Invalid(f"a tag detection's id is {value!r}, expected an integer or a list of them")
    return [int(i) for i in ids]


def _tag_poses(m: C.LogMessage) -> tuple[list[Pose], list[str]]:
    """The tags of an ``AprilTagDetectionArray`` (apriltag_ros for ROS 1 and 2: ``id`` list, ``size``
    list, ``pose`` a PoseWithCovarianceStamped; isaac_ros: ``family``, ``id``, ``pose``), one part
    per tag id, ``tag_<id>`` (a bundle of several ids ``tag_<id>_<id>...``), posed in the camera frame
    the detector reports them in. A detector message without poses (apriltag_msgs: corners only) is
    a `LogFormatError`: such a log needs its images."""
    try:
        detections = list(m.message.detections)
    except (AttributeError, TypeError):
        raise Invalid(f"the message is not a {m.typename} (no detections)") from None
    out: list[Pose] = []
    problems: list[str] = []
    for d in detections:
        if not hasattr(d, "pose"):
            raise LogFormatError(f"topic {m.topic} ({m.typename}) carries tag detections without poses (corners "
                                 "only); extract the images instead (--image-topic), with --marker-size and "
                                 "--dictionary for the tag family")
        try:
            ids = _tag_ids(d.id)
            p = _inner_pose(d.pose)
            out.append((TAG_PART_PREFIX + "_".join(str(i) for i in ids),
                        *pose_fields(_xyz(p.position, "xyz"), _xyz(p.orientation, "xyzw")), 0, math.nan, math.nan,
                        math.nan))
        except AttributeError:
            problems.append("a tag detection lacks its id or pose fields")
        except Invalid as exc:
            problems.append(str(exc))
    return out, problems


def _given_poses(m: C.LogMessage) -> tuple[list[Pose], list[str]]:
    """Part poses a log carries already: TFMessage (parts named by child frame), PoseArray
    (``<topic>/<index>``), PoseStamped or PointStamped (the topic's last name; a point is a position
    without orientation) or a tag detector's AprilTagDetectionArray (`_tag_poses`); and why others
    were invalid."""
    if m.typename.endswith("TFMessage"):
        return _tf_poses(m.message)
    if m.typename.endswith(TAG_ARRAY):
        return _tag_poses(m)
    out: list[Pose] = []
    problems: list[str] = []
    if m.typename.endswith("PointStamped"):
        try:
            point = m.message.point
            return [(_part_name(m.topic.rstrip("/").split("/")[-1]), *pose_fields(_xyz(point, "xyz"), _NAN4), 0,
                     math.nan, math.nan, math.nan)], []
        except AttributeError:
            raise Invalid(f"the message is not a {m.typename}") from None
    if m.typename.endswith("PoseArray") or m.typename.endswith("PoseStamped"):
        name = m.topic.rstrip("/").split("/")[-1]
        try:
            poses = list(m.message.poses) if m.typename.endswith("PoseArray") else [m.message.pose]
        except (AttributeError, TypeError):
            raise Invalid(f"the message is not a {m.typename}") from None
        for i, p in enumerate(poses):
            try:
                out.append((f"{name}/{i}" if m.typename.endswith("PoseArray") else _part_name(name),
                            *pose_fields(_xyz(p.position, "xyz"), _xyz(p.orientation, "xyzw")), 0, math.nan,
                            math.nan, math.nan))
            except AttributeError:
                problems.append("a pose lacks its fields")
            except Invalid as exc:
                problems.append(str(exc))
        return out, problems
    raise LogFormatError(f"topic {m.topic} has type {m.typename}; expected tf2_msgs/TFMessage, "
                         "geometry_msgs/PoseArray, PoseStamped or PointStamped, or an AprilTagDetectionArray")


def layout_part_order(header: C.LogHeader) -> list[str]:
    """The parts in the log's own order (its fiducial layout), if it has one."""
    try:
        layout = header.json_attachment(C.ATTACHMENT_FIDUCIALS)
    except LogFormatError:
        return []  # the order is cosmetic for a log that carries poses; an image log needs the layout and says so
    if isinstance(layout, dict) and isinstance(layout.get("parts"), list):
        return [str(p["name"]) for p in layout["parts"] if isinstance(p, dict) and "name" in p]
    return []
