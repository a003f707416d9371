"""Closed-loop control in simulation: the arm follows a trajectory with inverse kinematics on a
body schema the pipeline learned, optionally after babbling with online adaptation first.

The log has every topic of a babbling log (so `pipeline extract` and `pipeline detect` read it),
plus, at each following step, a JSON record on ``/control/waypoints`` (the waypoint, where the
schema predicted the part would go, whether IK converged) and the target as a PoseStamped on
``/control/target``. `pipeline control-error` scores a log from these against the ground truth.

Protocol of the paper's Table 2 (c): faults apply on the scenario's schedule, counted in this
log's steps; the robot first babbles ``adapt_steps`` steps while a `Monitor` adapts its schema
(and goes on babbling while the schema has no valid tree, up to ``max_adapt_steps``), then steers
to each waypoint from where it stands, still adapting (while a repair is under way it steers with
the last valid tree, and the waypoint record says so). With ``corrections`` > 0 it also looks at
where the part ended up and re-aims by the observed miss (visual servoing; beyond the paper).
"""
from __future__ import annotations

import csv
import json
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.control.following import frame_from_part
from pipeline.control.ik import IKParams, IKResult, solve_ik
from pipeline.errors import BodySchemaError, ConfigError, InputFileError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.files import work_directory
from pipeline.learn.schema import BodySchema
from pipeline.learn.structure import NoValidTreeError
from pipeline.monitor import Monitor
from pipeline.perception.markers import ImageDetector
from pipeline.transforms import CAMERA_FRAME

from .arms import ArmModel
from .babble import (
    ObserveMode,
    RecordSettings,
    apply_event,
    choose_command,
    simulated_log,
    write_header,
    write_step,
)
from .fiducials import layout
from .scenarios import Scenario
from .sim import Simulation

TOPIC_WAYPOINTS = C.TOPIC_WAYPOINTS
TOPIC_TARGET = C.TOPIC_TARGET
TRAJECTORY_FORMAT = "bodyschema-trajectory"


@dataclass(frozen=True)
class Trajectory:
    """Waypoints ``(n, 3)`` (m) for `part`, in `frame`."""

    points: np.ndarray
    part: str
    frame: str = CAMERA_FRAME
    source: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"format": TRAJECTORY_FORMAT, "part": self.part, "frame": self.frame,
                "waypoints": self.points.tolist(), "source": self.source}


def load_trajectory(path: Path, part: str | None = None) -> Trajectory:
    """A trajectory file: our JSON (``recorder trajectory``) or a CSV with columns x, y, z (m, in the
    camera frame; then `part` names the part to steer)."""
    if not path.is_file():
        raise InputFileError(f"{path}: no such trajectory file")
    if path.suffix.lower() == ".csv":
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        try:
            pts = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows])
        except (KeyError, TypeError, ValueError):
            raise InputFileError(f"{path}: a trajectory CSV needs numeric columns x, y, z (m) on every row") from None
        if part is None:
            raise ConfigError(f"{path}: a CSV trajectory does not say which part to steer; pass --part")
        traj = Trajectory(pts, part, source=str(path))
    else:
        try:
            doc = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise InputFileError(f"{path} is not JSON or CSV; expected a file written by `recorder trajectory`") from None
        if not isinstance(doc, dict) or doc.get("format") != TRAJECTORY_FORMAT:
            raise InputFileError(f"{path} is not a trajectory (no format {TRAJECTORY_FORMAT!r})")
        try:
            pts = np.array(doc["waypoints"], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise InputFileError(f"{path}: waypoints must be a list of [x, y, z] in metres") from None
        traj = Trajectory(pts, part or str(doc["part"]), str(doc.get("frame", CAMERA_FRAME)), str(path))
    if traj.points.ndim != 2 or traj.points.shape[1] != 3 or len(traj.points) == 0 or not np.isfinite(traj.points).all():
        raise InputFileError(f"{path}: waypoints must be a non-empty list of finite [x, y, z] in metres")
    return traj


def make_trajectory(arm: ArmModel, n: int, seed: int, *, anchors: int = 6, part: str | None = None) -> Trajectory:
    """`n` waypoints reachable by construction: the ground-truth forward kinematics of a path
    interpolated in joint space through `anchors` random collision-free configurations (with every
    marker in view), in the camera frame of the healthy arm."""
    if n < 2:
        raise ConfigError(f"a trajectory needs at least 2 waypoints, got {n}")
    if anchors < 2:
        raise ConfigError(f"a trajectory passes through at least 2 anchor configurations, got --anchors {anchors}")
    parts = [f.part for f in arm.fiducials]
    part = part or _end_effector(arm)
    if part not in parts:
        raise ConfigError(f"no part {part!r} on arm {arm.name} (parts: {', '.join(parts)})")
    rng = np.random.default_rng([seed, 7])
    joints = arm.commanded_joints
    with work_directory("recorder-") as tmp_dir:
        sim = Simulation(arm, tmp_dir, render=False)
        try:
            configs = [choose_command(sim, rng, joints, 300)[0] for _ in range(anchors)]
            q = np.array([[c[j] for j in joints] for c in configs])
            s = np.linspace(0.0, len(q) - 1.0, n)
            path = np.stack([np.interp(s, np.arange(len(q)), q[:, k]) for k in range(len(joints))], axis=1)
            k = parts.index(part)
            points = np.array([sim.healthy_cam_from_parts(dict(zip(joints, row)), sim.camera)[k][:3, 3]
                               for row in path])
        finally:
            sim.close()
    return Trajectory(points, part, source=f"recorder trajectory --arm {arm.name} --waypoints {n} --anchors {anchors} "
                                           f"--seed {seed} --part {part}")


def _end_effector(arm: ArmModel) -> str:
    from .babble import joints_to_root

    paths = joints_to_root(arm)
    return max(arm.fiducials, key=lambda f: len(paths[f.link])).part


@dataclass(frozen=True)
class FollowSettings:
    record: RecordSettings = field(default_factory=RecordSettings)  # observation mode, noise, seed, motion
    adapt_steps: int = 0  # babbling steps with online adaptation before following
    max_adapt_steps: int = 300  # give up when the schema is still not valid after this many
    corrections: int = 0  # visual re-aiming steps per waypoint
    ik: IKParams = field(default_factory=IKParams)

    def __post_init__(self) -> None:
        if self.adapt_steps < 0 or self.corrections < 0 or self.max_adapt_steps < self.adapt_steps:
            raise ConfigError("--adapt-steps and --corrections must be >= 0, and --max-adapt-steps >= --adapt-steps")


@dataclass
class FollowSummary:
    path: Path
    steps: int
    adapt_steps: int
    waypoints: int
    events: list[dict[str, Any]]
    errors_m: list[float]  # per waypoint: ground-truth distance of the part to the target, last attempt
    converged: int
    stale_steps: int = 0  # steps steered with the last valid tree because the current one had none


def follow(arm: ArmModel, scenario: Scenario, schema: BodySchema | Monitor, trajectory: Trajectory,
           settings: FollowSettings, out: Path, *, force: bool = False,
           progress: Callable[[int], None] | None = None) -> FollowSummary:
    """Record a following log to `out`. `schema`: a fixed `BodySchema` (the static model) or a
    `Monitor` that keeps adapting (it is updated in place). Adaptation needs a `Monitor`."""
    if settings.adapt_steps and not isinstance(schema, Monitor):
        raise ConfigError("babbling with adaptation needs a monitor (a --state directory or an adapting schema)")
    render = settings.record.observe is ObserveMode.CAMERA
    with simulated_log(arm, out, render=render, force=force) as (sim, writer):
        return _follow(sim, arm, scenario, schema, trajectory, settings, writer, progress)


def _follow(sim: Simulation, arm: ArmModel, scenario: Scenario, model: BodySchema | Monitor, traj: Trajectory,
            settings: FollowSettings, writer: L.LogWriter, progress: Callable[[int], None] | None) -> FollowSummary:
    rs = settings.record
    rng_cmd = np.random.default_rng([rs.seed, 0])
    rng_obs = np.random.default_rng([rs.seed, 1])
    joints = arm.commanded_joints
    parts = [f.part for f in arm.fiducials]
    if traj.part not in parts:
        raise ConfigError(f"the trajectory steers part {traj.part!r}, which arm {arm.name} does not have "
                          f"(parts: {', '.join(parts)})")
    schema_joints = model.joints
    if set(schema_joints) != set(joints):
        raise ConfigError(f"the schema's actions ({', '.join(schema_joints)}) are not arm {arm.name}'s joints "
                          f"({', '.join(joints)}): give the arm the schema was learned on")
    planned = settings.adapt_steps + len(traj.points) * (settings.corrections + 1)
    write_header(writer, sim, arm, scenario, replace(rs, steps=max(planned, 1)), extra={
        "kind": "follow", "control_part": traj.part, "control_frame": traj.frame, "waypoints": str(len(traj.points)),
        "adapt_steps": str(settings.adapt_steps), "corrections": str(settings.corrections),
        "schema": "adaptive" if isinstance(model, Monitor) else "static"})
    detector = ImageDetector(layout(arm.fiducials)) if rs.observe is ObserveMode.CAMERA else None
    blocked: dict[str, float] = {}
    base_camera = sim.camera
    events_out: list[dict[str, Any]] = []
    step = 0
    monitor = model if isinstance(model, Monitor) else None
    first = 0 if monitor is None or monitor.last_step is None else monitor.last_step + 1

    def take_step(command: dict[str, float]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Drive, log and observe one step: (what the robot saw, the ground truth), by part."""
        nonlocal step
        for ev in scenario.at(step):
            e = apply_event(sim, arm, ev, blocked, base_camera)
            e["step"] = step
            writer.write(C.TOPIC_EVENTS, C.TYPE_STRING, {"data": json.dumps(e, sort_keys=True)}, sim.t_ns)
            events_out.append(e)
        sim.drive(sim.actual_targets(command), teleport=rs.teleport)
        truth = sim.cam_from_parts()
        seen = write_step(writer, sim, rs, rng_obs, command, truth)
        obs = seen.cam_from_part
        if detector is not None and seen.rgb is not None:
            gray = cv2.cvtColor(seen.rgb, cv2.COLOR_RGB2GRAY)
            obs = {o.part: o.cam_from_part for o in detector.detect(gray, sim.camera.K)}
        if monitor is not None:
            monitor.update(first + step, command, obs)
        step += 1
        if step % rs.chunk_steps == 0:
            writer.flush()
        if progress is not None:
            progress(1)
        return obs, dict(zip(parts, truth))

    def current() -> BodySchema:
        return monitor.current_schema() if monitor is not None else model  # type: ignore[return-value]

    babbled = 0
    while babbled < settings.adapt_steps or (monitor is not None and not _usable(monitor)):
        if babbled >= settings.max_adapt_steps:
            raise NoValidTreeError(f"the body schema has no valid tree after {babbled} steps of babbling with adaptation "
                                   "(--max-adapt-steps); babble longer, or the arm changed beyond what the monitor "
                                   "can repair")
        take_step(choose_command(sim, rng_cmd, joints, rs.max_tries, start=None if rs.teleport else sim.current())[0])
        babbled += 1
    command = {j: float(v) for j, v in zip(joints, sim.joint_positions(joints))}
    errors: list[float] = []
    converged = 0
    stale = 0  # commanded steps steered with the last valid tree while the current one had none
    last_valid = current()
    for w, target in enumerate(traj.points):
        aim, start = target.copy(), command
        # the aim (and the command that reached it) with the smallest observed miss so far
        best_aim, best_start, best_miss = aim, start, np.inf
        best_vec, gain = np.zeros(3), 1.0  # the best attempt's miss, and the share of it the next re-aim adds
        best_result: IKResult | None = None  # the best attempt's IK answer
        for attempt in range(settings.corrections + 1):
            schema = current()
            fresh = schema.valid
            if fresh:
                last_valid = schema
            else:  # mid-repair while following: steer with the last valid tree, and say so
                schema = last_valid
                stale += 1
            result = solve_ik(schema, aim, part=traj.part, frame=traj.frame, start=start, params=settings.ik)
            if attempt == settings.corrections and not result.converged and best_result is not None:
                result, aim = best_result, best_aim  # the last attempt does not gamble on an aim out of reach:
                # IK's least-squares answer can be on another branch; the command whose miss was seen smallest
            command = result.actions
            obs, truth = take_step(command)
            t_ns = sim.t_ns
            record = {"waypoint": w, "attempt": attempt, "target": target.tolist(), "aim": aim.tolist(),
                      "frame": traj.frame, "part": traj.part, "step": step - 1, "schema_valid": fresh,
                      "predicted": result.pose[:3, 3].tolist(), "converged": result.converged,
                      "ik_error_m": result.error_t, "predicted_std_m": result.predicted_std_m,
                      "actions": result.actions}
            writer.write(TOPIC_WAYPOINTS, C.TYPE_STRING, {"data": json.dumps(record, sort_keys=True)}, t_ns)
            writer.write(TOPIC_TARGET, C.TYPE_POSE_STAMPED, _pose_stamped(t_ns, traj.frame, target), t_ns)
            seen_pose = frame_from_part(obs, traj.frame, traj.part)
            if attempt == settings.corrections:
                reached = frame_from_part(truth, traj.frame, traj.part)
                assert reached is not None  # the simulation knows every part
                errors.append(float(np.linalg.norm(reached[:3, 3] - target)))
                converged += int(result.converged)
            elif seen_pose is not None:
                miss = target - seen_pose[:3, 3]
                if float(np.linalg.norm(miss)) < best_miss:  # re-aim by the miss seen
                    best_aim, best_start, best_miss, best_vec, gain = aim, command, float(np.linalg.norm(miss)), miss, 1.0
                    best_result = result
                    aim, start = aim + miss, command
                else:  # the last re-aim made it worse (out of reach, or IK took another branch): go back
                    gain /= 2  # from the best attempt, by half the step
                    aim, start = best_aim + gain * best_vec, best_start
    writer.flush()
    return FollowSummary(path=writer.path, steps=step, adapt_steps=babbled, waypoints=len(traj.points),
                         events=events_out, errors_m=errors, converged=converged, stale_steps=stale)


def _usable(monitor: Monitor) -> bool:
    try:
        return monitor.current_schema().valid
    except BodySchemaError:
        return False


def _pose_stamped(t_ns: int, frame: str, point: np.ndarray) -> dict[str, Any]:
    return {"header": L.header(t_ns, frame), "pose": {"position": dict(zip("xyz", map(float, point))),
                                                      "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}
