from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap_ros2.reader import read_ros2_messages
from rosbags.highlevel import AnyReader

from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.transforms import invert, poses_from_tf, rotation_angle
from recorder.cli import cli
from tests.helpers import record_log

TOPICS_SYNTHETIC = {C.TOPIC_COMMAND, C.TOPIC_JOINT_STATE, C.TOPIC_GROUND_TRUTH, C.TOPIC_CAMERA_INFO, C.TOPIC_OBSERVED,
                    C.TOPIC_TF}
#: written once, before the first step, for viewers
TOPICS_ONCE = {C.TOPIC_TF_STATIC, C.TOPIC_ROBOT_DESCRIPTION}


@pytest.fixture(scope="module")
def fast_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("logs") / "fast.mcap"
    record_log(path, arm="sturm6", steps=25, seed=3, noise_mm=10.0, noise_deg=2.0, dropout=0.2)
    return path


@pytest.mark.slow
def test_log_reads_with_mcap_ros2(fast_log: Path) -> None:
    counts: dict[str, int] = {}
    stamps: dict[int, set[str]] = {}
    for m in read_ros2_messages(str(fast_log)):
        if m.channel.topic in TOPICS_ONCE:
            assert m.channel.topic not in counts and m.log_time_ns == 0
            counts[m.channel.topic] = 1
            continue
        counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
        stamps.setdefault(m.log_time_ns, set()).add(m.channel.topic)
        if hasattr(m.ros_msg, "header"):
            assert L.ns_from_stamp(m.ros_msg.header.stamp) == m.log_time_ns
    assert set(counts) == TOPICS_SYNTHETIC | TOPICS_ONCE
    assert all(n == 25 for t, n in counts.items() if t not in TOPICS_ONCE)
    # one timestamp per step, shared by every topic of that step
    assert len(stamps) == 25 and all(topics == TOPICS_SYNTHETIC for topics in stamps.values())


def test_log_reads_with_rosbags_anyreader(fast_log: Path) -> None:
    with AnyReader([fast_log]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types[C.TOPIC_COMMAND] == C.TYPE_JOINT_STATE
        assert types[C.TOPIC_OBSERVED] == C.TYPE_TF
        n = 0
        for conn, _t, raw in reader.messages(connections=[c for c in reader.connections if c.topic == C.TOPIC_COMMAND]):
            msg = reader.deserialize(raw, conn.msgtype)
            assert list(msg.name) == ["shoulder_yaw", "shoulder_pitch", "elbow_pitch", "wrist_roll", "wrist_pitch",
                                      "tool_roll"]
            n += 1
        assert n == 25


def test_log_is_self_describing(fast_log: Path) -> None:
    header = L.LogReader(fast_log).header()
    rec = header.recording()
    assert rec["arm"] == "sturm6" and rec["seed"] == "3" and rec["observe"] == "synthetic"
    assert set(C.GROUND_TRUTH_ATTACHMENTS) | {C.ATTACHMENT_FIDUCIALS, C.ATTACHMENT_CAMERA} <= set(header.attachments)
    gt = header.json_attachment(C.ATTACHMENT_GROUND_TRUTH)
    assert gt["parts"]["tool"]["joints_to_root"] == list(json.loads(rec["commanded_joints"]))
    assert gt["parts"]["base"]["joints_to_root"] == []
    layout = header.json_attachment(C.ATTACHMENT_FIDUCIALS)
    assert "link" not in json.dumps(layout)  # perception needs no knowledge of links


def test_noise_and_dropout_as_asked(fast_log: Path) -> None:
    truth: dict[int, dict[str, np.ndarray]] = {}
    observed: dict[int, dict[str, np.ndarray]] = {}
    for m in L.LogReader(fast_log).messages([C.TOPIC_GROUND_TRUTH, C.TOPIC_OBSERVED]):
        table = truth if m.topic == C.TOPIC_GROUND_TRUTH else observed
        table[m.log_time_ns] = poses_from_tf(m.message)
    dt, dr, seen, total = [], [], 0, 0
    for t_ns, parts in truth.items():
        total += len(parts)
        for name, obs in observed[t_ns].items():
            seen += 1
            dt.append(obs[:3, 3] - parts[name][:3, 3])
            dr.append(rotation_angle(obs[:3, :3] @ parts[name][:3, :3].T))
    assert 0.65 < seen / total < 0.92  # dropout 0.2
    sigma = np.std(np.array(dt), axis=0)
    assert np.all((sigma > 0.006) & (sigma < 0.014))  # 10 mm per axis
    assert 1.5 < np.degrees(np.sqrt(np.mean(np.square(dr)) / 3)) < 2.6  # 2 deg per axis


def test_same_seed_same_log(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    record_log(a, arm="sturm2", steps=8, seed=1, noise_mm=5.0)
    record_log(b, arm="sturm2", steps=8, seed=1, noise_mm=5.0)
    record_log(c, arm="sturm2", steps=8, seed=2, noise_mm=5.0)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


def _series(path: Path, topic: str) -> np.ndarray:
    return np.array([list(m.message.position) for m in L.LogReader(path).messages([topic])])


@pytest.mark.slow
def test_blocked_joint_stops_moving(tmp_path: Path) -> None:
    path = tmp_path / "blocked.mcap"
    record_log(path, arm="sturm4", scenario="blocked-joint", steps=125, teleport=True)
    cmd, measured = _series(path, C.TOPIC_COMMAND), _series(path, C.TOPIC_JOINT_STATE)
    j = -1  # the end-effector joint is blocked at step 100
    assert np.max(np.abs(cmd[:100, j] - measured[:100, j])) < 0.05  # healthy: it follows its command
    assert np.std(cmd[100:, j]) > 0.3  # the robot keeps commanding it ...
    assert np.ptp(measured[100:, j]) < 5e-3  # ... but it does not move (0.3 deg of sag under load)
    assert abs(measured[100, j] - measured[99, j]) < 0.05  # blocked where it was
    events = [json.loads(m.message.data) for m in L.LogReader(path).messages([C.TOPIC_EVENTS])]
    assert [(e["step"], e["kind"], e["action"]) for e in events] == [(100, "block-joint", "fault")]


@pytest.mark.slow
def test_deformation_moves_the_parts_beyond_it(tmp_path: Path) -> None:
    path = tmp_path / "bent.mcap"
    record_log(path, arm="sturm4", scenario="bent-middle-limb", steps=110, teleport=True)
    rel = []
    for m in L.LogReader(path).messages([C.TOPIC_GROUND_TRUTH]):
        poses = poses_from_tf(m.message)
        rel.append((invert(poses["forearm"]) @ poses["hand"], invert(poses["column"]) @ poses["upper_arm"]))
    cmd = _series(path, C.TOPIC_COMMAND)
    # forearm -> hand depends only on wrist_pitch: compare steps with similar wrist commands
    before = [k for k in range(100)]
    after = list(range(100, 110))
    for k in after:
        nearest = min(before, key=lambda b: abs(cmd[b, 3] - cmd[k, 3]))
        moved = np.linalg.norm(rel[k][0][:3, 3] - rel[nearest][0][:3, 3])
        assert moved > 0.05, f"step {k}: the hand did not move relative to the forearm ({moved:.3f} m)"


@pytest.mark.slow
def test_killed_recording_reads_to_last_complete_chunk(tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    tmp = tmp_path / "tmp"  # the recorder's work directories go here (TMPDIR)
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp)}
    proc = subprocess.Popen([sys.executable, "-m", "recorder.cli", "record", "--arm", "sturm2", "--steps", "5000",
                             "--observe", "synthetic", "--motion", "teleport", "-o", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        deadline = time.time() + 60
        while time.time() < deadline and (not out.exists() or out.stat().st_size < 40_000):
            time.sleep(0.2)
        assert out.exists() and out.stat().st_size >= 40_000, "the recording did not progress"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    reader = L.LogReader(out)
    assert reader.header().recording()["steps"] == "5000"
    counts: dict[str, int] = {}
    for m in reader.messages():
        if m.topic not in TOPICS_ONCE:
            counts[m.topic] = counts.get(m.topic, 0) + 1
    assert reader.truncated
    assert set(counts) == TOPICS_SYNTHETIC
    n = set(counts.values())
    assert len(n) == 1, f"chunks hold whole steps, yet topics have different counts: {counts}"
    steps = n.pop()
    assert 10 <= steps < 5000
    assert reader.damage.total == 0  # cut, not damaged
    # inspect and extract read it up to its last complete chunk
    from tests.helpers import run_main

    res = run_main(["inspect", str(out)])
    assert res.exit_code == 0 and "truncated: read up to its last complete chunk" in res.stdout
    res = run_main(["extract", str(out), "-o", str(tmp_path / "ex")])
    assert res.exit_code == 0 and f"truncated; kept its {steps} complete steps" in res.stderr
    # SIGKILL left the work directories behind; the next run removes them (not those of live runs)
    left = sorted(p.name for p in tmp.iterdir())
    assert left and all(name.startswith(("recorder-", "recorder-arm-")) for name in left), left
    code = subprocess.run([sys.executable, "-m", "recorder.cli", "record", "--arm", "sturm2", "--steps", "2",
                           "--observe", "synthetic", "--noise", "paper", "--motion", "teleport", "-o",
                           str(tmp_path / "next.mcap")], env=env, capture_output=True).returncode
    assert code == 0 and list(tmp.iterdir()) == []


def _run(args: list[str]) -> tuple[int, str]:
    result = CliRunner().invoke(cli, args, catch_exceptions=True, standalone_mode=False)
    code = result.exit_code
    err = result.output
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        from pipeline.errors import BodySchemaError

        assert isinstance(result.exception, BodySchemaError), f"a traceback for bad input: {result.exception!r}"
        return 1, str(result.exception)
    return code, err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--arm", "sturm9"], "unknown arm 'sturm9'"),
        (["--scenario", "melted"], "unknown scenario 'melted'"),
        (["--noise", "paper"], "apply to --observe synthetic only"),
        (["--arm", "missing.yaml"], "arm file missing.yaml does not exist"),
    ],
)
def test_cli_bad_input_one_line(tmp_path: Path, args: list[str], message: str) -> None:
    code, err = _run(["record", *args, "--steps", "3", "-o", str(tmp_path / "x.mcap")])
    assert code == 1 and message in err
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize(("args", "message"), [
    (["--dropout", "1.5", "--observe", "synthetic"], "'--dropout': 1.5 is not in the range 0.0<=x<1.0"),
    (["--steps", "0"], "'--steps': 0 is not in the range x>=1"),
    (["--supersample", "9"], "'--supersample': 9 is not in the range 1<=x<=4"),
])
def test_cli_out_of_range_options_are_usage_errors(tmp_path: Path, args: list[str], message: str) -> None:
    res = CliRunner().invoke(cli, ["record", "--steps", "3", *args, "-o", str(tmp_path / "x.mcap")])
    assert res.exit_code == 2 and message in res.output
    assert not (tmp_path / "x.mcap").exists()


def test_cli_never_overwrites_without_force(tmp_path: Path) -> None:
    out = tmp_path / "x.mcap"
    out.write_bytes(b"precious")
    code, err = _run(["record", "--steps", "2", "--observe", "synthetic", "-o", str(out)])
    assert code == 1 and "exists; pass --force" in err
    assert out.read_bytes() == b"precious"


def test_cli_unwritable_output_directory(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, err = _run(["record", "--steps", "2", "--observe", "synthetic", "-o", str(blocker / "sub" / "x.mcap")])
    assert code == 1 and "cannot write" in err


@pytest.mark.slow
def test_cli_main_exit_code_and_stderr(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "recorder.cli", "record", "--arm", "nope", "-o", str(tmp_path / "x.mcap")],
                          capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("recorder: error: unknown arm 'nope'")


def test_cli_lists(tmp_path: Path) -> None:
    code, out = _run(["arms"])
    assert code == 0 and "sturm6" in out
    code, out = _run(["scenarios"])
    assert code == 0 and "camera-moved" in out


@pytest.mark.slow
def test_repeated_block_uses_the_same_angle(tmp_path: Path) -> None:
    path = tmp_path / "repeat.mcap"
    record_log(path, arm="sturm2", scenario="blocked-joint", steps=310, teleport=True)
    measured = _series(path, C.TOPIC_JOINT_STATE)[:, -1]
    first, repaired, again = measured[100:200], measured[200:300], measured[300:]
    assert np.ptp(first) < 5e-3 and np.ptp(again) < 5e-3
    assert abs(np.mean(again) - np.mean(first)) < 5e-3  # blocked again at the same angle
    assert np.std(repaired) > 0.3  # and free in between
    events = [json.loads(m.message.data) for m in L.LogReader(path).messages([C.TOPIC_EVENTS])]
    assert [(e["step"], e["action"], e["repeat"]) for e in events] == [
        (100, "fault", False), (200, "repair", False), (300, "fault", True)]
    assert events[0]["angle_rad"] == events[2]["angle_rad"]


def test_real_robot_model_from_pybullet_data(tmp_path: Path) -> None:
    path = tmp_path / "kuka.mcap"
    summary = record_log(path, arm="kuka_iiwa", scenario="blocked-joint", steps=8, teleport=True)
    header = L.LogReader(path).header()
    assert header.recording()["arm_source"] == "urdf"
    assert "lbr_iiwa_joint_7" in header.attachments[C.ATTACHMENT_URDF].decode()
    assert summary.steps == 8 and len(summary.in_view_rate) == 5


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--camera-eye", "0", "0", "nan"], "camera eye, target, up, fov, near and far must be finite"),
        (["--camera-eye", "0", "0", "5", "--camera-target", "0", "0", "10"], "looks along its up vector"),
        (["--seed", "-1"], "--seed must be a non-negative integer"),
        (["--width", "100000"], "outside 16..8192 pixels"),
        (["--observe", "synthetic", "--noise-mm", "nan"], "noise_mm: expected a finite number"),
    ],
)
def test_bad_settings_leave_an_existing_log_alone(tmp_path: Path, args: list[str], message: str) -> None:
    out = tmp_path / "keep.mcap"
    out.write_bytes(b"a good log")
    code, err = _run(["record", *args, "--steps", "3", "--force", "-o", str(out)])
    assert code == 1 and message in err
    assert out.read_bytes() == b"a good log"


def test_scenario_and_arm_paths_that_are_not_yaml_files(tmp_path: Path) -> None:
    code, err = _run(["record", "--scenario", str(tmp_path), "--steps", "2", "-o", str(tmp_path / "x.mcap")])
    assert code == 1 and "is a directory" in err
    binary = tmp_path / "arm.yaml"
    binary.write_bytes(bytes(range(256)))
    code, err = _run(["record", "--arm", str(binary), "--steps", "2", "-o", str(tmp_path / "x.mcap")])
    assert code == 1 and "not a text (YAML) file" in err
    scen = tmp_path / "s.yaml"
    scen.write_text("events:\n  - {step: 1, fault: a, kind: block-joint, joint: elbow, angle_deg: 999}\n")
    code, err = _run(["record", "--arm", "sturm2", "--scenario", str(scen), "--steps", "2", "-o", str(tmp_path / "x.mcap")])
    assert code == 1 and "999.0 is outside the limits of elbow" in err
    blocker = tmp_path / "file.mcap"
    blocker.write_bytes(b"")
    code, err = _run(["record", "--observe", "synthetic", "--steps", "2", "-o", str(blocker / "x.mcap")])
    assert code == 1 and "is a file, not a directory" in err


@pytest.mark.slow
def test_driven_babbling_reaches_every_command(tmp_path: Path) -> None:
    # seed 0 once drove the tool into the floor at step 366 and the arm stayed caught there for the
    # rest of the log (a false "body change" for the monitor): paths are now checked, and a drive
    # that still ends caught is placed at its target
    path = tmp_path / "drive.mcap"
    summary = record_log(path, steps=400, seed=0)
    commands = [np.array(m.message.position) for m in L.LogReader(path).messages([C.TOPIC_COMMAND])]
    actual = [np.array(m.message.position) for m in L.LogReader(path).messages([C.TOPIC_JOINT_STATE])]
    deviation = np.degrees(np.max(np.abs(np.array(actual) - np.array(commands)), axis=1))
    assert deviation.max() < 3.0, np.flatnonzero(deviation >= 3.0)
    assert summary.unjammed <= 5


def test_listing_commands_and_trajectory_print_json(tmp_path: Path) -> None:
    arms = CliRunner().invoke(cli, ["arms", "--json"])
    assert arms.exit_code == 0 and "sturm6" in json.loads(arms.stdout)
    scenarios = CliRunner().invoke(cli, ["scenarios", "--json"])
    assert scenarios.exit_code == 0 and "blocked-joint" in json.loads(scenarios.stdout)
    out = tmp_path / "t.json"
    traj = CliRunner().invoke(cli, ["trajectory", "--waypoints", "3", "-o", str(out), "--json"])
    assert traj.exit_code == 0 and json.loads(traj.stdout) == json.loads(out.read_text())
