"""Stage `extract`: from a babbling log to the observations and actions tables.

Streams the log once (memory stays flat), groups messages by timestamp, pairs every frame with
the latest command sent at least `settle_ns` before it (never a later one), and turns the frame
into part poses: detected in the image, or passed through where the log already carries poses
(the recorder's fast mode, or a real robot's tracker).
"""
from __future__ import annotations

import hashlib
import math
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from . import __version__
from . import logs as L
from . import tables as T
from .errors import ConfigError, LogFormatError
from .transforms import pose_from_matrix, pose_from_ros, poses_from_tf, transform_from_ros


@dataclass(frozen=True)
class ExtractParams:
    image_topic: str = L.TOPIC_IMAGE
    camera_info_topic: str = L.TOPIC_CAMERA_INFO
    command_topic: str = L.TOPIC_COMMAND
    observed_topic: str = L.TOPIC_OBSERVED
    settle_ms: float = 0.0
    layout_file: str | None = None  # a fiducials.json for logs that carry none
    dictionary: str | None = None  # override the layout's ArUco dictionary


@dataclass
class ExtractResult:
    observations: pa.Table
    actions: pa.Table
    summary: dict[str, Any]


@dataclass
class _Counts:
    frames: int = 0
    steps: int = 0
    frames_without_command: int = 0
    undecodable_images: int = 0
    non_finite_poses: int = 0
    per_part: dict[str, int] = field(default_factory=dict)


def file_digest(path: Path) -> str:
    """sha256 of a log's content (a bag directory: of its files in name order)."""
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        with open(f, "rb") as stream:
            for block in iter(lambda: stream.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def _grouped(messages: Iterator[L.LogMessage]) -> Iterator[list[L.LogMessage]]:
    group: list[L.LogMessage] = []
    for m in messages:
        if group and m.log_time_ns != group[0].log_time_ns:
            yield group
            group = []
        group.append(m)
    if group:
        yield group


def extract(log: Path, params: ExtractParams = ExtractParams(),
            progress: Callable[[int], None] | None = None) -> ExtractResult:
    if not math.isfinite(params.settle_ms) or params.settle_ms < 0:
        raise ConfigError(f"--settle-ms must be a finite, non-negative number of milliseconds, got {params.settle_ms}")
    reader = L.open_log(log)
    header = reader.header()
    topics = reader.topics()
    if not topics:
        raise LogFormatError(f"{log} holds no complete messages" + (" (it is truncated before its first complete chunk)"
                                                                    if reader.truncated else ""))
    if params.command_topic not in topics:
        raise LogFormatError(f"no topic {params.command_topic} in {log}; it has {', '.join(sorted(topics)) or 'none'}; "
                             "pass --command-topic")
    use_images = params.observed_topic not in topics
    if use_images and params.image_topic not in topics:
        raise LogFormatError(f"no topic {params.image_topic} or {params.observed_topic} in {log}; it has "
                             f"{', '.join(sorted(topics))}; pass --image-topic or --observed-topic")
    detector = None
    if use_images:
        from .perception import (
            ImageDetector,  # noqa: PLC0415 - OpenCV only where frames are decoded
            layout_from_json,  # noqa: PLC0415
        )

        source = params.layout_file or f"{log} ({L.ATTACHMENT_FIDUCIALS})"
        layout = _load_layout(params.layout_file) if params.layout_file else header.json_attachment(L.ATTACHMENT_FIDUCIALS)
        if layout is None:
            raise LogFormatError(f"{log} has no {L.ATTACHMENT_FIDUCIALS} attachment describing its markers; "
                                 "pass --layout FIDUCIALS.json")
        if params.dictionary:
            import cv2  # noqa: PLC0415

            if not params.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, params.dictionary):
                raise ConfigError(f"--dictionary {params.dictionary!r} is not an OpenCV ArUco dictionary "
                                  "(e.g. DICT_4X4_50, DICT_6X6_250)")
            layout = {**layout, "dictionary": params.dictionary}
        detector = ImageDetector(layout_from_json(layout, source=source))
    frame_topic = params.image_topic if use_images else params.observed_topic
    _expect_type(log, topics, params.command_topic, ("JointState",), "--command-topic")
    if use_images:
        _expect_type(log, topics, params.image_topic, ("CompressedImage", "Image"), "--image-topic")
        if params.camera_info_topic not in topics:
            raise LogFormatError(f"no topic {params.camera_info_topic} in {log} for the camera intrinsics; it has "
                                 f"{', '.join(sorted(topics))}; pass --camera-info-topic")
        _expect_type(log, topics, params.camera_info_topic, ("CameraInfo",), "--camera-info-topic")
    else:
        _expect_type(log, topics, params.observed_topic, ("TFMessage", "PoseArray", "PoseStamped"), "--observed-topic")
    wanted = [params.command_topic, frame_topic, L.TOPIC_GROUND_TRUTH]
    if use_images:
        wanted.append(params.camera_info_topic)
    settle_ns = int(round(params.settle_ms * 1e6))

    joints: list[str] | None = None
    commands: deque[tuple[int, np.ndarray]] = deque()
    k_matrix: np.ndarray | None = None
    dist: np.ndarray | None = None
    rows: dict[str, list[Any]] = {f.name: [] for f in T.OBSERVATIONS}
    action_rows: list[tuple[int, int, np.ndarray]] = []
    truth_errors: list[tuple[float, float]] = []
    counts = _Counts()
    for group in _grouped(reader.messages(wanted)):
        truth: dict[str, np.ndarray] | None = None
        frames = []
        for m in group:
            if m.topic == params.command_topic:
                names = list(m.message.name)
                if joints is None:
                    bad = [n for n in names if n in T.RESERVED_COLUMNS]
                    if bad:
                        raise LogFormatError(f"{log}: joint named {bad[0]!r} clashes with a reserved column "
                                             f"({', '.join(T.RESERVED_COLUMNS)})")
                    joints = names
                elif names != joints:
                    raise LogFormatError(f"{log}: the command at t={m.log_time_ns} names joints {names}, "
                                         f"earlier commands {joints}")
                commands.append((m.log_time_ns, np.array(m.message.position, dtype=np.float64)))
            elif m.topic == params.camera_info_topic:
                k_matrix = np.array(m.message.k, dtype=np.float64).reshape(3, 3)
                d = np.array(m.message.d, dtype=np.float64)
                dist = d if d.size and np.any(d != 0) else None
            elif m.topic == L.TOPIC_GROUND_TRUTH:
                truth = poses_from_tf(m.message)
            else:
                frames.append(m)
        for m in frames:
            counts.frames += 1
            # the latest command sent at least settle_ns before the frame
            while len(commands) > 1 and commands[1][0] <= m.log_time_ns - settle_ns:
                commands.popleft()
            if not commands or commands[0][0] > m.log_time_ns - settle_ns:
                counts.frames_without_command += 1
                continue
            if detector is not None:
                if k_matrix is None:
                    raise LogFormatError(f"{log}: a frame at t={m.log_time_ns} comes before any "
                                         f"{params.camera_info_topic} message")
                if m.typename.endswith("CompressedImage"):
                    found = detector.detect_compressed(bytes(m.message.data), k_matrix, dist)
                else:
                    gray = gray_from_raw(m.message)
                    found = None if gray is None else detector.detect(gray, k_matrix, dist)
                if found is None:
                    counts.undecodable_images += 1
                    continue
                poses = [(o.part, o.cam_from_part, o.n_markers, o.reprojection_px) for o in found]
            else:
                poses = _given_poses(m)
            step = counts.steps
            counts.steps += 1
            action_rows.append((step, m.log_time_ns, commands[0][1]))
            for part, cam_from_part, n_markers, reproj in poses:
                if not np.all(np.isfinite(cam_from_part)):
                    counts.non_finite_poses += 1
                    continue
                t, q = pose_from_matrix(cam_from_part)
                for key, value in zip(("step", "t_ns", "part", "tx", "ty", "tz", "qx", "qy", "qz", "qw",
                                       "n_markers", "reprojection_px"),
                                      (step, m.log_time_ns, part, *t, *q, n_markers, reproj)):
                    rows[key].append(value)
                counts.per_part[part] = counts.per_part.get(part, 0) + 1
                if truth is not None and part in truth:
                    d = np.linalg.inv(truth[part]) @ cam_from_part
                    cos = np.clip((np.trace(d[:3, :3]) - 1) / 2, -1.0, 1.0)
                    truth_errors.append((float(np.linalg.norm(cam_from_part[:3, 3] - truth[part][:3, 3])),
                                         float(np.arccos(cos))))
            if progress is not None:
                progress(1)
    if joints is None or counts.steps == 0:
        raise LogFormatError(f"{log}: no frame could be paired with a command (frames {counts.frames}, "
                             f"commands {topics.get(params.command_topic, ('', 0))[1]}); check --settle-ms")
    if not rows["part"]:
        raise LogFormatError(f"{log}: no marker was ever seen in {counts.steps} steps")
    observations = pa.table({f.name: pa.array(rows[f.name], type=f.type) for f in T.OBSERVATIONS},
                            schema=T.OBSERVATIONS)
    schema = T.actions_schema(joints)
    values = np.array([a[2] for a in action_rows])
    columns = {"step": pa.array([a[0] for a in action_rows], pa.int64()),
               "t_ns": pa.array([a[1] for a in action_rows], pa.int64())}
    columns.update({j: pa.array(values[:, i], pa.float64()) for i, j in enumerate(joints)})
    actions = pa.table(columns, schema=schema)
    parts = _part_order(header, counts.per_part)
    summary: dict[str, Any] = {
        "provenance": {"version": __version__, "stage": "extract", "input": str(log), "input_sha256": file_digest(log),
                       "params": asdict(params)},
        "source": "images" if use_images else "poses",
        "frames_read": counts.frames, "steps": counts.steps, "truncated": reader.truncated,
        "frames_without_command": counts.frames_without_command, "undecodable_images": counts.undecodable_images,
        "non_finite_poses_dropped": counts.non_finite_poses,
        "joints": joints, "parts": parts,
        "detection_rate": {p: counts.per_part.get(p, 0) / counts.steps for p in parts},
    }
    if truth_errors:
        e = np.array(truth_errors)
        summary["error_vs_ground_truth"] = {
            "translation_mm": {"median": float(np.median(e[:, 0]) * 1e3), "p95": float(np.percentile(e[:, 0], 95) * 1e3)},
            "rotation_deg": {"median": float(np.degrees(np.median(e[:, 1]))),
                             "p95": float(np.degrees(np.percentile(e[:, 1], 95)))},
        }
    return ExtractResult(observations, actions, summary)


def _expect_type(log: Path, topics: dict[str, tuple[str, int]], topic: str, kinds: tuple[str, ...],
                 option: str) -> None:
    typename = topics[topic][0]
    if typename.split("/")[-1] not in kinds:
        raise LogFormatError(f"topic {topic} in {log} has type {typename}; {option} expects "
                             + " or ".join(kinds))


_RAW_CHANNELS = {"mono8": 1, "8UC1": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "8UC3": 3}


def gray_from_raw(msg: Any) -> np.ndarray | None:
    """Grey image from a raw ``sensor_msgs/Image`` with 8-bit channels; None if it cannot be read."""
    import cv2

    channels = _RAW_CHANNELS.get(msg.encoding)
    if channels is None:
        return None
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if data.size < msg.step * msg.height or msg.step < msg.width * channels:
        return None
    img = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, : msg.width * channels]
    img = img.reshape(msg.height, msg.width, channels)
    if channels == 1:
        return np.ascontiguousarray(img[:, :, 0])
    code = {("rgb8", 3): cv2.COLOR_RGB2GRAY, ("rgba8", 4): cv2.COLOR_RGBA2GRAY,
            ("bgra8", 4): cv2.COLOR_BGRA2GRAY}.get((msg.encoding, channels), cv2.COLOR_BGR2GRAY)
    return cv2.cvtColor(np.ascontiguousarray(img), code)


def _load_layout(path: str) -> Any:
    return T.read_json(Path(path), missing=f"layout {path}: no such file")


def _given_poses(m: L.LogMessage) -> list[tuple[str, np.ndarray, int, float]]:
    """Part poses a log carries already: TFMessage (parts named by child frame), PoseArray
    (``<topic>/<index>``) or PoseStamped (the topic's last name)."""
    if m.typename.endswith("TFMessage"):
        return [(t.child_frame_id, transform_from_ros(t.transform), 0, math.nan) for t in m.message.transforms]
    if m.typename.endswith("PoseArray"):
        return [(f"{m.topic.rstrip('/').split('/')[-1]}/{i}", pose_from_ros(p), 0, math.nan)
                for i, p in enumerate(m.message.poses)]
    if m.typename.endswith("PoseStamped"):
        return [(m.topic.rstrip("/").split("/")[-1], pose_from_ros(m.message.pose), 0, math.nan)]
    raise LogFormatError(f"topic {m.topic} has type {m.typename}; expected tf2_msgs/TFMessage, "
                         "geometry_msgs/PoseArray or geometry_msgs/PoseStamped")


def _part_order(header: L.LogHeader, seen: dict[str, int]) -> list[str]:
    """Parts in the log's own order (its fiducial layout or recording metadata), then any others."""
    order: list[str] = []
    layout = header.json_attachment(L.ATTACHMENT_FIDUCIALS)
    if layout:
        order = [p["name"] for p in layout.get("parts", [])]
    return order + sorted(p for p in seen if p not in order)


def write_outputs(result: ExtractResult, out_dir: Path) -> None:
    T.write_table(out_dir / "observations.parquet", result.observations, T.OBSERVATIONS)
    T.write_table(out_dir / "actions.parquet", result.actions, result.actions.schema)
    T.write_json(out_dir / "summary.json", result.summary)

