"""Every built-in fault must be detectable: it changes the relative pose of some pair of
neighbouring parts by at least twice the default validity thresholds (150 mm, 45 deg) on average,
measured as the normalised change |dt|/150 mm + |dr|/45 deg against the healthy arm."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.transforms import CAMERA_FRAME, invert, poses_from_tf, rotation_angle
from recorder.babble import joints_to_root
from recorder.sim import Simulation
from tests.helpers import load, record_log

THETA_T, THETA_R = 0.150, np.radians(45.0)
CASES = [(s, a) for s in ("blocked-joint", "deformed-limb", "bent-middle-limb", "camera-moved")
         for a in ("sturm2", "sturm4", "sturm6", "sturm7") if (s, a) != ("bent-middle-limb", "sturm2")]

pytestmark = pytest.mark.slow  # 15 recordings of every built-in fault


def _fault_window(scenario: str) -> tuple[int, int]:
    return (200, 230) if scenario == "camera-moved" else (100, 130)


@pytest.mark.parametrize(("scenario", "arm_name"), CASES)
def test_builtin_fault_is_detectable(tmp_path: Path, arm_workdir: Path, scenario: str, arm_name: str) -> None:
    start, stop = _fault_window(scenario)
    log = tmp_path / "f.mcap"
    record_log(log, arm=arm_name, scenario=scenario, steps=stop, teleport=True)
    arm = load(arm_name, arm_workdir)
    joints = arm.commanded_joints
    parts = [f.part for f in arm.fiducials]
    paths = joints_to_root(arm)
    part_paths = {f.part: paths[f.link] for f in arm.fiducials}
    part_paths[CAMERA_FRAME] = []
    names = [CAMERA_FRAME, *parts]
    pairs = [(a, b) for a in names for b in names if a != b
             and part_paths[b][: len(part_paths[a])] == part_paths[a] and len(part_paths[b]) - len(part_paths[a]) <= 2
             and (a < b or part_paths[a] != part_paths[b])]

    commands, truths = [], []
    for m in L.LogReader(log).messages([C.TOPIC_COMMAND, C.TOPIC_GROUND_TRUTH]):
        if m.topic == C.TOPIC_COMMAND:
            commands.append(dict(zip(m.message.name, m.message.position)))
        else:
            truths.append(poses_from_tf(m.message))
    sim = Simulation(arm, arm_workdir, render=False)
    try:
        change = {p: [] for p in pairs}
        for step in range(start, stop):
            healthy = dict(zip(parts, sim.healthy_cam_from_parts({j: commands[step][j] for j in joints}, sim.camera)))
            healthy[CAMERA_FRAME] = np.eye(4)
            truth = dict(truths[step])
            truth[CAMERA_FRAME] = np.eye(4)
            for a, b in pairs:
                d = invert(invert(healthy[a]) @ healthy[b]) @ (invert(truth[a]) @ truth[b])
                change[(a, b)].append(np.linalg.norm(d[:3, 3]) / THETA_T + rotation_angle(d[:3, :3]) / THETA_R)
        before = {p: [] for p in pairs}
        for step in range(start - 20, start):  # and the healthy arm matches its reference
            healthy = dict(zip(parts, sim.healthy_cam_from_parts({j: commands[step][j] for j in joints}, sim.camera)))
            a, b = pairs[0]
            if a != CAMERA_FRAME:
                d = invert(invert(healthy[a]) @ healthy[b]) @ (invert(truths[step][a]) @ truths[step][b])
                before[(a, b)].append(np.linalg.norm(d[:3, 3]))
    finally:
        sim.close()
    mean_change = {p: float(np.mean(v)) for p, v in change.items()}
    worst_pair = max(mean_change, key=mean_change.__getitem__)
    assert mean_change[worst_pair] >= 2.0, f"{scenario} on {arm_name}: largest mean change {mean_change[worst_pair]:.2f} x thresholds ({worst_pair})"
    for v in before.values():
        assert not v or max(v) < 0.01  # before the fault the truth is the healthy arm (within sag)
