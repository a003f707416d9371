"""`pipeline export-urdf`: a schema's URDF loads in PyBullet and yourdfpy, and its forward
kinematics there is the schema's prediction."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pybullet as pb
import pytest
import yourdfpy

from pipeline.io.schemas import load_schema
from pipeline.learn.schema import BodySchema, ModelKind
from pipeline.transforms import invert, matrix_from_pose
from tests.helpers import record_log, run_main


def pybullet_poses(urdf: Path, schema: BodySchema, q: np.ndarray) -> dict[str, np.ndarray]:
    """root_from_part of every part at each row of `q`, by PyBullet's forward kinematics."""
    client = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(urdf), useFixedBase=True, physicsClientId=client)
        joints, links = {}, {}
        for i in range(pb.getNumJoints(body, physicsClientId=client)):
            info = pb.getJointInfo(body, i, physicsClientId=client)
            joints[info[1].decode()] = i
            links[info[12].decode()] = i
        pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=client)
        ipos, iorn = pb.getDynamicsInfo(body, -1, physicsClientId=client)[3:5]
        world_from_root = matrix_from_pose(pos, orn) @ invert(matrix_from_pose(ipos, iorn))
        out: dict[str, list[np.ndarray]] = {p: [] for p in schema.parts[1:]}
        for row in q:
            for name, i in joints.items():
                action = name.split("__")[0]
                if action in schema.joints:
                    pb.resetJointState(body, i, float(row[schema.joints.index(action)]), physicsClientId=client)
            for part in out:
                s = pb.getLinkState(body, links[part], computeForwardKinematics=True, physicsClientId=client)
                out[part].append(invert(world_from_root) @ matrix_from_pose(s[4], s[5]))
        return {p: np.array(v) for p, v in out.items()}
    finally:
        pb.disconnect(client)


def yourdfpy_poses(urdf: Path, schema: BodySchema, q: np.ndarray) -> dict[str, np.ndarray]:
    robot = yourdfpy.URDF.load(str(urdf))
    assert robot.validate()
    out: dict[str, list[np.ndarray]] = {p: [] for p in schema.parts[1:]}
    for row in q:
        robot.update_cfg({j: float(row[schema.joints.index(j)]) for j in robot.actuated_joint_names})
        for part in out:
            out[part].append(robot.get_transform(frame_to=part, frame_from=schema.root))
    return {p: np.array(v) for p, v in out.items()}


def random_configurations(schema: BodySchema, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ranges = schema.joint_ranges or {}
    lo = np.array([ranges.get(j, (-np.pi, np.pi))[0] for j in schema.joints])
    hi = np.array([ranges.get(j, (-np.pi, np.pi))[1] for j in schema.joints])
    return rng.uniform(lo, hi, (n, len(schema.joints)))


def check_export(schema_dir: Path, urdf: Path, tolerance_m: float = 1e-4) -> BodySchema:
    schema = load_schema(schema_dir)
    q = random_configurations(schema, 100, 0)
    predicted = schema.predict(q)
    for engine, poses in (("pybullet", pybullet_poses(urdf, schema, q)), ("yourdfpy", yourdfpy_poses(urdf, schema, q))):
        for part, got in poses.items():
            dt = np.linalg.norm(got[:, :3, 3] - predicted[part][:, :3, 3], axis=1)
            assert dt.max() < tolerance_m, f"{engine} {part}: {dt.max() * 1e3:.3f} mm"
            np.testing.assert_allclose(got[:, :3, :3], predicted[part][:, :3, :3], atol=1e-4)
    return schema


@pytest.mark.parametrize("arm", ["sturm4", pytest.param("sturm7", marks=pytest.mark.slow)])
def test_an_analytic_schema_exports_exactly(tmp_path: Path, arm: str) -> None:
    log = tmp_path / "a.mcap"
    record_log(log, arm=arm, steps=3, seed=1, teleport=True)
    assert run_main(["analytic", str(log), "-o", str(tmp_path / "an")]).exit_code == 0
    out = run_main(["export-urdf", str(tmp_path / "an"), "-o", str(tmp_path / "robot.urdf"), "--json"])
    assert out.exit_code == 0, out.output
    info = json.loads(out.stdout)
    assert info["root"] == "camera_optical" and info["approximated"] == []
    check_export(tmp_path / "an", tmp_path / "robot.urdf")


@pytest.mark.slow
def test_a_learned_schema_exports_and_flags_what_it_approximates(tmp_path: Path) -> None:
    log = tmp_path / "s.mcap"
    record_log(log, arm="sturm4", steps=120, seed=2, teleport=True, noise_mm=1.0, noise_deg=0.5)
    for args in (["extract", str(log), "-o", str(tmp_path / "ex")],
                 ["fit", str(tmp_path / "ex"), "-o", str(tmp_path / "m"), "--theta", "auto"],
                 ["select", str(tmp_path / "m")]):
        res = run_main(args)
        assert res.exit_code == 0, res.output
    out = run_main(["export-urdf", str(tmp_path / "m"), "-o", str(tmp_path / "robot.urdf"), "--json"])
    assert out.exit_code == 0, out.output
    schema = load_schema(tmp_path / "m")
    flagged = {a["child"] for a in json.loads(out.stdout)["approximated"]}
    inexact = {e.child for e in schema.edges if e.kind in (ModelKind.GP, ModelKind.CORRECTED)}
    assert inexact <= flagged
    text = (tmp_path / "robot.urdf").read_text()
    assert text.count("APPROXIMATED") == len(flagged)
    if not flagged:  # every edge a joint model: the URDF is the schema
        check_export(tmp_path / "m", tmp_path / "robot.urdf")
    else:
        for child in flagged:
            assert "edge " in out.stderr and child in out.stderr
        strict = run_main(["export-urdf", str(tmp_path / "m"), "-o", str(tmp_path / "s.urdf"), "--strict"])
        assert strict.exit_code == 1 and strict.stderr.startswith("pipeline: error: --strict")


def test_export_errors_are_one_line(tmp_path: Path) -> None:
    out = run_main(["export-urdf", str(tmp_path / "nowhere"), "-o", str(tmp_path / "r.urdf")])
    assert out.exit_code == 1 and out.stderr.startswith("pipeline: error: ") and "no such directory" in out.stderr
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "schema.json").write_text("{not json")
    out = run_main(["export-urdf", str(tmp_path / "bad"), "-o", str(tmp_path / "r.urdf")])
    assert out.exit_code == 1 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    (tmp_path / "r.urdf").write_text("x")
    out = run_main(["export-urdf", str(tmp_path / "bad"), "-o", str(tmp_path / "r.urdf")])
    assert out.exit_code == 1 and "exists" in out.stderr
    assert run_main(["export-urdf", "--help"]).exit_code == 0


def _chain_measurements(path: Path, n: int = 120) -> None:
    """A board behind five revolute joints (two of them parallel), as industrial_calibration
    measurements (camera_from_board, 1 mm / 0.1 deg noise)."""
    import yaml
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    q = rng.uniform(-1.5, 1.5, (n, 5))
    axes = [(0, 0, 1), (0, 1, 0), (0, 1, 0), (1, 0, 0), (0, 0, 1)]
    points = [(0, 0, 0.1), (0, 0, 0.4), (0.3, 0, 0.4), (0.5, 0, 0.45), (0.55, 0, 0.5)]
    entries = {}
    for k in range(n):
        pose = np.eye(4)
        for i, (u, p) in enumerate(zip(axes, points)):
            turn = np.eye(4)
            turn[:3, :3] = Rotation.from_rotvec(np.array(u, dtype=float) * q[k, i]).as_matrix()
            turn[:3, 3] = np.array(p) - turn[:3, :3] @ np.array(p)
            pose = pose @ turn
        pose[:3, 3] += pose[:3, :3] @ np.array([0.6, 0.05, 0.5]) + rng.normal(0, 1e-3, 3)
        quat = (Rotation.from_matrix(pose[:3, :3]) * Rotation.from_rotvec(rng.normal(0, np.radians(0.1), 3))).as_quat()
        entries[str(1_700_000_000 + k)] = {"camera_joints": [], "target_joints": [float(v) for v in q[k]],
                                           "pose": dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"),
                                                            (float(v) for v in (*pose[:3, 3] + [0, 0, 1.0], *quat))))}
    path.write_text(yaml.safe_dump(entries))


@pytest.mark.slow
def test_a_long_chain_learned_from_scratch_exports_exactly(tmp_path: Path) -> None:
    _chain_measurements(tmp_path / "m.yaml")
    for args in (["import-measurements", str(tmp_path / "m.yaml"), "-o", str(tmp_path / "ex"), "--part", "board"],
                 ["fit", str(tmp_path / "ex"), "-o", str(tmp_path / "m"), "--theta", "auto"],
                 ["select", str(tmp_path / "m")]):
        res = run_main(args)
        assert res.exit_code == 0, res.output
    schema = load_schema(tmp_path / "m")
    (edge,) = schema.edges
    assert edge.kind is ModelKind.KINEMATIC and list(edge.actions) == [f"joint_{i}" for i in range(1, 6)]
    out = run_main(["export-urdf", str(tmp_path / "m"), "-o", str(tmp_path / "robot.urdf"), "--json"])
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout)["approximated"] == []
    check_export(tmp_path / "m", tmp_path / "robot.urdf")
