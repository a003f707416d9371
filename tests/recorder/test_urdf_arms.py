"""Any URDF arm out of the box: pybullet_data's xarm6 and panda with `--fiducials auto`."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from pipeline.io import contracts as C
from pipeline.io.logs import open_log
from recorder.arms import is_gripper_joint, load_arm
from recorder.scenarios import FaultKind, load_scenario
from tests.helpers import run_main

XARM = "pybullet_data:xarm/xarm6_robot.urdf"
PANDA = "pybullet_data:franka_panda/panda.urdf"


def test_the_gripper_rule() -> None:
    assert is_gripper_joint("panda_finger_joint1", "panda_leftfinger")
    assert is_gripper_joint("j9", "robotiq_gripper_base")
    assert not is_gripper_joint("panda_joint7", "panda_link7")


@pytest.mark.slow
def test_panda_babbles_its_arm_joints_and_a_blocked_joint_is_an_arm_joint(tmp_path: Path) -> None:
    arm = load_arm(PANDA, fiducials="auto", workdir=tmp_path)
    assert arm.commanded_joints == tuple(f"panda_joint{i}" for i in range(1, 8))
    scen = load_scenario("blocked-joint", arm)
    blocked = {e.fault.joint for e in scen.events if e.fault.kind is FaultKind.BLOCK_JOINT}
    assert blocked == {"panda_joint7"}
    chosen = load_arm(PANDA, fiducials="auto", workdir=tmp_path, joints=("panda_joint1", "panda_joint2",
                                                                         "panda_finger_joint1"))
    assert chosen.commanded_joints == ("panda_joint1", "panda_joint2", "panda_finger_joint1")
    # neighbouring parts at most two commanded joints apart, each seen in rendered frames about as
    # often as predicted; the wrist's cubes (links 6 and 7) are posed in about half of the frames,
    # and a part below half is warned about by name
    out = run_main(["placement", PANDA, "--configurations", "30", "--json"], program="recorder")
    assert out.exit_code == 0, out.output
    report = json.loads(out.stdout)
    parts = report["parts"]
    assert all(len(p["joints_from_parent"]) <= 2 and p["rendered"] >= 0.4 for p in parts)
    assert all(abs(p["visible"] - p["rendered"]) <= 0.15 for p in parts)
    low = [p for p in parts if p["rendered"] < 0.5]
    assert len(report["warnings"]) == len(low) and all("posed in only" in w for w in report["warnings"])


@pytest.mark.slow
@pytest.mark.parametrize("arm", [XARM, PANDA])
def test_urdf_arms_record_unmodified_with_auto_fiducials(tmp_path: Path, arm: str) -> None:
    log = tmp_path / "a.mcap"
    out = run_main(["record", "--arm", arm, "--fiducials", "auto", "--scenario", "blocked-joint", "--steps", "4",
                    "--observe", "synthetic", "--noise", "paper", "--motion", "teleport", "-o", str(log)],
                   program="recorder")
    assert out.exit_code == 0, out.output
    header = open_log(log).header()
    gt = header.json_attachment(C.ATTACHMENT_GROUND_TRUTH)
    assert len(gt["parts"]) >= 3 and not any("finger" in j for j in gt["commanded_joints"])
    res = run_main(["extract", str(log), "-o", str(tmp_path / "ex")])
    assert res.exit_code == 0, res.output


@pytest.mark.slow
def test_auto_placement_puts_no_cube_where_the_arm_hides_it(tmp_path: Path) -> None:
    # the xarm6's last cube once hung off link6 into link5's housing: in view by the facing test in
    # 97 % of configurations, posed in 9 % of rendered frames; the check now casts rays at the arm
    placed = run_main(["placement", XARM, "--configurations", "30"], program="recorder")
    assert placed.exit_code == 0, placed.output
    out = run_main(["placement", XARM, "--configurations", "30", "--json"], program="recorder")
    report = json.loads(out.stdout)
    assert report["warnings"] == [] and all(p["visible"] >= 0.5 for p in report["parts"])
    spec = yaml.safe_load(placed.stdout)
    hidden = next(f for f in spec["fiducials"] if f["link"] == "link6")
    hidden["xyz"], hidden["rpy_deg"] = [0.0, -0.0071, -0.0706], [180.0, 0.0, 180.0]  # under link6, inside link5
    (tmp_path / "hidden.yaml").write_text(yaml.safe_dump(spec))
    out = run_main(["placement", XARM, "--fiducials", str(tmp_path / "hidden.yaml"), "--configurations", "30",
                    "--json"], program="recorder")
    assert out.exit_code == 0, out.output
    report = json.loads(out.stdout)
    seen = {p["part"]: p["visible"] for p in report["parts"]}
    assert seen[hidden["part"]] < 0.3 and min(v for k, v in seen.items() if k != hidden["part"]) >= 0.5
    assert any(hidden["part"] in w for w in report["warnings"])


def test_placement_errors_are_one_line(tmp_path: Path) -> None:
    out = run_main(["placement", str(tmp_path / "none.urdf")], program="recorder")
    assert out.exit_code == 1 and out.stderr.startswith("recorder: error: ") and "does not exist" in out.stderr
    out = run_main(["record", "--arm", PANDA, "--fiducials", "auto", "--joints", "nope", "-o",
                    str(tmp_path / "x.mcap")], program="recorder")
    assert out.exit_code == 1 and "no movable joint 'nope'" in out.stderr
