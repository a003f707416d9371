"""Parts seen as positions only (NaN quaternions, points, a motion-capture CSV): translation-only
models, hung as leaves from parts whose orientation is observed; the structure is still exact."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest

from pipeline.errors import BodySchemaError, ConfigError, InputFileError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.extracted import read_extracted, write_extracted
from pipeline.io.importers import import_csv
from pipeline.learn.dataset import dataset_from_tables
from pipeline.perception.extraction import ExtractParams
from pipeline.stages.extract import extract
from pipeline.transforms import CAMERA_FRAME
from tests.helpers import load, record_log, run_main
from tests.pipeline.stages.test_marker_parts import joint_mismatches


def drop_orientations(src: Path, dst: Path, parts: set[str] | None) -> None:
    """Copy a fast-mode log's commands, observed and true poses, with NaN quaternions for `parts` (all:
    None) in the observed ones."""
    with L.LogWriter(dst) as w:
        for m in L.LogReader(src).messages([C.TOPIC_COMMAND, C.TOPIC_OBSERVED, C.TOPIC_GROUND_TRUTH]):
            if m.topic == C.TOPIC_COMMAND:
                w.write(m.topic, C.TYPE_JOINT_STATE, {"header": L.header(m.log_time_ns), "name": list(m.message.name),
                                                      "position": list(m.message.position), "velocity": [],
                                                      "effort": []}, m.log_time_ns)
                continue
            transforms = []
            for t in m.message.transforms:
                r, tr = t.transform.rotation, t.transform.translation
                rotation = {"x": r.x, "y": r.y, "z": r.z, "w": r.w}
                if m.topic == C.TOPIC_OBSERVED and (parts is None or t.child_frame_id in parts):
                    rotation = dict.fromkeys("xyzw", math.nan)
                transforms.append({"header": L.header(m.log_time_ns, CAMERA_FRAME), "child_frame_id": t.child_frame_id,
                                   "transform": {"translation": {"x": tr.x, "y": tr.y, "z": tr.z},
                                                 "rotation": rotation}})
            w.write(m.topic, C.TYPE_TF, {"transforms": transforms}, m.log_time_ns)


def learn(tmp_path: Path, log: Path) -> dict:
    ex, m = tmp_path / "ex", tmp_path / "m"
    out = run_main(["extract", str(log), "-o", str(ex)])
    assert out.exit_code == 0, out.output
    out = run_main(["fit", str(ex), "-o", str(m), "--theta", "auto", "--json"])
    assert out.exit_code == 0, out.output
    fit = json.loads(out.stdout)
    out = run_main(["select", str(m), "--json"])
    assert out.exit_code == 0, out.output
    return {"fit": fit, "schema": json.loads(out.stdout)}


def check_structure(doc: dict, arm: str, workdir: Path, position_only: set[str]) -> None:
    model = load(arm, workdir)
    link_of = {f.part: i for i, f in enumerate(model.fiducials)} | {CAMERA_FRAME: 0}
    if arm == "sturm2":  # two markers on the base, then one per link
        link_of = {"trunk": 0, "shoulder": 0, "upper_arm": 1, "lower_arm": 2, "gripper": 2, CAMERA_FRAME: 0}
    edges = [(e["parent"], e["child"], tuple(e["actions"])) for e in doc["edges"]]
    assert len(edges) == len(model.fiducials) and joint_mismatches(edges, link_of, model.commanded_joints) == []
    # a position-only part is a leaf, fitted in its parent's frame (never inverted), its edge translation-only
    for e in doc["edges"]:
        assert e["translation_only"] == (e["child"] in position_only)
        assert e["parent"] not in position_only
        if e["child"] in position_only:
            assert not e["model"]["inverted"] and e["error_r"] is None
    # the check can fail: the same edges against a wrong link of one part
    wrong = dict(link_of, **{doc["edges"][-1]["child"]: 0})
    assert joint_mismatches(edges, wrong, model.commanded_joints)


@pytest.mark.slow
def test_a_fast_log_with_some_orientations_dropped_learns_the_structure(tmp_path: Path, arm_workdir: Path) -> None:
    full = tmp_path / "full.mcap"
    record_log(full, arm="sturm6", steps=150, seed=3, noise_mm=5.0, noise_deg=2.0, dropout=0.1, teleport=True)
    # the base, the upper arm, the hand and the tool seen as points: each hangs from an oriented neighbour,
    # the tool from the wrist across two joints
    dropped = {"base", "upper_arm", "hand", "tool"}
    log = tmp_path / "points.mcap"
    drop_orientations(full, log, dropped)
    result = learn(tmp_path, log)
    assert set(result["fit"]["position_only"]) == dropped
    assert result["fit"]["noise_estimate"]["rotation_rms_3d_rad"] > 0
    doc = result["schema"]
    check_structure(doc, "sturm6", arm_workdir, dropped)
    tool = next(e for e in doc["edges"] if e["child"] == "tool")
    assert (tool["parent"], tool["actions"]) == ("wrist", ["wrist_pitch", "tool_roll"])
    # 5 mm per axis: the threshold is about 3 sigma of one observation's 3D error (8.7 mm), not a guess
    assert 0.02 < result["fit"]["theta_t_m"] < 0.05
    # detect monitors 6D observations: one line, not a traceback
    out = run_main(["detect", str(tmp_path / "ex"), "-o", str(tmp_path / "run")])
    assert out.exit_code == 1 and "seen as positions only" in out.output and out.output.count("\n") == 1


@pytest.mark.slow
def test_a_fast_log_of_positions_only_learns_the_structure(tmp_path: Path, arm_workdir: Path) -> None:
    full = tmp_path / "full.mcap"
    record_log(full, arm="sturm2", steps=120, seed=3, noise_mm=5.0, dropout=0.1, teleport=True)
    log = tmp_path / "points.mcap"
    drop_orientations(full, log, None)
    result = learn(tmp_path, log)
    parts = {"trunk", "shoulder", "upper_arm", "lower_arm", "gripper"}
    assert set(result["fit"]["position_only"]) == parts
    assert result["fit"]["noise_estimate"]["rotation_rms_3d_rad"] is None
    doc = result["schema"]
    assert {e["parent"] for e in doc["edges"]} == {CAMERA_FRAME}  # every part hangs from the camera
    check_structure(doc, "sturm2", arm_workdir, parts)
    obs = pd.read_parquet(tmp_path / "ex" / "observations.parquet")
    assert obs[["qx", "qy", "qz", "qw"]].isna().all().all() and np.isfinite(obs[["tx", "ty", "tz"]]).all().all()
    summary = json.loads((tmp_path / "ex" / "summary.json").read_text())
    assert summary["error_vs_ground_truth"]["rotation_deg"] is None
    assert 5 < summary["error_vs_ground_truth"]["translation_mm"]["median"] < 12  # 1.54 sigma of 5 mm


def write_csv(path: Path, rng: np.random.Generator, n: int = 90, *, header: bool = True, unit: float = 1.0,
              gaps: bool = True) -> None:
    """A two-joint planar arm seen by motion capture: a marker on the base, one per link (positions in
    the capture's frame), some unseen (empty cells)."""
    q = rng.uniform(-1.2, 1.2, (n, 2))
    elbow = np.stack([0.3 * np.cos(q[:, 0]), 0.3 * np.sin(q[:, 0]), np.full(n, 0.8)], axis=1)
    hand = elbow + np.stack([0.25 * np.cos(q.sum(1)), 0.25 * np.sin(q.sum(1)), np.zeros(n)], axis=1)
    base = np.tile([0.05, -0.1, 0.8], (n, 1))
    markers = [m + rng.normal(0, 0.002, m.shape) for m in (base, elbow, hand)]
    lines = ["t,shoulder,elbow,base_x,base_y,base_z,link1_x,link1_y,link1_z,hand_x,hand_y,hand_z"] if header else []
    for i in range(n):
        cells = [f"{0.1 * i:.2f}", *(f"{v:.6f}" for v in q[i])]
        for k, m in enumerate(markers):
            seen = not (gaps and (i + k) % 11 == 0)
            cells += [f"{v * unit:.6f}" if seen else "" for v in m[i]]
        lines.append(",".join(cells))
    path.write_text("\n".join(lines) + "\n")


def test_csv_positions_import_as_several_parts_and_learn(tmp_path: Path) -> None:
    csv = tmp_path / "mocap.csv"
    write_csv(csv, np.random.default_rng(0))
    out = run_main(["import-measurements", str(csv), "-o", str(tmp_path / "ex"), "--time-column", "t", "--json"])
    assert out.exit_code == 0, out.output
    summary = json.loads(out.stdout)
    assert summary["joints"] == ["shoulder", "elbow"] and summary["parts"] == ["base", "link1", "hand"]
    assert 0.85 < summary["detection_rate"]["hand"] < 0.95  # the empty cells are unseen, not zeros
    ds, _ = read_extracted(tmp_path / "ex")
    assert ds.position_only_parts == ["base", "link1", "hand"]
    assert ds.steps.tolist() == list(range(90))
    obs = pd.read_parquet(tmp_path / "ex" / "observations.parquet")
    assert obs["t_ns"].iloc[-1] == 8_900_000_000 and obs[["qx", "qy", "qz", "qw"]].isna().all().all()
    out = run_main(["fit", str(tmp_path / "ex"), "-o", str(tmp_path / "m"), "--theta-t", "0.01"])
    assert out.exit_code == 0, out.output
    out = run_main(["select", str(tmp_path / "m"), "--json"])
    assert out.exit_code == 0, out.output
    edges = {e["child"]: (e["parent"], e["actions"]) for e in json.loads(out.stdout)["edges"]}
    assert edges == {"base": (CAMERA_FRAME, []), "link1": (CAMERA_FRAME, ["shoulder"]),
                     "hand": (CAMERA_FRAME, ["shoulder", "elbow"])}


def test_csv_without_header_with_options(tmp_path: Path) -> None:
    csv = tmp_path / "plain.txt"
    write_csv(csv, np.random.default_rng(1), n=20, header=False, unit=1000.0, gaps=False)
    with pytest.raises(ConfigError, match=r"has no header: give --joints N"):
        import_csv(csv)
    result = import_csv(csv, joints=3, unit="mm")  # the time column read as a joint: 3 + 9 columns
    assert result.summary.joints == ["joint_1", "joint_2", "joint_3"] and result.summary.parts == [
        "marker_1", "marker_2", "marker_3"]
    result = import_csv(csv, joints=2, time_column="1", unit="mm", parts=["b", "l", "h"])
    obs = result.observations.to_pandas()
    assert result.summary.parts == ["b", "l", "h"] and len(obs) == 60
    assert obs[obs.part == "b"]["tz"].round(2).eq(0.8).all()  # millimetres to metres
    write_extracted(result, tmp_path / "ex")


@pytest.mark.parametrize(("text", "options", "match"), [
    ("a,b_x,b_y,b_z\n1,2,3,nan_\n", {}, r"row 2, column 'b_z': 'nan_' is not a number"),
    ("a,b_x,b_y,b_z\nnan,2,3,4\n", {}, r"row 2: joint a is not a finite number"),
    ("a,b_x,b_y,b_z\n1,2,3\n", {}, r"row 2 has 3 columns, the first row 4"),
    ("a,b_x,b_y,b_z\n1,2,,4\n", {}, r"row 2: marker b has 2 of its x, y, z"),
    ("a,b,c,d\n1,2,3,4\n", {}, r"no columns named like <marker>_x"),
    ("a,b_x,b_y,b_z\n1,2,3,4\n", {"joints": 2}, r"4 value columns cannot be 2 joint\(s\)"),
    ("a,b_x,b_y,b_z\n1,2,3,4\n", {"time_column": "t"}, r"--time-column 't' is neither a column"),
    ("a,b_x,b_y,b_z\n1,2,3,4\n", {"unit": "inch"}, r"--unit must be one of m, cm, mm"),
    ("a,b_x,b_y,b_z\n1,2000,3,4\n", {}, r"lies 2e\+03 m from the origin; are the positions in m\? \(--unit\)"),
    ("t,a,b_x,b_y,b_z\n1,1,2,3,4\n1,1,2,3,4\n", {"time_column": "t"}, r"row 3: time 1.0 is not finite or does not"),
    ("step,b_x,b_y,b_z\n1,2,3,4\n", {}, r"joint name 'step' is empty or reserved"),
])
def test_csv_errors_name_row_and_column(tmp_path: Path, text: str, options: dict, match: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises((InputFileError, ConfigError), match=match):
        import_csv(path, **options)


def test_import_cli_errors_are_one_line(tmp_path: Path) -> None:
    missing = run_main(["import-measurements", str(tmp_path / "none.csv"), "-o", str(tmp_path / "x")])
    assert missing.exit_code == 1 and missing.output == f"pipeline: error: {tmp_path / 'none.csv'}: no such CSV file\n"
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b_x,b_y,b_z\nnan,2,3,4\n")
    out = run_main(["import-measurements", str(bad), "-o", str(tmp_path / "x")])
    assert out.exit_code == 1 and out.output.startswith("pipeline: error: ") and out.output.count("\n") == 1
    yaml_file = tmp_path / "m.yaml"
    yaml_file.write_text("{}\n")
    out = run_main(["import-measurements", str(yaml_file), "-o", str(tmp_path / "x"), "--joints", "2"])
    assert out.exit_code == 2 and "--joints is an option of the CSV form" in out.output
    out = run_main(["import-measurements", str(bad), "-o", str(tmp_path / "x"), "--unit", "inch"])
    assert out.exit_code == 2


def test_points_and_partial_quaternions(tmp_path: Path) -> None:
    log = tmp_path / "points.mcap"
    with L.LogWriter(log) as w:
        for k in range(12):
            t = (k + 1) * 10**9
            w.write(C.TOPIC_COMMAND, C.TYPE_JOINT_STATE, {"header": L.header(t), "name": ["j"], "position": [0.1 * k],
                                                          "velocity": [], "effort": []}, t)
            w.write("/mocap/tip", "geometry_msgs/msg/PointStamped",
                    {"header": L.header(t, CAMERA_FRAME), "point": {"x": 0.1 * k, "y": 0.0, "z": 1.0}}, t)
    result = extract(log, ExtractParams(observed_topic="/mocap/tip"))
    obs = result.observations.to_pandas()
    assert result.summary.parts == ["tip"] and len(obs) == 12 and obs["qw"].isna().all()
    np.testing.assert_allclose(obs["tx"], 0.1 * np.arange(12))
    # a quaternion that is NaN in part is no position-only observation but a broken one
    table = result.observations.to_pandas()
    table.loc[0, "qx"] = 1.0
    with pytest.raises(BodySchemaError, match=r"all four quaternion components NaN"):
        dataset_from_tables(pa.Table.from_pandas(table, schema=C.OBSERVATIONS), result.actions)
