"""`recorder record --motion continuous`: commands and joint states streaming, frames stamped late."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from recorder.arms import load_arm
from recorder.babble import ObserveMode, RecordSettings, RecordSummary
from recorder.continuous import (
    ContinuousSettings,
    Trajectory,
    distortion_maps,
    events_by_frame,
    record_continuous,
)
from recorder.scenarios import load_scenario
from recorder.sim import CameraModel


def _record(path: Path, scenario: str = "babble", **moving: object) -> RecordSummary:
    with tempfile.TemporaryDirectory() as tmp:
        arm = load_arm("sturm2", fiducials=None, workdir=Path(tmp))
        return record_continuous(arm, load_scenario(scenario, arm),
                                 RecordSettings(observe=ObserveMode.SYNTHETIC, noise_mm=1.0, noise_deg=0.5),
                                 ContinuousSettings(**moving), path)  # type: ignore[arg-type]


def _messages(path: Path, topic: str) -> list[tuple[int, object]]:
    return [(m.log_time_ns, m.message) for m in L.open_log(path).stream((topic,)) if isinstance(m, C.LogMessage)]


@pytest.mark.slow  # a 2 s recording (about 2 s)
def test_commands_stream_and_frames_are_stamped_after_their_exposure(tmp_path: Path) -> None:
    log = tmp_path / "moving.mcap"
    _record(log, duration_s=2.0, fps=30.0, camera_latency_ms=40.0)
    commands = _messages(log, C.TOPIC_COMMAND)
    times = np.array([t for t, _ in commands])
    assert np.all(np.diff(times) == 5_000_000)  # 200 Hz
    values = np.array([list(m.position) for _, m in commands])  # type: ignore[attr-defined]
    speed = np.abs(np.diff(values, axis=0)).max(axis=1) / 0.005
    assert np.mean(speed > 0.05) > 0.8  # it never stops
    frames = [t for t, _ in _messages(log, C.TOPIC_OBSERVED)]
    expected = [round((0.5 + i / 30 + 0.040) * 1e9) for i in range(len(frames))]
    assert len(frames) == 46 and frames == expected
    truth = [t for t, _ in _messages(log, C.TOPIC_GROUND_TRUTH)]
    assert truth == frames  # stamped like the frame


@pytest.mark.slow
def test_a_blocked_joint_stops_while_its_commands_go_on(tmp_path: Path) -> None:
    scenario = tmp_path / "block.yaml"
    scenario.write_text("events:\n  - {step: 2, fault: b, kind: block-joint, joint: elbow}\n")
    log = tmp_path / "blocked.mcap"
    summary = _record(log, str(scenario), duration_s=9.0)
    # step 2 counts targets: the fault comes as the arm passes its second target, not at frame 2
    (event,) = summary.events
    frame = int(event["step"])  # the ground truth names the frame after the moment (frames are what detect sees)
    assert frame > 12  # two targets are at least 0.8 s of motion (24 frames at 30 fps, less the first 0.5 s)
    after = 0.5 + frame / 30
    cmd = np.array([list(m.position) for t, m in _messages(log, C.TOPIC_COMMAND) if t > after * 1e9])  # type: ignore[attr-defined]
    state = np.array([list(m.position) for t, m in _messages(log, C.TOPIC_JOINT_STATE) if t > after * 1e9])  # type: ignore[attr-defined]
    assert np.ptp(state[:, 1]) == 0.0 and np.ptp(cmd[:, 1]) > 0.05
    np.testing.assert_array_equal(state[:, 0], cmd[:, 0])


def test_scenario_steps_count_targets_and_an_unreached_one_says_how_long_to_record() -> None:
    from recorder.scenarios import Action, Fault, FaultKind, Scenario, ScheduledEvent

    def block(step: int, name: str) -> ScheduledEvent:
        return ScheduledEvent(step, Action.FAULT, Fault(name, FaultKind.BLOCK_JOINT, joint="elbow"))

    scenario = Scenario("s", "", (block(0, "a"), block(2, "b")))
    targets = np.array([0.0, 1.2, 2.05, 3.0, 4.5])  # s: the arm passes target k at targets[k]
    exposures = [0.5 + i / 10 for i in range(30)]  # 10 fps from 0.5 s
    by_frame = events_by_frame(scenario, targets, exposures, ContinuousSettings(duration_s=3.5, fps=10))
    # step 0 before the first frame; step 2 (2.05 s) before the frame exposed at 2.1 s
    assert {f: [e.fault.fault_id for e in evs] for f, evs in by_frame.items()} == {0: ["a"], 16: ["b"]}
    late = Scenario("late", "", (block(4, "c"),))
    with pytest.raises(ConfigError, match=r"event at step 4 .* passes 3 targets; record for at least --duration-s 7"):
        events_by_frame(late, targets, exposures, ContinuousSettings(duration_s=3.5, fps=10))


def test_the_trajectory_passes_its_targets_smoothly() -> None:
    times = np.array([0.0, 1.0, 2.0, 3.0])
    points = np.array([[0.0], [1.0], [0.0], [1.0]])
    traj = Trajectory(times, points, np.array([-5.0]), np.array([5.0]))
    np.testing.assert_allclose([traj(t)[0] for t in times], points[:, 0])
    h = 1e-4
    for t in (1.0, 2.0):  # the velocity is continuous through a target
        assert abs((traj(t + h)[0] - traj(t)[0]) - (traj(t)[0] - traj(t - h)[0])) < 1e-5


def test_distortion_maps_move_pixels_as_opencv_projects_them() -> None:
    import cv2

    cam = CameraModel(64, 48, 50.0, 50.0, 32.0, 23.5, 0.1, 10.0, np.eye(4))
    d = (-0.2, 0.05, 0.0, 0.0, 0.0)
    maps = distortion_maps(cam, d)
    assert maps is not None and distortion_maps(cam, (0.0,) * 5) is None
    # a pinhole pixel (where the map points) projects through the lens to the distorted pixel
    u, v = 60, 40
    src = np.array([[maps[0][v, u], maps[1][v, u]]])
    ray = np.linalg.solve(cam.K, np.array([src[0, 0], src[0, 1], 1.0]))
    projected, _ = cv2.projectPoints(ray.reshape(1, 3), np.zeros(3), np.zeros(3), cam.K, np.array(d))
    np.testing.assert_allclose(projected.reshape(2), [u, v], atol=0.05)


def test_bad_settings_are_one_line() -> None:
    with pytest.raises(ConfigError, match=r"--exposure-ms must be in \[0, 33.3\)"):
        ContinuousSettings(exposure_ms=40.0)
    with pytest.raises(ConfigError, match="--duration-s"):
        ContinuousSettings(duration_s=0.0)
