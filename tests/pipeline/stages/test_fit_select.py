from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from pipeline.cli.main import cli
from pipeline.errors import InputFileError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.extracted import write_extracted
from pipeline.io.schemas import load_schema
from pipeline.learn.candidates import FitParams
from pipeline.learn.evaluate import structure_mismatches
from pipeline.learn.schema import AnalyticModel, BodySchema, ModelKind, SchemaEdge
from pipeline.learn.structure import NoValidTreeError
from pipeline.stages.extract import extract
from pipeline.stages.fit import run_fit
from pipeline.stages.select import run_select
from pipeline.transforms import CAMERA_FRAME
from tests.helpers import record_log, strip_ground_truth


def _learn(log: Path, work: Path, params: FitParams | None = None) -> tuple[Path, dict]:
    params = params or FitParams()
    ex, models = work / "extracted", work / "models"
    write_extracted(extract(log), ex)
    run_fit(ex, models, params)
    return models, run_select(models).model_dump(mode="json")


@pytest.mark.slow
@pytest.mark.parametrize("arm", ["sturm2", "sturm6"])
def test_structure_from_scratch_at_paper_noise(tmp_path: Path, arm: str) -> None:
    log = tmp_path / "babble.mcap"
    record_log(log, arm=arm, steps=200, seed=11, noise_mm=44 / 3**0.5, noise_deg=15 / 3**0.5, dropout=0.1,
               teleport=True)
    models, doc = _learn(log, tmp_path)
    schema = load_schema(models)
    truth = L.LogReader(log).header().json_attachment(C.ATTACHMENT_GROUND_TRUTH)
    # for every pair of parts, the actions on the tree path are the joints really between them
    assert structure_mismatches(schema, truth) == []
    assert doc["root"] == CAMERA_FRAME and len(doc["edges"]) == len(schema.parts) - 1
    assert doc["end_effector"] == {"sturm2": "gripper", "sturm6": "tool"}[arm]
    assert any("moves with" in s for s in doc["structure"])
    assert doc["provenance"]["upstream"][0]["upstream"][0]["input_sha256"]  # select -> fit -> extract: the log


@pytest.mark.slow
def test_a_joint_hidden_behind_a_wide_one_at_high_noise_still_gets_its_chain(tmp_path: Path) -> None:
    # xArm6, seed 6, 100 steps at the paper's noise: the elbow (joint3) explained link2 -> link4 "within
    # three sigmas" alone, so the right [joint3, joint4] chain was never fitted and no tree was valid
    import tempfile

    from recorder.arms import load_arm
    from recorder.babble import RecordSettings, record
    from recorder.scenarios import load_scenario

    log = tmp_path / "babble.mcap"
    with tempfile.TemporaryDirectory() as work:
        arm = load_arm("pybullet_data:xarm/xarm6_robot.urdf", fiducials="auto", workdir=Path(work))
        record(arm, load_scenario("babble", arm), RecordSettings(steps=100, seed=6, noise_mm=44 / 3**0.5,
                                                                 noise_deg=15 / 3**0.5, dropout=0.1, teleport=True), log)
    models, _ = _learn(log, tmp_path)
    rows = pq.read_table(models / "candidates.parquet").to_pylist()
    chain = next(r for r in rows if {r["part_a"], r["part_b"]} == {"part0_link2", "part1_link4"}
                 and list(r["actions"]) == ["joint3", "joint4"])
    assert chain["kind"] == "kinematic" and chain["valid"]
    truth = L.LogReader(log).header().json_attachment(C.ATTACHMENT_GROUND_TRUTH)
    assert structure_mismatches(load_schema(models), truth) == []


@pytest.mark.slow
def test_learned_schema_predicts_held_out_poses(tmp_path: Path) -> None:
    log = tmp_path / "clean.mcap"
    record_log(log, arm="sturm2", steps=120, seed=3, noise_mm=2.0, noise_deg=0.5, teleport=True)
    models, doc = _learn(log, tmp_path, FitParams(theta_t=0.02, theta_r_deg=5))
    schema = load_schema(models)
    obs = pq.read_table(tmp_path / "extracted" / "observations.parquet").to_pandas()
    act = pq.read_table(tmp_path / "extracted" / "actions.parquet").to_pandas()
    held_out = act[act.step % 5 == 4]
    pred = schema.predict(held_out[list(schema.joints)].to_numpy(), ["gripper"])["gripper"]
    seen = obs[(obs.part == "gripper") & obs.step.isin(held_out.step)].set_index("step")
    err = [np.linalg.norm(pred[i, :3, 3] - seen.loc[s, ["tx", "ty", "tz"]].to_numpy())
           for i, s in enumerate(held_out.step) if s in seen.index]
    # end-effector prediction on unseen steps near the observation noise (2 mm per axis)
    assert np.median(err) < 0.008


@pytest.mark.slow
def test_no_ground_truth_leaks_into_learning(tmp_path: Path) -> None:
    log, stripped = tmp_path / "full.mcap", tmp_path / "stripped.mcap"
    record_log(log, arm="sturm4", steps=80, seed=2, noise_mm=10.0, noise_deg=3.0, dropout=0.1, teleport=True)
    strip_ground_truth(log, stripped)
    assert C.TOPIC_GROUND_TRUTH not in L.LogReader(stripped).topics()
    a_models, a_doc = _learn(log, tmp_path / "a")
    b_models, b_doc = _learn(stripped, tmp_path / "b")
    assert pq.read_table(a_models / "candidates.parquet").equals(pq.read_table(b_models / "candidates.parquet"))
    assert a_doc["edges"] == b_doc["edges"] and a_doc["structure"] == b_doc["structure"]


def test_all_invalid_is_the_robot_saying_its_model_does_not_fit(tmp_path: Path) -> None:
    log = tmp_path / "noisy.mcap"
    record_log(log, arm="sturm2", steps=60, seed=1, noise_mm=30.0, noise_deg=10.0, teleport=True)
    ex, models = tmp_path / "ex", tmp_path / "m"
    write_extracted(extract(log), ex)
    run_fit(ex, models, FitParams(theta_t=0.005, theta_r_deg=1.0))
    with pytest.raises(NoValidTreeError, match=r"no valid spanning tree.*thresholds 5 mm / 1.0 deg; revisit the thresholds"):
        run_select(models)
    assert not (models / "schema.json").exists()


def test_too_few_steps(tmp_path: Path) -> None:
    log = tmp_path / "short.mcap"
    record_log(log, arm="sturm2", steps=6, seed=1, teleport=True)
    write_extracted(extract(log), tmp_path / "ex")
    with pytest.raises(InputFileError, match=r"6 steps are too few to fit; need at least 10"):
        run_fit(tmp_path / "ex", tmp_path / "m", FitParams())


def test_missing_columns_are_named(tmp_path: Path) -> None:
    log = tmp_path / "x.mcap"
    record_log(log, arm="sturm2", steps=20, seed=1, teleport=True)
    write_extracted(extract(log), tmp_path / "ex")
    table = pq.read_table(tmp_path / "ex" / "observations.parquet").drop_columns(["qw", "tz"])
    pq.write_table(table, tmp_path / "ex" / "observations.parquet")
    with pytest.raises(InputFileError, match=r"observations.parquet lacks column\(s\) tz, qw"):
        run_fit(tmp_path / "ex", tmp_path / "m", FitParams())


@pytest.mark.slow
def test_cli_fit_select_json_and_theta_auto(tmp_path: Path) -> None:
    log = tmp_path / "x.mcap"
    record_log(log, arm="sturm2", steps=100, seed=4, noise_mm=20.0, noise_deg=5.0, teleport=True)
    write_extracted(extract(log), tmp_path / "ex")
    runner = CliRunner()
    res = runner.invoke(cli, ["fit", str(tmp_path / "ex"), "-o", str(tmp_path / "m"), "--theta", "auto", "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    sigma = info["noise_estimate"]["translation_rms_3d_m"]
    # 20 mm per axis on each part: one observation's 3D RMS is sqrt(3) * 20 mm = 35 mm
    assert 0.025 < sigma < 0.050 and math.isclose(info["theta_t_m"], 3 * sigma)
    res = runner.invoke(cli, ["select", str(tmp_path / "m"), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["thresholds"]["theta_t_m"] == info["theta_t_m"]
    cands = pq.read_table(tmp_path / "m" / "candidates.parquet").to_pandas()
    assert len(cands) == 15 * 4  # 6 parts (with the camera) -> 15 pairs, subsets {}, {a}, {b}, {a, b}
    assert {"error_t", "error_r", "error_eq6", "log_q", "valid", "complexity"} <= set(cands.columns)


def test_params_file_unknown_key(tmp_path: Path) -> None:
    p = tmp_path / "params.yaml"
    p.write_text("fit:\n  max_complexty: 1\n")
    res = CliRunner().invoke(cli, ["fit", str(tmp_path), "-o", str(tmp_path / "m"), "--params", str(p)],
                             standalone_mode=False)
    assert "unknown key fit.max_complexty" in str(res.exception)


def test_jacobian_of_a_known_arm() -> None:
    """A planar two-link arm built as an analytic schema: the Jacobian matches the closed form."""
    l1, l2 = 0.4, 0.3
    shift = lambda x: np.array([[1, 0, 0, x], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])  # noqa: E731
    z = np.array([0.0, 0.0, 1.0])
    e1 = SchemaEdge("cam", "upper", ("a1",), ModelKind.ANALYTIC, False, analytic=AnalyticModel((np.eye(4), shift(l1)), (z,)))
    e2 = SchemaEdge("upper", "hand", ("a2",), ModelKind.ANALYTIC, False, analytic=AnalyticModel((np.eye(4), shift(l2)), (z,)))
    schema = BodySchema("cam", ("a1", "a2"), [e1, e2])
    assert schema.end_effector == "hand"
    a = {"a1": 0.3, "a2": -0.7}
    p = schema.predict(a)["hand"][:3, 3]
    expected = [l1 * np.cos(0.3) + l2 * np.cos(-0.4), l1 * np.sin(0.3) + l2 * np.sin(-0.4), 0]
    np.testing.assert_allclose(p, expected, atol=1e-12)
    jac = schema.jacobian(a)
    dx = [-l1 * np.sin(0.3) - l2 * np.sin(-0.4), -l2 * np.sin(-0.4)]
    dy = [l1 * np.cos(0.3) + l2 * np.cos(-0.4), l2 * np.cos(-0.4)]
    np.testing.assert_allclose(jac[0], dx, atol=1e-6)
    np.testing.assert_allclose(jac[1], dy, atol=1e-6)
    np.testing.assert_allclose(jac[5], [1.0, 1.0], atol=1e-6)  # both rotate about z
    assert schema.actions_between("upper", "hand") == {"a2"}


def test_theta_auto_on_noise_free_observations_is_a_clear_error(tmp_path: Path) -> None:
    """Issue 14: `--observe synthetic` without `--noise` recorded exact poses and `fit --theta auto` set
    zero thresholds silently (then a traceback: fit.json requires positive thresholds)."""
    from tests.helpers import run_main

    log = tmp_path / "exact.mcap"
    res = run_main(["record", "--arm", "sturm2", "--steps", "40", "--seed", "3", "--observe", "synthetic",
                    "--motion", "teleport", "-o", str(log)], program="recorder")
    assert res.exit_code == 0 and "records exact poses" in res.stderr
    assert "records exact poses" not in run_main(
        ["record", "--arm", "sturm2", "--steps", "2", "--observe", "synthetic", "--noise", "none", "--motion",
         "teleport", "-o", str(tmp_path / "meant.mcap")], program="recorder").stderr
    assert run_main(["extract", str(log), "-o", str(tmp_path / "ex")]).exit_code == 0
    res = run_main(["fit", str(tmp_path / "ex"), "-o", str(tmp_path / "m"), "--theta", "auto"])
    assert res.exit_code == 1 and res.stderr.count("\n") == 1, res.stderr
    assert "--theta auto cannot set thresholds" in res.stderr and "carry no noise" in res.stderr
    res = run_main(["fit", str(tmp_path / "ex"), "-o", str(tmp_path / "m2")])
    assert res.exit_code == 0 and "0 mm / 0.0 deg" not in res.stderr


@pytest.mark.sim
@pytest.mark.slow
def test_a_mostly_hidden_part_does_not_set_the_noise_estimate(tmp_path: Path) -> None:
    """A cube the arm hides most of the time (the xarm6's once hung inside its wrist: posed in 8 % of
    the frames, the others in 66-78 %) has poses of markers peeking out and a best model of a few
    rows, and --theta auto took that model's error for the noise: 78 mm / 34 deg, not about 28 / 5."""
    import yaml

    from tests.helpers import run_main

    xarm = "pybullet_data:xarm/xarm6_robot.urdf"
    placed = run_main(["placement", xarm, "--configurations", "10"], program="recorder")
    assert placed.exit_code == 0, placed.output
    spec = yaml.safe_load(placed.stdout)
    hidden = next(f for f in spec["fiducials"] if f["link"] == "link6")
    hidden["xyz"], hidden["rpy_deg"] = [0.0, -0.0071, -0.0706], [180.0, 0.0, 180.0]  # inside link5's housing
    (tmp_path / "hidden.yaml").write_text(yaml.safe_dump(spec))
    log = tmp_path / "hidden.mcap"
    res = run_main(["record", "--arm", xarm, "--fiducials", str(tmp_path / "hidden.yaml"), "--steps", "120",
                    "--seed", "16", "--motion", "teleport", "-o", str(log)], program="recorder")
    assert res.exit_code == 0, res.output
    assert run_main(["extract", str(log), "-o", str(tmp_path / "ex")]).exit_code == 0
    res = run_main(["fit", str(tmp_path / "ex"), "-o", str(tmp_path / "m"), "--theta", "auto", "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert info["noise_estimate"]["left_out"] == [hidden["part"]]
    assert info["diagnostics"]["visibility"][hidden["part"]] < 0.2
    assert info["theta_t_m"] < 0.04 and math.degrees(info["theta_r_rad"]) < 10
    warning = [line for line in res.stderr.splitlines() if "left out of the noise estimate" in line]
    assert len(warning) == 1 and warning[0].startswith(f"pipeline: warning: {hidden['part']} seen in under 20 %")


@pytest.mark.slow  # a recording and a fit (about 3 s)
def test_select_refines_from_any_directory_and_says_when_it_cannot(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from tests.helpers import run_main

    log = tmp_path / "babble.mcap"
    record_log(log, arm="sturm2", steps=60, seed=2, noise_mm=2.0, noise_deg=1.0, teleport=True)
    monkeypatch.chdir(tmp_path)
    write_extracted(extract(log), Path("run") / "extracted")
    run_fit(Path("run") / "extracted", Path("run") / "model", FitParams(kinds="kinematic"))  # paths as given: relative
    here = run_select(Path("run") / "model")
    assert here.refinement is not None
    # select run from inside the run directory finds the extraction fit was given (run/extracted)
    monkeypatch.chdir(tmp_path / "run")
    res = run_main(["select", "model"])
    assert res.exit_code == 0 and "did not refine" not in res.stderr, res.stderr
    assert json.loads((tmp_path / "run" / "model" / "schema.json").read_text())["refinement"] == \
        here.model_dump(mode="json")["refinement"]
    # a copy of the fit alone, away from its extraction: it says why the joints are not refined, in one line
    import shutil
    import tempfile

    with tempfile.TemporaryDirectory() as away:
        shutil.copytree(tmp_path / "run" / "model", Path(away) / "model")
        monkeypatch.chdir(away)
        res = run_main(["select", "model"])
        assert res.exit_code == 0
        [line] = [x for x in res.stderr.splitlines() if "did not refine" in x]
        assert "run/extracted" in line and "run select from the directory fit ran in" in line
        monkeypatch.chdir(tmp_path)
