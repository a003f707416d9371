"""Continuous babbling, as a real robot and camera record it: the arm never stops, a late camera.

The arm follows a smooth trajectory through random targets (a cubic Hermite curve through them, each
target passed at speed), commanded and measured at `ContinuousSettings.rate_hz`. The camera exposes
a frame every ``1 / fps`` s; the frame is the mean of two renders across its exposure (motion blur), with
lens distortion (plumb_bob, written in CameraInfo) and sensor noise, and it is stamped when it
arrives: its exposure's mid-time plus the camera's latency, as a driver stamping on arrival does.
The ground truth of a frame is stamped like the frame and is the pose at its exposure's mid-time.

Scenario steps count the targets the arm passes, as a stop-and-go log's count the targets it stops at:
an event of step ``k`` happens as the arm passes its ``k``-th target, between the two frames around
that moment, and its ground truth names that frame (the frame whose exposure follows it). A
blocked-joint scenario's blocks of 100 steps are so 100 targets of motion in either mode, not 100
frames (3.3 s at 30 fps, too little motion to learn a body from).
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.checks import check_fields
from pipeline.errors import ConfigError
from pipeline.io import contracts as C
from pipeline.io import logs as L

from .arms import ArmModel
from .babble import (
    ObserveMode,
    RecordSettings,
    RecordSummary,
    _compressed_image,
    _joint_state,
    _noisy,
    _tf_message,
    apply_event,
    camera_info,
    choose_command,
    finish_step,
    link_transforms,
    simulated_log,
    write_header,
)
from .scenarios import Scenario
from .sim import CameraModel, Simulation


@dataclass(frozen=True)
class ContinuousSettings:
    duration_s: float = 20.0
    fps: float = 30.0
    rate_hz: float = 200.0  # commands and measured joint states
    camera_latency_ms: float = 0.0  # exposure mid-time to the frame's stamp
    exposure_ms: float = 0.0  # 0: an instantaneous exposure (no blur)
    #: plumb_bob k1, k2, p1, p2, k3 applied to the rendered frames (and written in CameraInfo)
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    pixel_noise: float = 0.0  # sensor noise, sigma in grey levels (0-255)
    max_speed: float = 0.6  # rad/s (m/s): the fastest joint's mean speed between two targets
    start_s: float = 0.5  # the first exposure, after the commands have started

    def __post_init__(self) -> None:
        check_fields(self, "continuous recording setting")
        if not (0 < self.duration_s <= 3600):
            raise ConfigError(f"--duration-s must be in (0, 3600] seconds, got {self.duration_s}")
        if not (0 < self.fps <= 240):
            raise ConfigError(f"--fps must be in (0, 240], got {self.fps}")
        if not (self.fps < self.rate_hz <= 2000):
            raise ConfigError(f"the command rate must exceed --fps and be at most 2000 Hz, got {self.rate_hz}")
        if not (0 <= self.camera_latency_ms <= 1000):
            raise ConfigError(f"--camera-latency-ms must be in [0, 1000], got {self.camera_latency_ms}")
        if not (0 <= self.exposure_ms < 1000 / self.fps):
            raise ConfigError(f"--exposure-ms must be in [0, {1000 / self.fps:.1f}) at {self.fps:g} fps (shorter "
                              f"than a frame), got {self.exposure_ms}")
        if len(self.distortion) != 5 or not all(math.isfinite(d) and abs(d) < 10 for d in self.distortion):
            raise ConfigError(f"--distortion takes five finite plumb_bob coefficients k1,k2,p1,p2,k3, got "
                              f"{self.distortion}")
        if not (0 <= self.pixel_noise <= 64):
            raise ConfigError(f"--pixel-noise must be in [0, 64] grey levels, got {self.pixel_noise}")

    @property
    def frames(self) -> int:
        return max(1, int(math.floor((self.duration_s - self.start_s) * self.fps)) + 1) \
            if self.duration_s > self.start_s else 1


class Trajectory:
    """A C1 joint-space curve through `waypoints` ``(k, n)`` at `times` ``(k,)`` s: cubic Hermite
    segments with Catmull-Rom velocities (the ends at rest), clipped to the joint limits."""

    def __init__(self, times: np.ndarray, waypoints: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        self.times, self.points, self.lo, self.hi = times, waypoints, lo, hi
        v = np.zeros_like(waypoints)
        v[1:-1] = (waypoints[2:] - waypoints[:-2]) / (times[2:] - times[:-2])[:, None]
        self.velocities = v

    def __call__(self, t: float) -> np.ndarray:
        k = int(np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2))
        t0, t1 = self.times[k], self.times[k + 1]
        h = t1 - t0
        s = float(np.clip((t - t0) / h, 0.0, 1.0))
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        q = h00 * self.points[k] + h10 * h * self.velocities[k] + h01 * self.points[k + 1] \
            + h11 * h * self.velocities[k + 1]
        return np.clip(q, self.lo, self.hi)


def plan_trajectory(sim: Simulation, rng: np.random.Generator, settings: RecordSettings,
                    moving: ContinuousSettings) -> tuple[Trajectory, int]:
    """Random collision-free targets (`choose_command`, straight paths between them checked) from the
    arm's present configuration, timed by `max_speed`, until the recording's end; and the number of
    candidate targets rejected."""
    joints = sim.arm.commanded_joints
    lo = np.array([sim.limits[j][0] for j in joints])
    hi = np.array([sim.limits[j][1] for j in joints])
    start = sim.current()
    points, times = [np.array([start[j] for j in joints])], [0.0]
    rejected = 0
    end = moving.duration_s + 1.0
    while times[-1] < end:
        command, _, tries = choose_command(sim, rng, joints, settings.max_tries,
                                           start=dict(zip(joints, map(float, points[-1]))))
        rejected += tries - 1
        target = np.array([command[j] for j in joints])
        dt = max(float(np.max(np.abs(target - points[-1]))) / moving.max_speed, 0.4)
        points.append(target)
        times.append(times[-1] + dt)
    return Trajectory(np.array(times), np.array(points), lo, hi), rejected


def distortion_maps(cam: CameraModel, d: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray] | None:
    """`cv2.remap` maps that turn a pinhole render into the frame of a lens with plumb_bob
    coefficients `d`: for every pixel of the distorted frame, where it lies in the pinhole one."""
    if not any(d):
        return None
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float32), np.arange(cam.height, dtype=np.float32))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    K = cam.K
    und = cv2.undistortPoints(pts, K, np.array(d, dtype=np.float64), P=K).reshape(cam.height, cam.width, 2)
    return und[..., 0].astype(np.float32), und[..., 1].astype(np.float32)


def expose(sim: Simulation, q_at: Callable[[float], dict[str, float]], mid_s: float, moving: ContinuousSettings,
           maps: tuple[np.ndarray, np.ndarray] | None, rng: np.random.Generator) -> np.ndarray:
    """The ``(H, W, 3)`` uint8 frame exposed around `mid_s`: the mean of renders at the middles of the
    exposure's two halves (one render without an exposure), distorted, with sensor noise. Two renders
    (a render is most of a frame's cost) draw the smear of the few pixels a part travels in a few ms."""
    e = moving.exposure_ms * 1e-3
    offsets = [0.0] if e <= 0 else [-e / 4, e / 4]
    acc: np.ndarray | None = None
    for off in offsets:
        sim.place(q_at(mid_s + off))
        img = sim.render().astype(np.float32)
        acc = img if acc is None else acc + img
    assert acc is not None
    frame = acc / len(offsets)
    if maps is not None:
        frame = cv2.remap(frame, maps[0], maps[1], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if moving.pixel_noise > 0:
        frame = frame + rng.normal(0.0, moving.pixel_noise, frame.shape).astype(np.float32)
    sim.place(q_at(mid_s))
    return np.clip(np.rint(frame), 0, 255).astype(np.uint8)


def record_continuous(arm: ArmModel, scenario: Scenario, settings: RecordSettings, moving: ContinuousSettings,
                      out: Path, *, force: bool = False, progress: Callable[[int], None] | None = None) -> RecordSummary:
    """Record one continuous babbling log to `out` (see the module's docstring); `progress` counts frames."""
    render = settings.observe is ObserveMode.CAMERA
    with simulated_log(arm, out, render=render, force=force) as (sim, writer):
        return _record(sim, arm, scenario, settings, moving, writer, progress)


def _record(sim: Simulation, arm: ArmModel, scenario: Scenario, settings: RecordSettings, moving: ContinuousSettings,
            writer: L.LogWriter, progress: Callable[[int], None] | None) -> RecordSummary:
    rng_cmd = np.random.default_rng([settings.seed, 0])
    rng_obs = np.random.default_rng([settings.seed, 1])
    joints = arm.commanded_joints
    parts = [f.part for f in arm.fiducials]
    write_header(writer, sim, arm, scenario, settings, extra={
        "motion": "continuous", "duration_s": str(moving.duration_s), "fps": str(moving.fps),
        "rate_hz": str(moving.rate_hz), "camera_latency_ms": str(moving.camera_latency_ms),
        "exposure_ms": str(moving.exposure_ms), "distortion": json.dumps(list(moving.distortion)),
        "pixel_noise": str(moving.pixel_noise)}, distortion=moving.distortion)
    trajectory, rejected = plan_trajectory(sim, rng_cmd, settings, moving)
    dist = list(moving.distortion)
    maps = distortion_maps(sim.camera, moving.distortion) if render_of(settings) else None

    def commanded(t: float) -> dict[str, float]:
        return dict(zip(joints, map(float, trajectory(t))))

    n_frames = moving.frames
    exposures = [moving.start_s + i / moving.fps for i in range(n_frames)]
    latency = moving.camera_latency_ms * 1e-3
    tick = 1.0 / moving.rate_hz
    end = exposures[-1] + latency + tick
    blocked_angles: dict[str, float] = {}
    base_camera = sim.camera
    in_view = np.zeros(len(parts))
    observed = np.zeros(len(parts))
    events_out: list[dict[str, Any]] = []
    pending: list[tuple[float, int, dict[str, Any], list[np.ndarray], np.ndarray | None, list[dict[str, Any]]]] = []
    next_frame = 0
    n_ticks = int(math.floor(end / tick)) + 1

    def ns(t: float) -> int:
        return int(round(t * 1e9))

    def publish(item: tuple[float, int, dict[str, Any], list[np.ndarray], np.ndarray | None, list[dict[str, Any]]]
                ) -> None:
        stamp, step, _, truth, rgb, step_events = item
        t_ns = ns(stamp)
        writer.write(C.TOPIC_GROUND_TRUTH, C.TYPE_TF, _tf_message(t_ns, parts, truth), t_ns)
        info = camera_info(t_ns, sim.camera)
        info["d"] = dist
        writer.write(C.TOPIC_CAMERA_INFO, C.TYPE_CAMERA_INFO, info, t_ns)
        if rgb is not None:
            writer.write(C.TOPIC_IMAGE, C.TYPE_COMPRESSED_IMAGE,
                         _compressed_image(t_ns, rgb, settings.image_format, settings.jpeg_quality), t_ns)
        else:
            keep = rng_obs.random(len(parts)) >= settings.dropout
            noisy = [_noisy(m, rng_obs, settings.noise_mm / 1000.0, np.radians(settings.noise_deg)) for m in truth]
            observed[:] += keep
            writer.write(C.TOPIC_OBSERVED, C.TYPE_TF, _tf_message(
                t_ns, [p for p, k in zip(parts, keep) if k], [m for m, k in zip(noisy, keep) if k]), t_ns)
        finish_step(writer, settings, step, t_ns, step_events, events_out, progress)

    at_frame = events_by_frame(scenario, trajectory.times, exposures, moving)
    for i in range(n_ticks):
        t = i * tick
        while next_frame < n_frames and exposures[next_frame] <= t:
            mid = exposures[next_frame]
            step_events = []
            for ev in at_frame.get(next_frame, []):  # the arm passed the event's target since the frame before
                sim.place(commanded(mid - 0.5 / moving.fps))
                e = apply_event(sim, arm, ev, blocked_angles, base_camera)
                e["step"] = next_frame
                step_events.append(e)
            sim.place(commanded(mid))
            in_view += np.array(sim.visible_parts(sim.current()), dtype=float)
            truth = sim.cam_from_parts()
            writer.write(C.TOPIC_TF, C.TYPE_TF, link_transforms(sim, ns(mid), static=False), ns(mid))
            rgb = expose(sim, commanded, mid, moving, maps, rng_obs) if render_of(settings) else None
            pending.append((mid + latency, next_frame, {}, truth, rgb, step_events))
            next_frame += 1
        while pending and pending[0][0] <= t:
            publish(pending.pop(0))
        t_ns = ns(t)
        command = commanded(t)
        actual = sim.actual_targets(command)
        writer.write(C.TOPIC_COMMAND, C.TYPE_JOINT_STATE, _joint_state(t_ns, joints, [command[j] for j in joints]),
                     t_ns)
        writer.write(C.TOPIC_JOINT_STATE, C.TYPE_JOINT_STATE, _joint_state(t_ns, joints, [actual[j] for j in joints]),
                     t_ns)
    for item in pending:
        publish(item)
    sim.t_ns = ns(end)
    n = float(n_frames)
    return RecordSummary(
        path=writer.path, steps=n_frames, sim_seconds=end, in_view_rate={p: float(v / n) for p, v in zip(parts, in_view)},
        observed_rate=None if render_of(settings) else {p: float(v / n) for p, v in zip(parts, observed)},
        rejected_commands=rejected, events=events_out)


def events_by_frame(scenario: Scenario, target_times: np.ndarray, exposures: list[float],
                    moving: ContinuousSettings) -> dict[int, list[Any]]:
    """The scenario's events by the frame before which they happen: an event of step ``k`` as the arm
    passes target ``k`` (at ``target_times[k]`` s), so at the first frame exposed from then on. An
    event the recording does not reach is a `ConfigError` that says how long to record."""
    out: dict[int, list[Any]] = {}
    for ev in scenario.events:
        when = float(target_times[ev.step]) if ev.step < len(target_times) else math.inf
        frame = int(np.searchsorted(np.asarray(exposures), when, side="left"))
        if frame >= len(exposures):
            passed = int(np.searchsorted(target_times, exposures[-1], side="right")) - 1  # not the start
            per_target = float(np.mean(np.diff(target_times))) if len(target_times) > 1 else 1.0
            need = moving.start_s + (ev.step + 1) * per_target * 1.1
            raise ConfigError(f"scenario {scenario.name!r}: its event at step {ev.step} comes as the arm passes "
                              f"target {ev.step}, and --duration-s {moving.duration_s:g} passes {passed} targets; "
                              f"record for at least --duration-s {math.ceil(need)} (about {per_target:.1f} s a "
                              "target)")
        out.setdefault(frame, []).append(ev)
    return out


def render_of(settings: RecordSettings) -> bool:
    return settings.observe is ObserveMode.CAMERA
