from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.errors import ConfigError, InputFileError
from recorder.arms import FiducialKind, builtin_arm_names, load_arm
from recorder.sim import Simulation
from tests.helpers import load

EXPECTED_PARTS = {"sturm2": 5, "sturm4": 5, "sturm6": 7, "sturm7": 10, "ur5": 7, "so100": 6}
EXPECTED_DOF = {"sturm2": 2, "sturm4": 4, "sturm6": 6, "sturm7": 7, "ur5": 6, "so100": 5}


def test_builtin_arms_listed() -> None:
    assert set(EXPECTED_PARTS) <= set(builtin_arm_names())


@pytest.mark.parametrize("name", sorted(EXPECTED_PARTS))
def test_builtin_arm_loads_in_pybullet(name: str, arm_workdir: Path) -> None:
    arm = load(name, arm_workdir)
    assert len(arm.fiducials) == EXPECTED_PARTS[name]
    assert len(arm.commanded_joints) == EXPECTED_DOF[name]
    sim = Simulation(arm, arm_workdir, render=False)
    try:
        # the home configuration is collision-free and every commanded joint exists in the URDF
        assert set(arm.commanded_joints) <= set(sim.joint_index)
        assert all(f"{link}__bend" in sim.joint_index for link in arm.deformable_links)
        assert not sim.collides({j: 0.0 for j in arm.commanded_joints})
    finally:
        sim.close()


@pytest.mark.parametrize("name", sorted(EXPECTED_PARTS))
def test_neighbouring_parts_at_most_two_joints_apart(name: str, arm_workdir: Path) -> None:
    """So that models of complexity <= 2 can explain every link of the built-in arms."""
    from recorder.babble import joints_to_root

    arm = load(name, arm_workdir)
    paths = joints_to_root(arm)
    part_paths = [paths[f.link] for f in arm.fiducials]
    for path in part_paths:
        if not path:
            continue
        # the nearest part strictly closer to the root is at most two joints away
        gaps = [len(path) - len(other) for other in part_paths if other == path[: len(other)] and len(other) < len(path)]
        assert min(gaps) <= 2


def test_cube_fiducials_have_five_markers(arm_workdir: Path) -> None:
    arm = load("sturm6", arm_workdir)
    ids = [i for f in arm.fiducials for i in f.ids]
    assert len(ids) == len(set(ids))
    assert all(len(f.ids) == 5 for f in arm.fiducials if f.kind is FiducialKind.CUBE)


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "arm.yaml"
    p.write_text(text)
    return p


SPEC = """
name: tiny
base: {size: [0.1, 0.1, 0.1]}
joints:
  - {name: j1, axis: [0, 0, 1], limits_deg: [-90, 90], link: {name: l1, length: 0.2}}
fiducials:
  - {part: p0, link: base, kind: marker, marker_size: 0.05, xyz: [0, -0.06, 0.05], rpy_deg: [90, 0, 0]}
  - {part: p1, link: l1_tip, marker_size: 0.05}
"""


def test_user_spec_file(tmp_path: Path, arm_workdir: Path) -> None:
    arm = load_arm(str(_write(tmp_path, SPEC)), fiducials=None, workdir=arm_workdir)
    assert arm.commanded_joints == ("j1",)
    assert [f.part for f in arm.fiducials] == ["p0", "p1"]
    assert "<robot" in arm.urdf_text


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (("limits_deg: [-90, 90]", "limits_deg: [90, -90]"), r"limits_deg: expected \[lower, upper\]"),
        (("name: j1,", "name: j1, colour: red,"), r"unknown key 'colour'"),
        (("link: l1_tip", "link: nowhere"), r"no link 'nowhere'"),
        (("marker_size: 0.05}", "marker_size: big}"), r"marker_size: expected a finite number"),
        (("axis: [0, 0, 1]", "axis: [0, 0]"), r"axis: expected a list of 3 numbers"),
        (("kind: marker", "kind: sphere"), r"kind: expected 'marker' or 'cube'"),
    ],
)
def test_malformed_spec_names_the_key(tmp_path: Path, arm_workdir: Path, change: tuple[str, str], message: str) -> None:
    bad = SPEC.replace(*change)
    assert bad != SPEC
    with pytest.raises(ConfigError, match=message):
        load_arm(str(_write(tmp_path, bad)), fiducials=None, workdir=arm_workdir)


def test_unknown_arm_lists_builtins(arm_workdir: Path) -> None:
    with pytest.raises(ConfigError, match=r"unknown arm 'sturm9'.*sturm2, sturm4, sturm6, sturm7"):
        load_arm("sturm9", fiducials=None, workdir=arm_workdir)


def test_urdf_needs_a_placement(tmp_path: Path, arm_workdir: Path) -> None:
    urdf = tmp_path / "r.urdf"
    urdf.write_text("<robot name='r'><link name='base'/></robot>")
    with pytest.raises(ConfigError, match="--fiducials"):
        load_arm(str(urdf), fiducials=None, workdir=arm_workdir)


def test_broken_urdf_is_an_input_error(tmp_path: Path, arm_workdir: Path) -> None:
    urdf = tmp_path / "r.urdf"
    urdf.write_text("<robot name='r'><link name='base'>")
    placement = tmp_path / "p.yaml"
    placement.write_text("fiducials: []\n")
    with pytest.raises(InputFileError, match="not a loadable URDF"):
        load_arm(str(urdf), fiducials=str(placement), workdir=arm_workdir)


def _snapshot(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


@pytest.mark.parametrize("name", ["../x/ARM", "../../ARM", "/tmp/hostile-ARM", "..", ".hidden", "a\\b", "a\x00b"])
def test_a_hostile_arm_name_never_becomes_a_path_outside_the_work_directory(tmp_path: Path, name: str) -> None:
    """Issue 14 (security): an arm spec's name became the URDF's file name unchecked."""
    import json

    sturm2 = (Path(__file__).resolve().parents[2] / "recorder" / "builtin_arms" / "sturm2.yaml").read_text()
    spec = tmp_path / "spec" / "arm.yaml"
    spec.parent.mkdir()
    hostile = sturm2.replace("name: sturm2", f"name: {json.dumps(name)}", 1)
    hostile = hostile.replace("{part: trunk,", f"{{part: {json.dumps('../../' + name)},", 1)
    spec.write_text(hostile)
    work = tmp_path / "work"
    work.mkdir()
    before = _snapshot(tmp_path) | {Path("/tmp/hostile-ARM.urdf")}
    arm = load_arm(str(spec), fiducials=None, workdir=work)
    assert arm.name == name and arm.urdf_path.parent == work and arm.urdf_path.is_file()
    sim = Simulation(arm, work, render=True)  # writes the fiducials' textures, named by part
    sim.close()
    new = _snapshot(tmp_path) - before
    assert new and all(p.parent == work for p in new), sorted(map(str, new))
    assert not Path("/tmp/hostile-ARM.urdf").exists() and not (tmp_path / "x").exists()


def test_end_effector_only_keeps_the_last_links_fiducials(arm_workdir: Path) -> None:
    from recorder.arms import END_EFFECTOR_FIDUCIALS

    arm = load_arm("ur5", fiducials=END_EFFECTOR_FIDUCIALS, workdir=arm_workdir)
    assert [f.part for f in arm.fiducials] == ["tool"] and len(arm.commanded_joints) == 6
    arm = load_arm("sturm6", fiducials=END_EFFECTOR_FIDUCIALS, workdir=arm_workdir)
    assert [f.part for f in arm.fiducials] == ["tool"]
