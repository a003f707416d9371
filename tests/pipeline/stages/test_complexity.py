"""One observed part behind more joints than --max-complexity allows: said, with the fix; and the
complexity the data needs is allowed (Gaussian processes beyond the two-joint chains)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.errors import ConfigError
from pipeline.learn.candidates import FitParams
from pipeline.transforms import CAMERA_FRAME
from tests.helpers import run_main

MEASUREMENTS = Path(__file__).resolve().parents[2] / "data" / "kinematic_calibration" / "measurements.yaml"


@pytest.fixture(scope="module")
def positioner(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real two-axis positioner: one observed target behind two joints."""
    out = tmp_path_factory.mktemp("positioner") / "ex"
    assert run_main(["import-measurements", str(MEASUREMENTS), "-o", str(out)]).exit_code == 0
    return out


@pytest.mark.slow
def test_too_small_a_complexity_is_said_with_the_fix(positioner: Path, tmp_path: Path) -> None:
    # without serial chains (--max-chain 0) no candidate explains the target: --theta auto refuses to take
    # the noise from a misfit (which would make the thresholds pass the wrong model) in one line
    out = run_main(["fit", str(positioner), "-o", str(tmp_path / "m1"), "--theta", "auto", "--max-complexity", "1",
                    "--max-chain", "0"])
    assert out.exit_code == 1 and out.output.count("\n") == 1 and "cannot estimate the noise" in out.output
    assert "(target)" in out.output and "--max-chain" in out.output
    # with fixed thresholds the fit says which actions move the target
    out = run_main(["fit", str(positioner), "-o", str(tmp_path / "m1w"), "--theta-t", "0.5", "--theta-r-deg", "90",
                    "--max-complexity", "1", "--max-chain", "0", "--json"])
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout)["diagnostics"]["needs_more_actions"] == {"target": ["joint_1", "joint_2"]}
    assert "warning: target is moved by 2 actions (joint_1, joint_2)" in out.stderr
    assert "fit again with --max-complexity 2" in out.stderr and "pipeline calibrate --urdf" in out.stderr
    out = run_main(["select", str(tmp_path / "m1w")])
    assert out.exit_code == 0 and "the schema is likely wrong; the tree's model of it uses" in out.stderr
    # with fixed thresholds no one-joint model is valid: select fails in one line that names the cause
    out = run_main(["fit", str(positioner), "-o", str(tmp_path / "m1p"), "--theta-t", "0.005", "--theta-r-deg", "1",
                    "--max-complexity", "1", "--max-chain", "0"])
    assert out.exit_code == 0, out.output
    out = run_main(["select", str(tmp_path / "m1p")])
    assert out.exit_code == 1 and out.output.count("\n") == 1 and out.output.startswith("pipeline: error: ")
    assert "target seems to depend on more actions than --max-complexity 1 allows" in out.output
    assert "fit again with --max-complexity 2" in out.output
    # the complexity the data need: no warning, both joints
    out = run_main(["fit", str(positioner), "-o", str(tmp_path / "m2"), "--theta", "auto", "--json"])
    assert out.exit_code == 0 and "warning" not in out.stderr, out.stderr
    assert json.loads(out.stdout)["diagnostics"]["needs_more_actions"] == {}
    out = run_main(["select", str(tmp_path / "m2"), "--json"])
    assert out.exit_code == 0 and "warning" not in out.stderr
    (edge,) = json.loads(out.stdout)["edges"]
    assert (edge["parent"], edge["child"], edge["actions"]) == (CAMERA_FRAME, "target", ["joint_1", "joint_2"])


def three_joint_csv(path: Path, n: int = 300, noise: float = 0.002) -> None:
    """A tip position behind three revolute joints (yaw, pitch, pitch), as a motion-capture CSV."""
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.2, 1.2, (n, 3))
    rows = ["j1,j2,j3,tip_x,tip_y,tip_z"]
    for k in range(n):
        pose = np.eye(4)
        pose[:3, 3] = (0.0, 0.0, 1.2)
        for axis, length, angle in (((0, 0, 1), 0.0, q[k, 0]), ((0, 1, 0), 0.3, q[k, 1]), ((0, 1, 0), 0.25, q[k, 2])):
            offset = np.eye(4)
            offset[0, 3] = length
            joint = np.eye(4)
            joint[:3, :3] = Rotation.from_rotvec(np.array(axis, dtype=float) * angle).as_matrix()
            pose = pose @ offset @ joint
        tip = (pose @ np.array([0.2, 0.0, 0.05, 1.0]))[:3] + rng.normal(0, noise, 3)
        rows.append(",".join(f"{v:.6f}" for v in [*q[k], *tip]))
    path.write_text("\n".join(rows) + "\n")


@pytest.mark.slow
def test_three_joints_behind_one_part_need_and_get_complexity_three(tmp_path: Path) -> None:
    csv = tmp_path / "tip.csv"
    three_joint_csv(csv)
    assert run_main(["import-measurements", str(csv), "-o", str(tmp_path / "ex")]).exit_code == 0
    out = run_main(["fit", str(tmp_path / "ex"), "-o", str(tmp_path / "m2"), "--theta-t", "0.5", "--max-chain", "0"])
    assert out.exit_code == 0 and "fit again with --max-complexity 3 (kinematic chains and" in out.stderr
    out = run_main(["fit", str(tmp_path / "ex"), "-o", str(tmp_path / "m3"), "--theta", "auto", "--max-complexity",
                    "3", "--json"])
    assert out.exit_code == 0 and "warning" not in out.stderr, out.output
    info = json.loads(out.stdout)
    # 2 mm per axis: a 3D RMS of 3.5 mm; the three-joint chain finds it (the misfit of two inputs was 136 mm)
    assert 0.003 < info["noise_estimate"]["translation_rms_3d_m"] < 0.0045
    out = run_main(["select", str(tmp_path / "m3"), "--json"])
    assert out.exit_code == 0, out.output
    (edge,) = json.loads(out.stdout)["edges"]
    assert edge["actions"] == ["j1", "j2", "j3"] and edge["model"]["kind"] == "kinematic" and edge["translation_only"]
    assert [j["kind"] for j in edge["model"]["joints"]] == ["revolute"] * 3
    # the kinematic chains stop at four joints: asking for five of them is one line
    out = run_main(["fit", str(tmp_path / "ex"), "-o", str(tmp_path / "k"), "--kinds", "kinematic",
                    "--max-complexity", "5"])
    assert out.exit_code == 1 and "chains of at most 4 joints" in out.output and out.output.count("\n") == 1


@pytest.mark.slow
def test_serial_chains_need_no_larger_complexity(positioner: Path, tmp_path: Path) -> None:
    # with the default serial chains, --max-complexity 1 is enough: the target gets the chain of the two
    # joints that move it, and the noise estimate is that chain's, not the misfit's
    out = run_main(["fit", str(positioner), "-o", str(tmp_path / "c1"), "--theta", "auto", "--max-complexity", "1",
                    "--json"])
    assert out.exit_code == 0 and "warning" not in out.stderr, out.stderr
    info = json.loads(out.stdout)
    assert info["diagnostics"]["needs_more_actions"] == {} and info["theta_t_m"] < 0.01
    out = run_main(["select", str(tmp_path / "c1"), "--json"])
    assert out.exit_code == 0 and "warning" not in out.stderr
    (edge,) = json.loads(out.stdout)["edges"]
    assert edge["actions"] == ["joint_1", "joint_2"] and edge["model"]["kind"] in ("kinematic", "corrected")


@pytest.mark.slow
def test_three_joints_get_a_chain_at_the_default_complexity(tmp_path: Path) -> None:
    csv = tmp_path / "tip.csv"
    three_joint_csv(csv)
    assert run_main(["import-measurements", str(csv), "-o", str(tmp_path / "ex")]).exit_code == 0
    # the default serial chains find the three joints at the default complexity
    out = run_main(["fit", str(tmp_path / "ex"), "-o", str(tmp_path / "c2"), "--theta", "auto", "--json"])
    assert out.exit_code == 0 and "warning" not in out.stderr, out.output
    assert 0.003 < json.loads(out.stdout)["noise_estimate"]["translation_rms_3d_m"] < 0.0045
    out = run_main(["select", str(tmp_path / "c2"), "--json"])
    assert out.exit_code == 0 and json.loads(out.stdout)["edges"][0]["actions"] == ["j1", "j2", "j3"]


def test_fit_params_refuse_long_kinematic_chains() -> None:
    with pytest.raises(ConfigError, match=r"chains of at most 4 joints; use --max-complexity 4 or less"):
        FitParams(kinds="kinematic", max_complexity=5)


@pytest.mark.slow
def test_a_hand_seen_alone_behind_four_joints_is_flagged(tmp_path: Path) -> None:
    """A fast-mode 4-joint arm (wide babbling, +-2.6 rad): with every part observed nothing is flagged;
    with the base and the hand alone the hand is, with all four joints."""
    from pipeline.io import contracts as C
    from pipeline.io import logs as L
    from tests.helpers import record_log

    full = tmp_path / "full.mcap"
    record_log(full, arm="sturm4", steps=150, seed=1, noise_mm=2.0, noise_deg=1.0, teleport=True)
    hand = tmp_path / "hand.mcap"
    with L.LogWriter(hand) as w:
        for m in L.LogReader(full).messages([C.TOPIC_COMMAND, C.TOPIC_OBSERVED]):
            if m.topic == C.TOPIC_COMMAND:
                w.write(m.topic, C.TYPE_JOINT_STATE, {"header": L.header(m.log_time_ns), "name": list(m.message.name),
                                                      "position": list(m.message.position), "velocity": [],
                                                      "effort": []}, m.log_time_ns)
                continue
            kept = [t for t in m.message.transforms if t.child_frame_id in ("base", "hand")]
            w.write(m.topic, C.TYPE_TF, {"transforms": [
                {"header": L.header(m.log_time_ns, CAMERA_FRAME), "child_frame_id": t.child_frame_id,
                 "transform": {"translation": {k: getattr(t.transform.translation, k) for k in "xyz"},
                               "rotation": {k: getattr(t.transform.rotation, k) for k in "xyzw"}}} for t in kept]},
                m.log_time_ns)
    for log, expected in ((full, {}), (hand, {"hand": ["base_yaw", "shoulder_pitch", "elbow_pitch", "wrist_pitch"]})):
        ex, m = tmp_path / f"ex_{log.stem}", tmp_path / f"m_{log.stem}"
        assert run_main(["extract", str(log), "-o", str(ex)]).exit_code == 0
        out = run_main(["fit", str(ex), "-o", str(m), "--theta", "auto", "--max-chain", "0", "--json"])
        assert out.exit_code == 0, out.output
        assert json.loads(out.stdout)["diagnostics"]["needs_more_actions"] == expected
        assert ("fit again with --max-complexity 4" in out.stderr) == bool(expected)
