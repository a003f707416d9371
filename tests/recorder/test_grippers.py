"""Grippers and mimic joints: the joints babbled are the arm's chain, read from the URDF's structure;
a mimic joint follows its master in the simulation and is never an action."""
from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.errors import ConfigError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from recorder.arms import ArmModel, load_arm, urdf_joint_roles, urdf_joints
from recorder.placement import chosen_links
from recorder.scenarios import FaultKind, load_scenario
from recorder.sim import Simulation
from tests.helpers import run_main

XARM_GRIPPER = "pybullet_data:xarm/xarm6_with_gripper.urdf"
UR5 = str(Path(__file__).parents[1] / "data" / "ur5_robotiq.urdf")
UR5_ARM = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
UR5_MIMIC = ("left_inner_knuckle_joint", "left_inner_finger_joint", "right_outer_knuckle_joint",
             "right_inner_knuckle_joint", "right_inner_finger_joint")
XARM_ARM = tuple(f"joint{i}" for i in range(1, 7))

_INERTIAL = ('<inertial><mass value="0.2"/><origin xyz="0 0 0" rpy="0 0 0"/>'
             '<inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>')


def _link(name: str, length: float = 0.2) -> str:
    geometry = f'<geometry><box size="0.04 0.04 {length}"/></geometry>'
    origin = f'<origin xyz="0 0 {length / 2}" rpy="0 0 0"/>'
    return (f'<link name="{name}"><visual>{origin}{geometry}</visual><collision>{origin}{geometry}</collision>'
            f'{_INERTIAL}</link>')


def _joint(name: str, parent: str, child: str, z: float, *, kind: str = "revolute", axis: str = "0 1 0",
           limit: tuple[float, float] = (-1.5, 1.5), extra: str = "") -> str:
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="0 0 {z}" rpy="0 0 0"/><axis xyz="{axis}"/>'
            f'<limit lower="{limit[0]}" upper="{limit[1]}" effort="50" velocity="2"/>{extra}</joint>')


def _urdf(path: Path, body: str) -> str:
    path.write_text(f'<?xml version="1.0"?>\n<robot name="{path.stem}">{body}</robot>\n')
    return str(path)


def so100_like(path: Path) -> str:
    """An SO-100-like arm: wrist_roll's child link is named ``gripper``; the jaw is one joint, no mimic."""
    lengths = {"base": 0.1, "shoulder": 0.1, "upper_arm": 0.2, "lower_arm": 0.2, "wrist": 0.08, "gripper": 0.08,
               "jaw": 0.06}
    links = list(lengths)
    joints = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
    body = "".join(_link(n, v) for n, v in lengths.items())
    for k, j in enumerate(joints):
        body += _joint(j, links[k], links[k + 1], lengths[links[k]],
                       axis="0 0 1" if j in ("shoulder_pan", "wrist_roll") else "0 1 0")
    return _urdf(path, body)


def mimic_arm(path: Path, *, master: str = "drive", fingers: bool = False) -> str:
    """Two arm joints; on the tool a drive joint and a knuckle mimicking it (``-2 * drive + 0.1``), or
    (`fingers`) two prismatic fingers and no mimic."""
    body = _link("base", 0.1) + _link("link1") + _link("link2") + _link("left", 0.05) + _link("right", 0.05)
    body += _joint("j1", "base", "link1", 0.1, axis="0 0 1") + _joint("j2", "link1", "link2", 0.2)
    if fingers:
        body += _joint("finger_a", "link2", "left", 0.2, kind="prismatic", axis="1 0 0", limit=(0.0, 0.03))
        body += _joint("finger_b", "link2", "right", 0.2, kind="prismatic", axis="-1 0 0", limit=(0.0, 0.03))
    else:
        body += _joint("drive", "link2", "left", 0.2, axis="1 0 0", limit=(0.0, 0.8))
        body += _joint("knuckle", "link2", "right", 0.2, axis="1 0 0", limit=(-1.6, 0.2),
                       extra=f'<mimic joint="{master}" multiplier="-2" offset="0.1"/>')
    return _urdf(path, body)


def placed(tmp_path: Path, urdf: str, link: str, joints: tuple[str, ...] | None = None) -> str:
    """A placement file with one cube on `link` (no automatic placement: fast), babbling `joints`."""
    spec: dict[str, object] = {"urdf": urdf, "fiducials": [{"part": "tool", "link": link, "kind": "cube",
                                                              "marker_size": 0.03, "xyz": [0.0, 0.0, 0.05]}]}
    if joints is not None:
        spec["commanded_joints"] = list(joints)
    path = tmp_path / f"{Path(urdf.split(':')[-1]).stem}-{len(joints or ())}.yaml"
    path.write_text(yaml.safe_dump(spec))
    return str(path)


# the xArm's automatic placement casts rays at its meshes: several seconds, so in the slow run only
@pytest.fixture(scope="module", params=[pytest.param((XARM_GRIPPER, XARM_ARM, "drive_joint"), marks=pytest.mark.slow),
                                        (UR5, UR5_ARM, "finger_joint")],
                ids=["xarm6_with_gripper", "ur5_robotiq"])
def auto_arm(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
             ) -> tuple[ArmModel, tuple[str, ...], str]:
    urdf, arm_joints, drive = request.param
    return load_arm(urdf, fiducials="auto", workdir=tmp_path_factory.mktemp("arm")), arm_joints, drive


def test_the_babbled_joints_are_the_arm_chain_and_no_cube_sits_on_the_gripper(
        auto_arm: tuple[ArmModel, tuple[str, ...], str], tmp_path: Path) -> None:
    arm, arm_joints, drive = auto_arm
    assert arm.commanded_joints == arm_joints
    assert drive in arm.gripper_joints and set(arm.mimic) < set(arm.gripper_joints)
    assert {m.master for m in arm.mimic.values()} == {drive}
    roles = urdf_joint_roles(arm.urdf_path)
    assert roles.drive == (drive,) and not set(roles.arm) & set(roles.gripper)
    assert {f.link for f in arm.fiducials}.isdisjoint(roles.gripper_links)
    # babbling the drive too: the cubes go on the same arm links
    child = {j.name: j.child for j in urdf_joints(ET.fromstring(arm.urdf_text))}
    assert chosen_links((*arm_joints, drive), child, roles.gripper) == [f.link for f in arm.fiducials]
    # faults by role pick arm joints and links, never the babbled drive or a finger
    with_drive = load_arm(placed(tmp_path, str(arm.urdf_path), child[arm_joints[-1]], (*arm_joints, drive)),
                          fiducials=None, workdir=tmp_path)
    assert with_drive.commanded_joints[-1] == drive and with_drive.arm_joints == arm_joints
    blocked = load_scenario("blocked-joint", with_drive)
    assert {e.fault.joint for e in blocked.events if e.fault.kind is FaultKind.BLOCK_JOINT} == {arm_joints[-1]}
    deformed = load_scenario("deformed-limb", with_drive)
    assert {e.fault.link for e in deformed.events if e.fault.kind is FaultKind.DEFORM_LINK} == {child[arm_joints[-1]]}


def test_the_xarm_babbles_its_arm_joints_and_not_its_drive_or_knuckles(tmp_path: Path) -> None:
    arm = load_arm(placed(tmp_path, XARM_GRIPPER, "link6"), fiducials=None, workdir=tmp_path)
    assert arm.commanded_joints == XARM_ARM and arm.deformable_links == tuple(f"link{i}" for i in range(1, 7))
    assert set(arm.gripper_joints) == {"drive_joint", "left_finger_joint", "left_inner_knuckle_joint",
                                       "right_outer_knuckle_joint", "right_finger_joint", "right_inner_knuckle_joint"}
    assert set(arm.mimic) == set(arm.gripper_joints) - {"drive_joint"}
    blocked = load_scenario("blocked-joint", arm)
    assert {e.fault.joint for e in blocked.events if e.fault.kind is FaultKind.BLOCK_JOINT} == {"joint6"}


def test_a_joint_whose_child_is_named_gripper_is_babbled_and_fingers_are_not(tmp_path: Path) -> None:
    arm = load_arm(placed(tmp_path, so100_like(tmp_path / "so100.urdf"), "gripper"), fiducials=None, workdir=tmp_path)
    assert arm.commanded_joints == ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll",
                                    "gripper")
    assert arm.gripper_joints == ()
    so100 = urdf_joint_roles(Path(__file__).parents[1] / "data" / "so100.urdf")
    assert "wrist_roll" in so100.arm and so100.gripper == ()
    fingers = load_arm(placed(tmp_path, mimic_arm(tmp_path / "fingers.urdf", fingers=True), "link2"), fiducials=None,
                       workdir=tmp_path)
    assert fingers.commanded_joints == ("j1", "j2") and fingers.gripper_joints == ("finger_a", "finger_b")


def _mimic_error(joint: str, model: Simulation) -> float:
    m = model.mimic[joint]
    follower, master = model.joint_positions((joint, m.master))
    return abs(follower - m.follow(master))


def test_mimic_joints_follow_their_master_in_the_simulation(tmp_path: Path) -> None:
    arm = load_arm(placed(tmp_path, UR5, "wrist_3_link", (*UR5_ARM, "finger_joint")), fiducials=None, workdir=tmp_path)
    assert set(arm.mimic) == set(UR5_MIMIC)
    sim = Simulation(arm, tmp_path, render=False)
    try:
        home = {j: 0.0 for j in UR5_ARM} | {"shoulder_lift_joint": -1.4, "elbow_joint": 1.0}
        for teleport, closed in ((True, 0.6), (False, 0.25), (True, 0.0), (False, 0.7)):
            sim.drive(home | {"finger_joint": closed}, teleport=teleport)
            assert sim.joint_positions(("finger_joint",))[0] == pytest.approx(closed, abs=0.02)
            for joint in UR5_MIMIC:
                assert _mimic_error(joint, sim) < 1e-6, joint
        assert sim.joint_positions(("left_inner_finger_joint",))[0] < -0.6  # multiplier -1
        # the collision checker's twin follows too: a closed gripper's pads are where the master puts them
        assert not sim.collides(home | {"finger_joint": 0.8})
    finally:
        sim.close()


def test_a_mimic_follows_with_its_multiplier_and_offset_and_a_hidden_master_holds_it(tmp_path: Path) -> None:
    urdf = mimic_arm(tmp_path / "m.urdf")
    hidden = load_arm(placed(tmp_path, urdf, "link2"), fiducials=None, workdir=tmp_path)
    assert hidden.commanded_joints == ("j1", "j2") and hidden.gripper_joints == ("drive", "knuckle")
    sim = Simulation(hidden, tmp_path, render=False)
    try:
        assert sim.joint_positions(("knuckle",))[0] == pytest.approx(0.1)  # -2 * 0 + 0.1 from the start
        sim.drive({"j1": 0.5, "j2": -0.4}, teleport=False)
        assert sim.joint_positions(("drive", "knuckle")) == pytest.approx([0.0, 0.1], abs=1e-6)
    finally:
        sim.close()
    driven = load_arm(placed(tmp_path, urdf, "link2", ("j1", "j2", "drive")), fiducials=None, workdir=tmp_path)
    sim = Simulation(driven, tmp_path, render=False)
    try:
        sim.drive({"j1": 0.2, "j2": 0.3, "drive": 0.5}, teleport=False)
        drive, knuckle = sim.joint_positions(("drive", "knuckle"))
        assert drive == pytest.approx(0.5, abs=0.02) and knuckle == pytest.approx(-2 * drive + 0.1, abs=1e-9)
    finally:
        sim.close()


def test_naming_the_drive_joint_babbles_it_and_the_knuckles_are_never_actions(tmp_path: Path) -> None:
    log = tmp_path / "ur5.mcap"
    out = run_main(["record", "--arm", UR5, "--fiducials", placed(tmp_path, UR5, "wrist_3_link"),
                    "--joints", ",".join([*UR5_ARM, "finger_joint"]),
                    "--scenario", "blocked-joint", "--steps", "3", "--observe", "synthetic", "--noise", "paper",
                    "--motion", "teleport", "-o", str(log)], program="recorder")
    assert out.exit_code == 0, out.output
    reader = L.LogReader(log)
    gt = reader.header().json_attachment(C.ATTACHMENT_GROUND_TRUTH)
    assert gt["commanded_joints"] == [*UR5_ARM, "finger_joint"]
    assert set(UR5_MIMIC) <= set(gt["hidden_joints"])
    assert json.loads(reader.header().recording()["commanded_joints"]) == gt["commanded_joints"]
    commands = [m for m in reader.messages(topics=[C.TOPIC_COMMAND])]
    assert len(commands) == 3
    for m in commands:
        assert list(m.message.name) == [*UR5_ARM, "finger_joint"]
    assert min(np.ptp([m.message.position[-1] for m in commands]), 1.0) > 0.0  # the drive is babbled


def test_bad_mimics_and_naming_a_mimic_joint_are_one_line_errors(tmp_path: Path) -> None:
    unknown = mimic_arm(tmp_path / "unknown.urdf", master="nowhere")
    with pytest.raises(ConfigError, match="joint 'knuckle' mimics 'nowhere'"):
        load_arm(unknown, fiducials="auto", workdir=tmp_path)
    out = run_main(["record", "--arm", unknown, "--fiducials", "auto", "-o", str(tmp_path / "x.mcap")],
                   program="recorder")
    assert out.exit_code == 1 and out.stderr.startswith("recorder: error: ") and out.stderr.count("\n") == 1
    assert "'knuckle' mimics 'nowhere'" in out.stderr and not (tmp_path / "x.mcap").exists()
    with pytest.raises(ConfigError, match="joint 'knuckle' is a mimic joint: it follows 'drive'"):
        load_arm(placed(tmp_path, mimic_arm(tmp_path / "m.urdf"), "link2", ("j1", "knuckle")), fiducials=None,
                 workdir=tmp_path)
    out = run_main(["record", "--arm", UR5, "--fiducials", "auto", "--joints", "shoulder_pan_joint,right_inner_knuckle_joint",
                    "-o", str(tmp_path / "y.mcap")], program="recorder")
    assert out.exit_code == 1 and out.stderr.count("\n") == 1
    assert "'right_inner_knuckle_joint' is a mimic joint" in out.stderr and "name 'finger_joint'" in out.stderr
    with pytest.raises(ConfigError, match="babble an arm joint too"):
        load_arm(UR5, fiducials="auto", workdir=tmp_path, joints=("finger_joint",))


@pytest.mark.sim
def test_the_ur5_with_its_gripper_renders_and_its_parts_are_detected(tmp_path: Path) -> None:
    log = tmp_path / "ur5.mcap"
    out = run_main(["record", "--arm", UR5, "--fiducials", "auto", "--steps", "3", "--motion", "teleport",
                    "-o", str(log)], program="recorder")
    assert out.exit_code == 0, out.output
    res = run_main(["extract", str(log), "-o", str(tmp_path / "ex")])
    assert res.exit_code == 0, res.output


def test_equally_long_branches_need_joints_named(tmp_path: Path) -> None:
    links = ["base", "torso"] + [f"{side}{k}" for side in ("left", "right") for k in range(4)]
    body = "".join(_link(n) for n in links) + _joint("waist", "base", "torso", 0.2, axis="0 0 1")
    for side in ("left", "right"):
        parent = "torso"
        for k in range(4):
            body += _joint(f"{side}_j{k}", parent, f"{side}{k}", 0.2)
            parent = f"{side}{k}"
    urdf = _urdf(tmp_path / "two_arms.urdf", body)
    with pytest.raises(ConfigError, match="branches at link 'torso' into equally long chains .*--joints"):
        load_arm(placed(tmp_path, urdf, "left3"), fiducials=None, workdir=tmp_path)
    chosen = load_arm(placed(tmp_path, urdf, "left3", ("waist", "left_j0", "left_j1")), fiducials=None,
                      workdir=tmp_path)
    assert chosen.commanded_joints == ("waist", "left_j0", "left_j1")
    # the name rule breaks the tie: a branch named like a gripper's is not the arm
    renamed = urdf_joint_roles(Path(_urdf(tmp_path / "named.urdf", body.replace("right_j", "claw_j"))))
    assert renamed.arm == ("waist", "left_j0", "left_j1", "left_j2", "left_j3") and renamed.ambiguity is None


def test_a_mimic_coupling_arm_joints_is_passive_and_not_a_gripper(tmp_path: Path) -> None:
    # a parallelogram: j2b turns back by j2's angle, so the forearm keeps its orientation; j3 and j4 follow
    links = ["base", "l1", "l2", "l2b", "l3", "l4"]
    body = "".join(_link(n) for n in links) + _joint("j1", "base", "l1", 0.2, axis="0 0 1")
    body += _joint("j2", "l1", "l2", 0.2) + _joint("j2b", "l2", "l2b", 0.2, limit=(-1.5, 1.5),
                                                  extra='<mimic joint="j2" multiplier="-1"/>')
    body += _joint("j3", "l2b", "l3", 0.2) + _joint("j4", "l3", "l4", 0.2, axis="0 0 1")
    arm = load_arm(placed(tmp_path, _urdf(tmp_path / "linkage.urdf", body), "l4"), fiducials=None, workdir=tmp_path)
    assert arm.commanded_joints == ("j1", "j2", "j3", "j4") and arm.gripper_joints == ()
    assert arm.deformable_links == ("l1", "l2", "l3", "l4")
    sim = Simulation(arm, tmp_path, render=False)
    try:
        sim.drive({"j1": 0.1, "j2": 0.4, "j3": -0.3, "j4": 0.2}, teleport=True)
        assert _mimic_error("j2b", sim) < 1e-9
    finally:
        sim.close()
