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
from typing import Any, Literal

import numpy as np
import pyarrow as pa

from pipeline.errors import ConfigError, LogFormatError
from pipeline.io import contracts as C
from pipeline.transforms import (
    pose_errors,
    pose_from_matrix,
    pose_from_ros,
    poses_from_tf,
    transform_from_ros,
)


@dataclass(frozen=True)
class ExtractParams:
    image_topic: str = C.TOPIC_IMAGE
    camera_info_topic: str = C.TOPIC_CAMERA_INFO
    command_topic: str = C.TOPIC_COMMAND
    observed_topic: str = C.TOPIC_OBSERVED
    settle_ms: float = 0.0
    layout_file: str | None = None  # a fiducials.json for logs that carry none
    dictionary: str | None = None  # override the layout's ArUco dictionary

    def __post_init__(self) -> None:
        if not (isinstance(self.settle_ms, (int, float)) and math.isfinite(self.settle_ms) and self.settle_ms >= 0):
            raise ConfigError(f"--settle-ms must be a finite, non-negative number of milliseconds, got "
                              f"{self.settle_ms!r}")


@dataclass(frozen=True)
class ExtractPlan:
    """Which topics an extraction reads and how (decided from the log's topics before reading)."""

    use_images: bool
    frame_topic: str
    topics: tuple[str, ...]  # the topics to stream


@dataclass
class ExtractCounts:
    frames: int = 0
    steps: int = 0
    frames_without_command: int = 0
    undecodable_images: int = 0
    non_finite_poses: int = 0
    per_part: dict[str, int] = field(default_factory=dict)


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


def plan_extraction(topics: Mapping[str, tuple[str, int]], params: ExtractParams, *, log: str) -> ExtractPlan:
    """Check that the log has what the extraction needs; `log` names it in errors."""
    if not topics:
        raise LogFormatError(f"{log} holds no complete messages")
    if params.command_topic not in topics:
        raise LogFormatError(f"no topic {params.command_topic} in {log}; it has {', '.join(sorted(topics)) or 'none'}; "
                             "pass --command-topic")
    use_images = params.observed_topic not in topics
    if use_images and params.image_topic not in topics:
        raise LogFormatError(f"no topic {params.image_topic} or {params.observed_topic} in {log}; it has "
                             f"{', '.join(sorted(topics))}; pass --image-topic or --observed-topic")
    _expect_type(log, topics, params.command_topic, ("JointState",), "--command-topic")
    wanted = [params.command_topic, C.TOPIC_GROUND_TRUTH, C.TOPIC_EVENTS]
    if use_images:
        _expect_type(log, topics, params.image_topic, ("CompressedImage", "Image"), "--image-topic")
        if params.camera_info_topic not in topics:
            raise LogFormatError(f"no topic {params.camera_info_topic} in {log} for the camera intrinsics; it has "
                                 f"{', '.join(sorted(topics))}; pass --camera-info-topic")
        _expect_type(log, topics, params.camera_info_topic, ("CameraInfo",), "--camera-info-topic")
        wanted += [params.image_topic, params.camera_info_topic]
    else:
        _expect_type(log, topics, params.observed_topic, ("TFMessage", "PoseArray", "PoseStamped"), "--observed-topic")
        wanted.append(params.observed_topic)
    return ExtractPlan(use_images, params.image_topic if use_images else params.observed_topic, tuple(wanted))


def _expect_type(log: str, topics: Mapping[str, tuple[str, int]], topic: str, kinds: tuple[str, ...],
                 option: str) -> None:
    typename = topics[topic][0]
    if typename.split("/")[-1] not in kinds:
        raise LogFormatError(f"topic {topic} in {log} has type {typename}; {option} expects " + " or ".join(kinds))


def _grouped(messages: Iterable[C.LogMessage]) -> Iterator[list[C.LogMessage]]:
    group: list[C.LogMessage] = []
    for m in messages:
        if group and m.log_time_ns != group[0].log_time_ns:
            yield group
            group = []
        group.append(m)
    if group:
        yield group


class _MarkerRows:
    def __init__(self) -> None:
        self.rows: dict[str, list[Any]] = {f.name: [] for f in C.MARKERS}

    def add(self, step: int, marker_id: int, part: str, corners: np.ndarray) -> None:
        for key, value in zip(("step", "marker_id", "part", "corners_px"),
                              (step, marker_id, part, [float(v) for v in np.asarray(corners).reshape(8)])):
            self.rows[key].append(value)

    def table(self) -> pa.Table:
        return pa.table({f.name: pa.array(self.rows[f.name], type=f.type) for f in C.MARKERS}, schema=C.MARKERS)


def extract_messages(messages: Iterable[C.LogMessage], plan: ExtractPlan, params: ExtractParams, *, log: str,
                     layout: Mapping[str, Any] | None = None, part_order: Iterable[str] = (),
                     progress: Callable[[int], None] | None = None) -> Extraction:
    """The tables from a stream of the plan's messages in log order.

    `layout`: the decoded fiducial layout (``fiducials.json``) for image logs; `part_order`: the
    log's own order of the parts (others follow by name)."""
    detector = None
    if plan.use_images:
        from pipeline.perception.markers import ImageDetector, layout_from_json

        if layout is None:
            raise LogFormatError(f"{log} has no {C.ATTACHMENT_FIDUCIALS} attachment describing its markers; "
                                 "pass --layout FIDUCIALS.json")
        if params.dictionary:
            import cv2

            if not params.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, params.dictionary):
                raise ConfigError(f"--dictionary {params.dictionary!r} is not an OpenCV ArUco dictionary "
                                  "(e.g. DICT_4X4_50, DICT_6X6_250)")
            layout = {**layout, "dictionary": params.dictionary}
        detector = ImageDetector(layout_from_json(layout, source=params.layout_file or f"{log} "
                                                  f"({C.ATTACHMENT_FIDUCIALS})"))
    settle_ns = int(round(params.settle_ms * 1e6))
    joints: list[str] | None = None
    commands: deque[tuple[int, np.ndarray]] = deque()
    k_matrix: np.ndarray | None = None
    dist: np.ndarray | None = None
    rows: dict[str, list[Any]] = {f.name: [] for f in C.OBSERVATIONS}
    markers = _MarkerRows() if detector is not None else None
    action_rows: list[tuple[int, int, np.ndarray]] = []
    truth_errors: list[tuple[float, float]] = []
    truth_events: list[dict[str, Any]] | None = None
    counts = ExtractCounts()
    for group in _grouped(messages):
        truth: dict[str, np.ndarray] | None = None
        frames = []
        for m in group:
            if m.topic == params.command_topic:
                names = list(m.message.name)
                if joints is None:
                    bad = [n for n in names if n in C.RESERVED_COLUMNS]
                    if bad:
                        raise LogFormatError(f"{log}: joint named {bad[0]!r} clashes with a reserved column "
                                             f"({', '.join(C.RESERVED_COLUMNS)})")
                    joints = names
                elif names != joints:
                    raise LogFormatError(f"{log}: the command at t={m.log_time_ns} names joints {names}, "
                                         f"earlier commands {joints}")
                commands.append((m.log_time_ns, np.array(m.message.position, dtype=np.float64)))
            elif detector is not None and m.topic == params.camera_info_topic:
                k_matrix = np.array(m.message.k, dtype=np.float64).reshape(3, 3)
                d = np.array(m.message.d, dtype=np.float64)
                dist = d if d.size and np.any(d != 0) else None
            elif m.topic == C.TOPIC_GROUND_TRUTH:
                truth = poses_from_tf(m.message)
            elif m.topic == C.TOPIC_EVENTS:
                try:
                    event = json.loads(m.message.data)
                except (json.JSONDecodeError, TypeError, AttributeError):
                    raise LogFormatError(f"{log}: a {C.TOPIC_EVENTS} message is not a JSON record") from None
                if isinstance(event, dict) and isinstance(event.get("step"), int):
                    truth_events = [*(truth_events or []), event]
            elif m.topic == plan.frame_topic:
                frames.append(m)
        for m in frames:
            counts.frames += 1
            # the latest command sent at least settle_ns before the frame
            while len(commands) > 1 and commands[1][0] <= m.log_time_ns - settle_ns:
                commands.popleft()
            if not commands or commands[0][0] > m.log_time_ns - settle_ns:
                counts.frames_without_command += 1
                continue
            step = counts.steps
            if detector is not None:
                if k_matrix is None:
                    raise LogFormatError(f"{log}: a frame at t={m.log_time_ns} comes before any "
                                         f"{params.camera_info_topic} message")
                from pipeline.perception.images import gray_from_message

                gray = gray_from_message(m)
                if gray is None:
                    counts.undecodable_images += 1
                    continue
                found = detector.detect_frame(gray, k_matrix, dist)
                assert markers is not None
                for det in found.markers:
                    spec = detector.layout.part_of(det.marker_id)
                    markers.add(step, det.marker_id, spec.name if spec is not None else "", det.corners)
                poses = [(o.part, o.cam_from_part, o.n_markers, o.reprojection_px, o.sigma_t, o.sigma_r)
                         for o in found.parts]
            else:
                poses = _given_poses(m)
            counts.steps += 1
            action_rows.append((step, m.log_time_ns, commands[0][1]))
            for part, cam_from_part, n_markers, reproj, sigma_t, sigma_r in poses:
                if not np.all(np.isfinite(cam_from_part)):
                    counts.non_finite_poses += 1
                    continue
                t, q = pose_from_matrix(cam_from_part)
                for key, value in zip(("step", "t_ns", "part", "tx", "ty", "tz", "qx", "qy", "qz", "qw",
                                       "n_markers", "reprojection_px", "sigma_t_m", "sigma_r_rad"),
                                      (step, m.log_time_ns, part, *t, *q, n_markers, reproj, sigma_t, sigma_r)):
                    rows[key].append(value)
                counts.per_part[part] = counts.per_part.get(part, 0) + 1
                if truth is not None and part in truth:
                    dt, dr = pose_errors(cam_from_part, truth[part])
                    truth_errors.append((float(dt), float(dr)))
            if progress is not None:
                progress(1)
    if joints is None or counts.steps == 0:
        raise LogFormatError(f"{log}: no frame could be paired with a command (frames {counts.frames}); "
                             "check --settle-ms")
    if not rows["part"]:
        raise LogFormatError(f"{log}: no marker was ever seen in {counts.steps} steps")
    observations = pa.table({f.name: pa.array(rows[f.name], type=f.type) for f in C.OBSERVATIONS},
                            schema=C.OBSERVATIONS)
    values = np.array([a[2] for a in action_rows])
    columns = {"step": pa.array([a[0] for a in action_rows], pa.int64()),
               "t_ns": pa.array([a[1] for a in action_rows], pa.int64())}
    columns.update({j: pa.array(values[:, i], pa.float64()) for i, j in enumerate(joints)})
    actions = pa.table(columns, schema=C.actions_schema(joints))
    order = list(part_order)
    parts = order + sorted(p for p in counts.per_part if p not in order)
    truth_stats = None
    if truth_errors:
        e = np.array(truth_errors)
        truth_stats = C.ErrorVsTruth(
            translation_mm=C.ErrorStats(median=float(np.median(e[:, 0]) * 1e3),
                                        p95=float(np.percentile(e[:, 0], 95) * 1e3)),
            rotation_deg=C.ErrorStats(median=float(np.degrees(np.median(e[:, 1]))),
                                      p95=float(np.degrees(np.percentile(e[:, 1], 95)))))
    return Extraction(observations, actions, None if markers is None else markers.table(),
                      "images" if plan.use_images else "poses", joints, parts, counts, truth_stats, truth_events)


def _given_poses(m: C.LogMessage) -> list[tuple[str, np.ndarray, int, float, float, float]]:
    """Part poses a log carries already: TFMessage (parts named by child frame), PoseArray
    (``<topic>/<index>``) or PoseStamped (the topic's last name)."""
    if m.typename.endswith("TFMessage"):
        return [(t.child_frame_id, transform_from_ros(t.transform), 0, math.nan, math.nan, math.nan)
                for t in m.message.transforms]
    if m.typename.endswith("PoseArray"):
        return [(f"{m.topic.rstrip('/').split('/')[-1]}/{i}", pose_from_ros(p), 0, math.nan, math.nan, math.nan)
                for i, p in enumerate(m.message.poses)]
    if m.typename.endswith("PoseStamped"):
        return [(m.topic.rstrip("/").split("/")[-1], pose_from_ros(m.message.pose), 0, math.nan, math.nan, math.nan)]
    raise LogFormatError(f"topic {m.topic} has type {m.typename}; expected tf2_msgs/TFMessage, "
                         "geometry_msgs/PoseArray or geometry_msgs/PoseStamped")


def layout_part_order(header: C.LogHeader) -> list[str]:
    """The parts in the log's own order (its fiducial layout), if it has one."""
    layout = header.json_attachment(C.ATTACHMENT_FIDUCIALS)
    if isinstance(layout, dict) and isinstance(layout.get("parts"), list):
        return [str(p["name"]) for p in layout["parts"] if isinstance(p, dict) and "name" in p]
    return []
