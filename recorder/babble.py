"""Motor babbling: random joint targets, faults on schedule, one log message per topic per step."""
from __future__ import annotations

import enum
import json
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline import __version__
from pipeline.checks import check_fields
from pipeline.errors import BodySchemaError, ConfigError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.files import work_directory
from pipeline.transforms import CAMERA_FRAME, invert, matrix_from_rotvec, pose_from_matrix, transform_to_ros

from .arms import ArmModel, validate_camera
from .fiducials import layout
from .scenarios import Action, Fault, FaultKind, Scenario, ScheduledEvent
from .sim import CameraModel, Simulation, camera_bump

#: the paper's marker noise (44 mm, 15 degrees) read as the RMS of the 3D error; per axis it is /sqrt(3)
PAPER_NOISE_3D_MM = 44.0
PAPER_NOISE_3D_DEG = 15.0
PAPER_NOISE_MM_PER_AXIS = PAPER_NOISE_3D_MM / 3**0.5  # 25.4 mm: what --noise paper draws per axis
PAPER_NOISE_DEG_PER_AXIS = PAPER_NOISE_3D_DEG / 3**0.5  # 8.66 deg


class ObserveMode(str, enum.Enum):
    CAMERA = "camera"  # render frames; extraction detects the markers
    SYNTHETIC = "synthetic"  # ground truth plus noise and dropout, no rendering (fast mode)


@dataclass(frozen=True)
class RecordSettings:
    steps: int = 400
    seed: int = 0
    observe: ObserveMode = ObserveMode.CAMERA
    noise_mm: float = 0.0  # synthetic mode: translation noise, sigma per axis
    noise_deg: float = 0.0  # synthetic mode: rotation noise, sigma per axis (rotation vector)
    dropout: float = 0.0  # synthetic mode: probability that a part is missing at a step
    image_format: str = "png"
    jpeg_quality: int = 90
    max_tries: int = 300  # candidate commands per step before taking the best one seen
    chunk_steps: int = 10  # steps per MCAP chunk (what survives a crash)
    teleport: bool = False  # place joints at their targets, then settle (no simulated path)

    def __post_init__(self) -> None:
        check_fields(self, "record setting")
        if self.steps < 1:
            raise ConfigError(f"--steps must be at least 1, got {self.steps}")
        if self.seed < 0:
            raise ConfigError(f"--seed must be a non-negative integer, got {self.seed}")
        if not (0 <= self.noise_mm < 1e4 and 0 <= self.noise_deg < 1e4):
            raise ConfigError(f"--noise-mm and --noise-deg must be finite and non-negative, got "
                              f"{self.noise_mm} and {self.noise_deg}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"--dropout must be a fraction in [0, 1), got {self.dropout}")
        if self.image_format not in ("png", "jpeg"):
            raise ConfigError(f"--image-format must be png or jpeg, got {self.image_format!r}")


@dataclass
class RecordSummary:
    path: Path
    steps: int
    sim_seconds: float
    in_view_rate: dict[str, float]  # parts whose markers could be seen (geometry, before occlusion)
    observed_rate: dict[str, float] | None  # synthetic mode: after dropout
    rejected_commands: int
    unjammed: int = 0  # driven steps that got caught on the way and were placed at their targets
    events: list[dict[str, Any]] = field(default_factory=list)


def record(arm: ArmModel, scenario: Scenario, settings: RecordSettings, out: Path, *, force: bool = False,
           progress: Callable[[int], None] | None = None) -> RecordSummary:
    """Record one babbling log to `out` (written in place, chunk by chunk)."""
    with simulated_log(arm, out, render=settings.observe is ObserveMode.CAMERA, force=force) as (sim, writer):
        return _record(sim, arm, scenario, settings, writer, progress)


@contextmanager
def simulated_log(arm: ArmModel, out: Path, *, render: bool, force: bool) -> Iterator[tuple[Simulation, L.LogWriter]]:
    """A simulation of `arm` and a log writer to `out`; on an error the half-written log is removed."""
    validate_camera(arm.camera, f"arm {arm.name}")
    with work_directory("recorder-") as tmp_dir:
        sim = Simulation(arm, tmp_dir, render=render)
        try:
            writer = L.LogWriter(out, force=force)
            try:
                yield sim, writer
            except Exception:
                # an error is not a crash: leave no log that looks complete but is not
                try:
                    writer.close()
                except BodySchemaError:  # closing a log whose disk is full fails the same way
                    pass
                out.unlink(missing_ok=True)
                raise
            finally:
                writer.close()
        finally:
            sim.close()


def _record(sim: Simulation, arm: ArmModel, scenario: Scenario, settings: RecordSettings, writer: L.LogWriter,
            progress: Callable[[int], None] | None) -> RecordSummary:
    rng_cmd = np.random.default_rng([settings.seed, 0])
    rng_obs = np.random.default_rng([settings.seed, 1])
    joints = arm.commanded_joints
    parts = [f.part for f in arm.fiducials]
    write_header(writer, sim, arm, scenario, settings)

    blocked_angles: dict[str, float] = {}  # fault id -> angle it blocks at (kept for repeats)
    base_camera = sim.camera
    in_view = np.zeros(len(parts))
    observed = np.zeros(len(parts))
    rejected = 0
    events_out: list[dict[str, Any]] = []
    for step in range(settings.steps):
        step_events = [apply_event(sim, arm, ev, blocked_angles, base_camera) for ev in scenario.at(step)]
        for e in step_events:
            e["step"] = step
        command, visible, tries = choose_command(sim, rng_cmd, joints, settings.max_tries,
                                                 start=None if settings.teleport else sim.current())
        rejected += tries - 1
        sim.drive(sim.actual_targets(command), teleport=settings.teleport)
        t_ns = sim.t_ns
        in_view += np.array(visible, dtype=float)
        cam_from_parts = sim.cam_from_parts()

        seen = write_step(writer, sim, settings, rng_obs, command, cam_from_parts)
        if seen.keep is not None:
            observed += seen.keep
        finish_step(writer, settings, step, t_ns, step_events, events_out, progress)
    n = float(settings.steps)
    return RecordSummary(
        path=writer.path, steps=settings.steps, sim_seconds=sim.t_ns / 1e9,
        in_view_rate={p: float(v / n) for p, v in zip(parts, in_view)},
        observed_rate=None if settings.observe is ObserveMode.CAMERA else {p: float(v / n) for p, v in zip(parts, observed)},
        rejected_commands=rejected, events=events_out, unjammed=sim.unjammed)


@dataclass(frozen=True)
class StepObservation:
    """What one step gave the robot's eye: the rendered RGB frame (camera mode) or the noisy poses
    of the parts kept (synthetic mode; ``keep`` says which)."""

    rgb: np.ndarray | None
    cam_from_part: dict[str, np.ndarray]
    keep: np.ndarray | None


def finish_step(writer: L.LogWriter, settings: RecordSettings, step: int, t_ns: int,
                step_events: list[dict[str, Any]], events_out: list[dict[str, Any]],
                progress: Callable[[int], None] | None) -> None:
    """The end of one recorded step: its scenario events on the events topic (kept in
    ``events_out``), a flush every ``chunk_steps`` steps, and one tick of progress."""
    for e in step_events:
        writer.write(C.TOPIC_EVENTS, C.TYPE_STRING, {"data": json.dumps(e, sort_keys=True)}, t_ns)
        events_out.append(e)
    if (step + 1) % settings.chunk_steps == 0:
        writer.flush()
    if progress is not None:
        progress(1)


def write_step(writer: L.LogWriter, sim: Simulation, settings: RecordSettings, rng_obs: np.random.Generator,
               command: dict[str, float], cam_from_parts: list[np.ndarray]) -> StepObservation:
    """Write one step's messages at the simulation's current time: command, joint state, ground
    truth, camera info, and the frame (camera mode) or the noisy observed poses (synthetic mode)."""
    t_ns = sim.t_ns
    joints = sim.arm.commanded_joints
    parts = [f.part for f in sim.arm.fiducials]
    writer.write(C.TOPIC_COMMAND, C.TYPE_JOINT_STATE, _joint_state(t_ns, joints, [command[j] for j in joints]), t_ns)
    writer.write(C.TOPIC_JOINT_STATE, C.TYPE_JOINT_STATE,
                 _joint_state(t_ns, joints, sim.joint_positions(joints).tolist()), t_ns)
    writer.write(C.TOPIC_GROUND_TRUTH, C.TYPE_TF, _tf_message(t_ns, parts, cam_from_parts), t_ns)
    writer.write(C.TOPIC_CAMERA_INFO, C.TYPE_CAMERA_INFO, camera_info(t_ns, sim.camera), t_ns)
    writer.write(C.TOPIC_TF, C.TYPE_TF, link_transforms(sim, t_ns, static=False), t_ns)
    if settings.observe is ObserveMode.CAMERA:
        rgb = sim.render()
        writer.write(C.TOPIC_IMAGE, C.TYPE_COMPRESSED_IMAGE,
                     _compressed_image(t_ns, rgb, settings.image_format, settings.jpeg_quality), t_ns)
        return StepObservation(rgb, {}, None)
    keep = rng_obs.random(len(parts)) >= settings.dropout
    noisy = [_noisy(m, rng_obs, settings.noise_mm / 1000.0, np.radians(settings.noise_deg)) for m in cam_from_parts]
    names = [p for p, k in zip(parts, keep) if k]
    kept = [m for m, k in zip(noisy, keep) if k]
    writer.write(C.TOPIC_OBSERVED, C.TYPE_TF, _tf_message(t_ns, names, kept), t_ns)
    return StepObservation(None, dict(zip(names, kept)), keep)


def choose_command(sim: Simulation, rng: np.random.Generator, joints: tuple[str, ...], max_tries: int,
                   start: dict[str, float] | None = None) -> tuple[dict[str, float], list[bool], int]:
    """Random targets within limits; reject self-collisions and configurations hiding markers, and
    (given the `start` configuration, for driven motion) targets whose path from there collides.

    After `max_tries` candidates the collision-free one showing the most parts is taken.
    """
    lo = np.array([sim.limits[j][0] for j in joints])
    hi = np.array([sim.limits[j][1] for j in joints])
    best: tuple[int, dict[str, float], list[bool]] | None = None
    tries = 0
    while True:
        tries += 1
        values = rng.uniform(lo, hi)
        command = {j: float(v) for j, v in zip(joints, values)}
        actual = sim.actual_targets(command)
        if sim.collides(actual) or (start is not None and sim.path_collides(start, actual)):
            if tries > 20 * max_tries and best is None:
                raise ConfigError(f"arm {sim.arm.name}: no collision-free configuration found in {tries} tries; "
                                  "check the joint limits and link geometry")
            continue
        visible = sim.visible_parts(actual)
        if all(visible):
            return command, visible, tries
        if best is None or sum(visible) > best[0]:
            best = (sum(visible), command, visible)
        if tries >= max_tries:
            return best[1], best[2], tries


def apply_event(sim: Simulation, arm: ArmModel, ev: ScheduledEvent, blocked_angles: dict[str, float],
                 base_camera: CameraModel) -> dict[str, Any]:
    """Make a scheduled fault (or its repair) happen in the simulation; returns its JSON record."""
    out = ev.fault.describe()
    out["action"] = ev.action.value
    out["repeat"] = ev.repeat
    on = ev.action is Action.FAULT
    if ev.fault.kind is FaultKind.BLOCK_JOINT:
        out.update(_block_joint(sim, ev.fault, on, blocked_angles))
    elif ev.fault.kind is FaultKind.DEFORM_LINK:
        out.update(_deform_link(sim, arm, ev.fault, on))
    else:
        out.update(_move_camera(sim, ev.fault, on, base_camera))
    return out


def _block_joint(sim: Simulation, fault: Fault, on: bool, blocked_angles: dict[str, float]) -> dict[str, Any]:
    """Seize the joint at its angle (the same angle when the same fault comes again), or free it."""
    assert fault.joint is not None
    if not on:
        sim.blocked.pop(fault.joint, None)
        return {}
    if fault.fault_id not in blocked_angles:
        blocked_angles[fault.fault_id] = (np.radians(fault.angle_deg) if fault.angle_deg is not None
                                          else float(sim.joint_positions((fault.joint,))[0]))
    sim.blocked[fault.joint] = blocked_angles[fault.fault_id]
    return {"angle_rad": blocked_angles[fault.fault_id]}


def _deform_link(sim: Simulation, arm: ArmModel, fault: Fault, on: bool) -> dict[str, Any]:
    """Bend or stretch a link by its hidden joints (built-in arms), or re-attach the fiducials on it
    (a URDF arm: a displaced tool or marker); undone when `on` is False."""
    assert fault.link is not None
    bend = np.radians(fault.bend_deg) if on else 0.0
    stretch = fault.stretch_m if on else 0.0
    if fault.link in arm.bend_joints:
        sim.set_hidden({arm.bend_joints[fault.link]: bend, arm.stretch_joints[fault.link]: stretch}, snap=True)
        return {"mechanism": "hidden-joints"}
    for fid in (f for f in arm.fiducials if f.link == fault.link):
        if on:
            sim.fiducial_offsets[fid.part] = matrix_from_rotvec(np.array([bend, 0.0, 0.0]), (0.0, 0.0, stretch)) \
                @ fid.link_from_part
        else:
            sim.fiducial_offsets.pop(fid.part, None)
    return {"mechanism": "fiducials-reattached"}


def _move_camera(sim: Simulation, fault: Fault, on: bool, base_camera: CameraModel) -> dict[str, Any]:
    sim.camera = base_camera.moved(camera_bump(fault.translation_m, fault.rotation_deg)) if on else base_camera
    t, q = pose_from_matrix(sim.camera.world_from_cam)
    return {"world_from_camera": {"t": t.tolist(), "q": q.tolist()}}


def _noisy(m: np.ndarray, rng: np.random.Generator, sigma_t: float, sigma_r: float) -> np.ndarray:
    if sigma_t == 0 and sigma_r == 0:
        return m
    noise = matrix_from_rotvec(rng.normal(0.0, sigma_r, 3) if sigma_r > 0 else np.zeros(3))
    out = m.copy()
    out[:3, :3] = noise[:3, :3] @ m[:3, :3]
    out[:3, 3] = m[:3, 3] + (rng.normal(0.0, sigma_t, 3) if sigma_t > 0 else 0.0)
    return out


# --- messages ---------------------------------------------------------------------------------
def _joint_state(t_ns: int, names: tuple[str, ...], positions: list[float]) -> dict[str, Any]:
    return {"header": L.header(t_ns), "name": list(names), "position": [float(p) for p in positions],
            "velocity": [], "effort": []}


def _tf_message(t_ns: int, names: list[str], cam_from_parts: list[np.ndarray]) -> dict[str, Any]:
    return {"transforms": [{"header": L.header(t_ns, CAMERA_FRAME), "child_frame_id": n,
                            "transform": transform_to_ros(m)} for n, m in zip(names, cam_from_parts)]}


def camera_info(t_ns: int, cam: CameraModel) -> dict[str, Any]:
    k = cam.K
    p = np.zeros((3, 4))
    p[:, :3] = k
    return {"header": L.header(t_ns, CAMERA_FRAME), "height": cam.height, "width": cam.width,
            "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": k.flatten().tolist(),
            "r": np.eye(3).flatten().tolist(), "p": p.flatten().tolist(), "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}


def _compressed_image(t_ns: int, rgb: np.ndarray, fmt: str, quality: int) -> dict[str, Any]:
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if fmt == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return {"header": L.header(t_ns, CAMERA_FRAME), "format": fmt, "data": buf.tobytes()}


def link_transforms(sim: Simulation, t_ns: int, *, static: bool) -> dict[str, Any]:
    """``tf2_msgs/TFMessage`` of the arm's URDF joints, parent link -> child link, from the simulated
    link frames (the URDF's kinematics at the measured joint states): with `static` the fixed joints
    and ``world`` -> the root link, else the moving joints and ``world`` -> ``camera_optical`` (the
    camera moves when a scenario bumps it)."""
    world_from = sim.world_from_links()
    names = sim.link_names()

    def tf(parent: str, child: str, parent_from_child: np.ndarray) -> dict[str, Any]:
        return {"header": L.header(t_ns, parent), "child_frame_id": child,
                "transform": transform_to_ros(parent_from_child)}

    if static:
        out = [tf(C.WORLD_FRAME, names[-1], world_from[-1])]
    else:
        out = [tf(C.WORLD_FRAME, CAMERA_FRAME, sim.camera.world_from_cam)]
    for j in sim.joint_tree:
        if j.fixed == static:
            out.append(tf(names[j.parent], names[j.child], invert(world_from[j.parent]) @ world_from[j.child]))
    return {"transforms": out}


# --- header: metadata and attachments --------------------------------------------------------
def write_header(writer: L.LogWriter, sim: Simulation, arm: ArmModel, scenario: Scenario,
                  settings: RecordSettings, extra: dict[str, str] | None = None,
                  distortion: tuple[float, ...] = (0.0,) * 5) -> None:
    parts = [f.part for f in arm.fiducials]
    noise = {"mode": settings.observe.value, "translation_sigma_mm_per_axis": settings.noise_mm,
             "rotation_sigma_deg_per_axis": settings.noise_deg, "dropout": settings.dropout}
    writer.add_metadata(C.METADATA_RECORDING, {
        "arm": arm.name, "arm_source": arm.source_kind, "scenario": scenario.name, "seed": str(settings.seed),
        "steps": str(settings.steps), "observe": settings.observe.value,
        "noise_mm": str(settings.noise_mm), "noise_deg": str(settings.noise_deg), "dropout": str(settings.dropout),
        "image_format": settings.image_format if settings.observe is ObserveMode.CAMERA else "",
        "supersample": str(arm.camera.supersample) if settings.observe is ObserveMode.CAMERA else "",
        "commanded_joints": json.dumps(list(arm.commanded_joints)), "parts": json.dumps(parts),
        "recorder_version": __version__, "time_source": "simulation",
        "motion": "teleport" if settings.teleport else "drive", **(extra or {}),
    })
    cam = sim.camera
    writer.add_attachment(C.ATTACHMENT_FIDUCIALS, json.dumps(layout(arm.fiducials), indent=1).encode(), "application/json")
    writer.add_attachment(C.ATTACHMENT_CAMERA, json.dumps({
        "frame_id": CAMERA_FRAME, "width": cam.width, "height": cam.height, "k": cam.K.flatten().tolist(),
        "distortion_model": "plumb_bob", "d": [float(v) for v in distortion]}, indent=1).encode(),
        "application/json")
    writer.add_attachment(C.ATTACHMENT_URDF, arm.urdf_text.encode(), "application/xml")
    writer.add_attachment(C.ATTACHMENT_ARM_SPEC, arm.source_text.encode(), "application/yaml")
    writer.add_attachment(C.ATTACHMENT_SCENARIO, scenario.source_text.encode(), "application/yaml")
    t, q = pose_from_matrix(cam.world_from_cam)
    paths = joints_to_root(arm)
    writer.add_attachment(C.ATTACHMENT_GROUND_TRUTH, json.dumps({
        "commanded_joints": list(arm.commanded_joints),
        "hidden_joints": sim.hidden_joints,
        "parts": {f.part: {"link": f.link, "joints_to_root": paths[f.link],
                           "link_from_part": dict(zip("tq", (v.tolist() for v in pose_from_matrix(f.link_from_part))))}
                  for f in arm.fiducials},
        "world_from_camera": {"t": t.tolist(), "q": q.tolist()},
        "noise": noise,
        "schedule": [{"step": e.step, "action": e.action.value, "repeat": e.repeat, **e.fault.describe()}
                     for e in scenario.events],
    }, indent=1).encode(), "application/json")
    writer.flush()
    # for viewers: Foxglove's 3D panel draws the URDF from /robot_description on the /tf tree (in the
    # first chunk of steps: a chunk of their own would be a few kB of a log's layout for nothing)
    writer.write(C.TOPIC_ROBOT_DESCRIPTION, C.TYPE_STRING, {"data": arm.urdf_text}, sim.t_ns)
    writer.write(C.TOPIC_TF_STATIC, C.TYPE_TF, link_transforms(sim, sim.t_ns, static=True), sim.t_ns)


def joints_to_root(arm: ArmModel) -> dict[str, list[str]]:
    """For every URDF link: the commanded joints on its path from the root link, root first."""
    root = ET.fromstring(arm.urdf_text)
    parent_of: dict[str, tuple[str, str]] = {}
    links = {el.get("name", "") for el in root.findall("link")}
    for j in root.findall("joint"):
        child = j.find("child")
        parent = j.find("parent")
        if child is not None and parent is not None:
            parent_of[child.get("link", "")] = (parent.get("link", ""), j.get("name", ""))
    out: dict[str, list[str]] = {}
    for link in links:
        path: list[str] = []
        node = link
        while node in parent_of:
            node, joint = parent_of[node]
            if joint in arm.commanded_joints:
                path.append(joint)
        out[link] = path[::-1]
    return out
