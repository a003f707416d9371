"""IK on body schemas: an exactly known arm (the analytic schema from the URDF) and a learned one."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli.main import cli
from pipeline.control.ik import IKParams, solve_ik
from pipeline.errors import BodySchemaError
from pipeline.io.logs import LogReader
from pipeline.io.schemas import load_schema
from pipeline.learn.analytic import analytic_document
from pipeline.learn.candidates import FitParams, fit_candidates
from pipeline.learn.dataset import dataset_from_tables
from pipeline.learn.schema import BodySchema, schema_from_candidates
from pipeline.stages.analytic import run_analytic
from pipeline.stages.extract import extract
from pipeline.transforms import invert
from tests.helpers import record_log


@pytest.fixture(scope="module")
def sturm4_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ik") / "sturm4.mcap"
    record_log(path, arm="sturm4", steps=120, seed=3, noise_mm=2.0, noise_deg=0.5, teleport=True)
    return path


@pytest.fixture(scope="module")
def exact(sturm4_log: Path) -> BodySchema:
    return BodySchema.from_document(analytic_document(LogReader(sturm4_log).header()), sturm4_log.parent)


def configurations(schema: BodySchema, n: int, seed: int) -> np.ndarray:
    assert schema.joint_ranges is not None
    lo = np.array([schema.joint_ranges[j][0] for j in schema.joints])
    hi = np.array([schema.joint_ranges[j][1] for j in schema.joints])
    return np.random.default_rng(seed).uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), (n, len(lo)))


@pytest.mark.slow
def test_reaches_reachable_positions_within_tolerance(exact: BodySchema) -> None:
    for q in configurations(exact, 10, 0):
        target = exact.predict(q, [exact.end_effector])[exact.end_effector][:3, 3]
        r = solve_ik(exact, target)
        assert r.converged, r
        reached = exact.predict(r.actions)[exact.end_effector][:3, 3]
        assert np.linalg.norm(reached - target) < 1e-3
        assert r.error_t == pytest.approx(np.linalg.norm(reached - target), abs=1e-9)


def test_reaches_full_poses(exact: BodySchema) -> None:
    # sturm4's hand has 4 DOF: a pose of a reachable configuration is reachable
    for q in configurations(exact, 5, 1):
        target = exact.predict(q)[exact.end_effector]
        r = solve_ik(exact, target, start={j: 0.0 for j in exact.joints})
        assert r.converged and r.error_r is not None
        assert r.error_t < 1e-3 and r.error_r < np.radians(1.0)


def test_target_in_a_part_frame(exact: BodySchema) -> None:
    q = configurations(exact, 1, 2)[0]
    poses = exact.predict(q)
    base_from_hand = invert(poses["base"]) @ poses["hand"]
    r = solve_ik(exact, base_from_hand[:3, 3], frame="base")
    assert r.converged and r.frame == "base"
    got = exact.predict(r.actions)
    assert np.linalg.norm((invert(got["base"]) @ got["hand"])[:3, 3] - base_from_hand[:3, 3]) < 1e-3


def test_unreachable_target_gives_closest_pose_not_an_exception(exact: BodySchema) -> None:
    base = exact.predict(np.zeros(len(exact.joints)))["base"][:3, 3]
    direction = np.array([0.3, 0.2, -0.9]) / np.linalg.norm([0.3, 0.2, -0.9])
    far = base + 5.0 * direction  # 5 m from the base; the arm reaches under 1 m
    r = solve_ik(exact, far)
    assert not r.converged
    reached = exact.predict(r.actions)[exact.end_effector][:3, 3]
    # stretched towards the target: at least 4 m short, not more than the reach
    assert 4.0 < r.error_t < 5.0
    assert r.error_t == pytest.approx(np.linalg.norm(reached - far), abs=1e-9)
    assert np.dot(reached - base, direction) > 0.5


def test_joint_limits_are_respected(exact: BodySchema) -> None:
    tight = {j: (-0.2, 0.2) for j in exact.joints}
    q = configurations(exact, 1, 4)[0]
    target = exact.predict(q)[exact.end_effector][:3, 3]
    r = solve_ik(exact, target, limits=tight)
    for v in r.actions.values():
        assert -0.2 - 1e-12 <= v <= 0.2 + 1e-12
    if not r.converged:
        assert r.at_limit


def test_refuses_a_schema_without_a_valid_tree(exact: BodySchema) -> None:
    broken = BodySchema(exact.root, exact.joints, exact.edges, end_effector=exact.end_effector, valid=False)
    with pytest.raises(BodySchemaError, match="not valid"):
        solve_ik(broken, [0.0, 0.0, 1.0])


def test_bad_targets_and_names(exact: BodySchema) -> None:
    with pytest.raises(BodySchemaError, match=r"position \(3,\) or a pose"):
        solve_ik(exact, [0.0, 1.0])
    with pytest.raises(BodySchemaError, match="must be finite"):
        solve_ik(exact, [0.0, float("nan"), 1.0])
    with pytest.raises(BodySchemaError, match="start angles must be finite"):
        solve_ik(exact, [0.0, 0.0, 1.0], start={exact.joints[0]: float("nan")})
    with pytest.raises(BodySchemaError, match="no part 'gripper'"):
        solve_ik(exact, [0.0, 0.0, 1.0], part="gripper")
    with pytest.raises(BodySchemaError, match="unknown action 'elbow'"):
        solve_ik(exact, [0.0, 0.0, 1.0], start={"elbow": 0.1})
    with pytest.raises(BodySchemaError, match="tolerances"):
        IKParams(tol_t=0.0)


@pytest.mark.slow
def test_learned_schema_steers_close_to_the_true_arm(sturm4_log: Path, exact: BodySchema, tmp_path: Path) -> None:
    ex = extract(sturm4_log)
    ds = dataset_from_tables(ex.observations, ex.actions, ex.summary.parts)
    learned = schema_from_candidates(fit_candidates(ds, FitParams()), ds)
    assert learned.joint_ranges is not None
    errors = []
    for q in configurations(learned, 10, 5):
        target = exact.predict(q)[exact.end_effector][:3, 3]
        r = solve_ik(learned, target)
        assert r.converged
        # where the true arm goes with the learned schema's angles
        errors.append(np.linalg.norm(exact.predict(r.actions)[exact.end_effector][:3, 3] - target))
    assert np.median(errors) < 0.02, errors


def test_control_cli(sturm4_log: Path, tmp_path: Path) -> None:
    run_analytic(sturm4_log, tmp_path / "eng")
    exact = load_schema(tmp_path / "eng")
    target = exact.predict(configurations(exact, 1, 6)[0])["hand"][:3, 3]
    runner = CliRunner()
    res = runner.invoke(cli, ["control", str(tmp_path / "eng"), "--target", *map(str, target), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["converged"] and doc["part"] == "hand" and set(doc["actions"]) == set(exact.joints)
    res = runner.invoke(cli, ["control", str(tmp_path / "eng"), "--target", "0", "0", "1", "--start", "elbow"])
    assert res.exit_code != 0 and "JOINT=RADIANS" in str(res.exception) + res.output
    # out of reach: the closest pose is printed, and the exit code says it is not the target
    far = [str(v) for v in target + np.array([5.0, 5.0, 0.0])]
    res = runner.invoke(cli, ["control", str(tmp_path / "eng"), "--target", *far])
    assert res.exit_code == 1 and "NOT reached" in res.stderr and "--allow-miss" in res.stderr
    assert len(res.stdout.splitlines()) == len(exact.joints)
    res = runner.invoke(cli, ["control", str(tmp_path / "eng"), "--target", *far, "--allow-miss", "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["converged"] is False


@pytest.mark.slow
def test_control_cli_errors_are_one_line(tmp_path: Path) -> None:
    import subprocess
    import sys

    exe = Path(sys.executable).with_name("pipeline")
    res = subprocess.run([str(exe), "control", str(tmp_path / "nowhere"), "--target", "0", "0", "1"],
                         capture_output=True, text=True)
    assert res.returncode == 1
    assert res.stderr.strip().count("\n") == 0 and "no such directory" in res.stderr
    (tmp_path / "empty").mkdir()
    res = subprocess.run([str(exe), "control", str(tmp_path / "empty"), "--target", "0", "0", "1"],
                         capture_output=True, text=True)
    assert res.returncode == 1 and "neither schema.json nor monitor.json" in res.stderr
    (tmp_path / "empty" / "schema.json").write_text("{}")
    res = subprocess.run([str(exe), "control", str(tmp_path / "empty"), "--target", "0", "0", "1"],
                         capture_output=True, text=True)
    assert res.returncode == 1 and "schema.json: no key 'root'" in res.stderr, res.stderr
    for args, message in ((["--orientation", "0", "0", "0", "0"], "non-zero quaternion"),
                          (["--start", "elbow_pitch=nan"], "finite angle")):
        res = subprocess.run([str(exe), "control", str(tmp_path / "empty"), "--target", "0", "0", "1", *args],
                             capture_output=True, text=True)
        # a bad option value is a usage error (exit 2), as click reports them
        assert res.returncode == 2 and message in res.stderr and "Traceback" not in res.stderr, res.stderr
