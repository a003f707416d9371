"""`pipeline calibrate` through the command line: real measurements and a recorded log, its schema
read by load_schema, `pipeline control` and `pipeline detect --initial`, and its one-line errors."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.io import contracts as C
from pipeline.io.logs import open_log
from pipeline.io.schemas import load_schema
from pipeline.io.urdf import parse_urdf
from pipeline.transforms import invert
from tests.helpers import record_log, run_main

ROOT = Path(__file__).resolve().parents[3]
MEASUREMENTS = ROOT / "tests" / "data" / "kinematic_calibration" / "measurements.yaml"
POSITIONER = ROOT / "benchmarks" / "data" / "positioner.urdf"


@pytest.mark.slow
def test_positioner_measurements_calibrate_into_a_schema(tmp_path: Path) -> None:
    out = run_main(["calibrate", str(MEASUREMENTS), "--urdf", str(POSITIONER), "--part", "table=target",
                    "-o", str(tmp_path / "cal"), "--folds", "2", "--json"])
    assert out.exit_code == 0, out.output
    doc = C.CalibrationDoc.model_validate(json.loads(out.stdout))
    assert doc.joints == ["joint_1", "joint_2"] and doc.parts == {"target": "table"}
    assert doc.heldout is not None and doc.heldout.calibrated.translation_median < 1e-3  # sub-millimetre
    assert "2-fold held out" in out.stderr and "nominal" in out.stderr
    schema = load_schema(tmp_path / "cal")
    assert schema.end_effector == "target" and schema.joints == ("joint_1", "joint_2")
    calibrated = parse_urdf((tmp_path / "cal" / "calibrated.urdf").read_text())
    assert {"camera_optical", "target"} <= set(calibrated.links)
    # the calibrated URDF's camera and part links give the schema's prediction
    q = np.array([[0.3, 1.0], [-0.2, 4.0]])
    links = calibrated.forward({"joint_1": q[:, 0], "joint_2": q[:, 1]}, ["camera_optical", "target"])
    np.testing.assert_allclose(invert(links["camera_optical"]) @ links["target"], schema.predict(q, ["target"])["target"],
                               atol=1e-9)
    res = run_main(["control", str(tmp_path / "cal"), "--target", "-0.5", "-0.8", "0.9", "--allow-miss"])
    assert res.exit_code == 0, res.output
    assert "joint_1" in res.stdout


@pytest.mark.slow
def test_a_recorded_log_calibrates_and_detect_starts_from_it(tmp_path: Path) -> None:
    log = tmp_path / "s.mcap"
    record_log(log, arm="sturm2", steps=40, seed=3, teleport=True, noise_mm=1.0, noise_deg=0.2)
    header = open_log(log).header()
    urdf = tmp_path / "robot.urdf"
    urdf.write_bytes(header.attachments[C.ATTACHMENT_URDF])
    gt = header.json_attachment(C.ATTACHMENT_GROUND_TRUTH)
    parts = [f"{info['link']}={part}" for part, info in gt["parts"].items()]
    assert run_main(["extract", str(log), "-o", str(tmp_path / "ex")]).exit_code == 0
    args = ["calibrate", str(tmp_path / "ex"), "--urdf", str(urdf), "-o", str(tmp_path / "cal"), "--folds", "2"]
    for p in parts:
        args += ["--part", p]
    out = run_main(args)
    assert out.exit_code == 0, out.output
    assert "held at position 0" in out.stderr  # the arm's hidden deformation joints
    res = run_main(["detect", str(tmp_path / "ex"), "--initial", str(tmp_path / "cal"), "-o", str(tmp_path / "run"),
                    "--no-report"])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["start"] == "initial" and summary["n_events"] == 0


@pytest.mark.slow
def test_learn_steps_leaves_the_steps_after_a_fault_out(tmp_path: Path) -> None:
    # a limb bent at step 100: calibrated across the fault, the fit is poor; on the first 100 steps it is not
    log = tmp_path / "bent.mcap"
    record_log(log, arm="sturm2", scenario="deformed-limb", steps=160, seed=3, teleport=True, noise_mm=1.0,
               noise_deg=0.2)
    header = open_log(log).header()
    urdf = tmp_path / "robot.urdf"
    urdf.write_bytes(header.attachments[C.ATTACHMENT_URDF])
    gt = header.json_attachment(C.ATTACHMENT_GROUND_TRUTH)
    assert run_main(["extract", str(log), "-o", str(tmp_path / "ex")]).exit_code == 0
    args = ["calibrate", str(tmp_path / "ex"), "--urdf", str(urdf), "--folds", "0", "--json"]
    for part, info in gt["parts"].items():
        args += ["--part", f"{info['link']}={part}"]
    docs = {}
    for name, extra in (("all", []), ("first", ["--learn-steps", "100"])):
        out = run_main([*args, "-o", str(tmp_path / name), *extra])
        assert out.exit_code == 0, out.output
        docs[name] = C.CalibrationDoc.model_validate(json.loads(out.stdout))
    assert docs["first"].provenance.params["learn_steps"] == 100
    assert docs["first"].n_observations < docs["all"].n_observations
    assert docs["first"].fit.translation_p95 < 0.5 * docs["all"].fit.translation_p95


def _one_line(args: list[str], match: str, code: int = 1) -> None:
    out = run_main(args)
    assert out.exit_code == code, out.output
    if code == 1:
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("pipeline: error: "), out.stderr
    assert match in out.stderr, out.stderr


def test_calibrate_errors_are_one_line(tmp_path: Path) -> None:
    cal = ["-o", str(tmp_path / "cal")]
    _one_line(["calibrate", str(tmp_path / "none.yaml"), "--urdf", str(POSITIONER), *cal], "no such file")
    _one_line(["calibrate", str(MEASUREMENTS), "--urdf", str(tmp_path / "none.urdf"), *cal], "no such URDF file")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot><link name='a'/>")
    _one_line(["calibrate", str(MEASUREMENTS), "--urdf", str(bad), *cal], "is not valid XML")
    nan = tmp_path / "nan.urdf"
    nan.write_text(POSITIONER.read_text().replace('xyz="0 0 1"', 'xyz="0 0 nan"'))
    _one_line(["calibrate", str(MEASUREMENTS), "--urdf", str(nan), *cal], "is not finite")
    _one_line(["calibrate", str(MEASUREMENTS), "--urdf", str(POSITIONER), "--part", "flange=target", *cal],
              "has no link 'flange'")
    yaml_nan = tmp_path / "m.yaml"
    yaml_nan.write_text(MEASUREMENTS.read_text().replace("x: -0.5325496958762886", "x: .nan", 1))
    _one_line(["calibrate", str(yaml_nan), "--urdf", str(POSITIONER), "--part", "table=target", *cal],
              "non-finite value")
    _one_line(["calibrate", str(MEASUREMENTS), "--urdf", str(POSITIONER), "--part", "table", *cal],
              "expected LINK=PART", code=2)
    _one_line(["calibrate", str(MEASUREMENTS), "--urdf", str(POSITIONER), "--noise-mm", "nan", *cal],
              "is not finite", code=2)


def _positions_csv(path: Path) -> None:
    """The real positioner measurements as a motion-capture CSV: the target's positions, no rotation."""
    import yaml

    data = yaml.safe_load(MEASUREMENTS.read_text())
    rows = ["joint_1,joint_2,target_x,target_y,target_z"]
    for key in sorted(data, key=float):
        e = data[key]
        rows.append(",".join(str(v) for v in [*e["target_joints"], *(e["pose"][k] for k in "xyz")]))
    path.write_text("\n".join(rows) + "\n")


@pytest.mark.slow
def test_positions_only_calibrate_from_points(tmp_path: Path) -> None:
    # the hand-eye step used the (all-NaN) rotations of a position-only part: numpy's LinAlgError
    _positions_csv(tmp_path / "points.csv")
    assert run_main(["import-measurements", str(tmp_path / "points.csv"), "-o", str(tmp_path / "ex")]).exit_code == 0
    out = run_main(["calibrate", str(tmp_path / "ex"), "--urdf", str(POSITIONER), "--part", "table=target",
                    "-o", str(tmp_path / "cal"), "--folds", "2", "--json"])
    assert out.exit_code == 0, out.output
    doc = C.CalibrationDoc.model_validate(json.loads(out.stdout))
    assert doc.heldout is not None and doc.heldout.calibrated.translation_median < 1e-3
    assert doc.heldout.calibrated.rotation_median is None and "positions only" in out.stderr


def test_camera_from_points_refuses_points_on_a_line() -> None:
    from pipeline.errors import BodySchemaError
    from pipeline.learn.calibrate import camera_from_points

    chain = np.tile(np.eye(4), (5, 1, 1))
    chain[:, 0, 3] = np.linspace(0, 1, 5)  # the link slides along x: its points lie on a line
    with pytest.raises(BodySchemaError, match="do not span a plane"):
        camera_from_points([chain.copy()], [chain])
