from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from pipeline.cli.main import cli
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.extracted import read_extracted, write_extracted
from pipeline.io.schemas import load_schema
from pipeline.learn.candidates import FitParams
from pipeline.monitor import MonitorParams
from pipeline.stages.detect import run_detect
from pipeline.stages.extract import extract
from pipeline.stages.fit import run_fit
from pipeline.stages.metrics import (
    curves_from_timeline,
    detection_figures,
    evaluation_rows,
    plot_tables,
    prediction_figures,
    run_metrics,
    skipped_benchmark,
    structure_figures,
)
from pipeline.stages.select import run_select
from tests.helpers import record_log

#: the whole module is slow (real logs recorded and replayed, clusters started): make test runs it, test-quick not
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A fast-mode blocked-joint log taken through extract, fit (first 100 steps), select and detect."""
    root = tmp_path_factory.mktemp("metrics")
    log = root / "blocked.mcap"
    record_log(log, arm="sturm4", scenario="blocked-joint", steps=200, seed=1, noise_mm=5.0, noise_deg=1.0,
               dropout=0.1, teleport=True)
    ex = root / "extracted"
    write_extracted(extract(log), ex)
    models = root / "models"
    run_fit(ex, models, FitParams(learn_steps=100, theta_auto=True))
    run_select(models)
    out = root / "report"
    run_detect(log, out, MonitorParams(theta_auto=True), cache_root=root / "cache")
    return {"log": log, "extracted": ex, "models": models, "run": out}


@pytest.mark.slow
def test_metrics_of_a_blocked_joint_run(run: dict[str, Path]) -> None:
    m = run_metrics(run["run"], log=run["log"], model_dir=run["models"], extract_dir=run["extracted"])
    assert json.loads((run["run"] / "metrics.json").read_text()) == m
    assert m["structure"] == {"found": True, "mismatched_pairs": 0}
    p = m["prediction"]
    # 5 mm per axis is about 8 mm of 3D error per observation; the schema predicts about as well
    assert 4.0 < p["observation_noise_mm"] < 15.0
    assert 0.0 < p["error_mm"] < 30.0
    d = m["detection"]
    assert d["false_detections"] == 0
    assert 0 < d["fault_100"]["delay"] <= 15 + 15  # the rule needs d_test invalid steps
    assert d["fault_100"]["recovery_time"] >= d["fault_100"]["delay"]
    assert 0.0 < m["monitor"]["valid_tree_fraction"] < 1.0 and m["monitor"]["models_held_max"] >= 4


def test_plot_csvs_hold_the_timeline(run: dict[str, Path]) -> None:
    run_metrics(run["run"], log=run["log"], model_dir=run["models"], extract_dir=run["extracted"])
    timeline = pq.read_table(run["run"] / "timeline.parquet")
    with open(run["run"] / "plots" / "models_held.csv") as f:
        held = list(csv.DictReader(f))
    assert [int(r["step"]) for r in held] == timeline.column("step").to_pylist()
    assert [int(r["models_held"]) for r in held] == timeline.column("n_models").to_pylist()
    with open(run["run"] / "plots" / "end_effector_error.csv") as f:
        ee = list(csv.DictReader(f))
    errors = timeline.column("end_effector_error_t").to_numpy(zero_copy_only=False)
    assert len(ee) == int(np.isfinite(errors).sum()) > 0  # the learning steps have no prediction
    first = int(ee[0]["step"])
    assert float(ee[0]["end_effector_error_mm"]) == pytest.approx(errors[first] * 1e3, abs=1e-3)


def test_wrong_structure_is_reported(run: dict[str, Path]) -> None:
    schema = load_schema(run["models"])
    truth = L.LogReader(run["log"]).header().json_attachment(C.ATTACHMENT_GROUND_TRUTH)
    assert structure_figures(schema, truth)["found"] is True
    # move a part to the root's side of its first joint: every pair across that joint now disagrees
    part = schema.end_effector
    truth["parts"][part]["joints_to_root"] = truth["parts"][part]["joints_to_root"][1:]
    figures = structure_figures(schema, truth)
    assert figures["found"] is False and figures["mismatched_pairs"] >= 1
    assert structure_figures(schema, None) == {"found": None, "mismatched_pairs": None}


def test_evaluation_rows_leave_out_training_and_faulty_steps() -> None:
    rows = evaluation_rows(20, learn_steps=10, test_every=5, healthy_until=15)
    assert np.flatnonzero(rows).tolist() == [4, 9, 10, 11, 12, 13, 14]
    assert np.flatnonzero(evaluation_rows(10, learn_steps=None, test_every=5, healthy_until=None)).tolist() == [4, 9]


def test_no_evaluation_rows_no_prediction_error(run: dict[str, Path]) -> None:
    ds, _ = read_extracted(run["extracted"])
    none = np.zeros(len(ds.steps), dtype=bool)
    assert prediction_figures(load_schema(run["models"]), ds, none, None) == {"error_mm": None,
                                                                                 "observation_noise_mm": None}


def test_detection_figures_per_event_and_false_detections() -> None:
    doc = {"events": [{}, {}], "ground_truth": {"false_detections": 1, "matched": [
        {"step": 100, "action": "fault", "delay": 18, "recovery_time": 25},
        {"step": 200, "action": "repair", "delay": None, "recovery_time": 0},
        {"step": 300, "action": "fault", "delay": None, "recovery_time": None}]}}
    assert detection_figures(doc) == {"false_detections": 1, "fault_100": {"delay": 18, "recovery_time": 25},
                                      "repair_200": {"delay": None, "recovery_time": 0},
                                      "fault_300": {"delay": None, "recovery_time": None}}
    # a fault-free log: every detection is a false one
    assert detection_figures({"events": [{}, {}, {}], "ground_truth": None}) == {"false_detections": 3}


def test_plot_tables_skip_steps_without_error(run: dict[str, Path]) -> None:
    curves = curves_from_timeline(pq.read_table(run["run"] / "timeline.parquet"))
    curves.end_effector_error_mm[:] = np.nan
    tables = plot_tables(curves)
    assert tables["end_effector_error.csv"] == "step,end_effector_error_mm\n"


def test_metrics_cli_one_line_summary_and_missing_run(run: dict[str, Path], tmp_path: Path) -> None:
    args = ["--log", str(run["log"]), "--model", str(run["models"]), "--extracted", str(run["extracted"])]
    out = tmp_path / "m.json"
    res = CliRunner().invoke(cli, ["metrics", str(run["run"]), *args, "-o", str(out), "--plots", str(tmp_path / "p")])
    assert res.exit_code == 0, res.output
    assert "structure found" in res.stderr and json.loads(out.read_text())["structure"]["found"] is True
    assert (tmp_path / "p" / "end_effector_error.csv").is_file()
    res = CliRunner().invoke(cli, ["metrics", str(tmp_path / "nothing"), *args], standalone_mode=False)
    assert "holds no events.json; run `pipeline detect" in str(res.exception)


def test_skipped_benchmark_follows_the_result_contract(tmp_path: Path) -> None:
    out = tmp_path / "b" / "table1.json"
    res = CliRunner().invoke(cli, ["benchmark-skipped", "table1", "-o", str(out), "--title", "Table 1",
                                   "--command", "python benchmarks/table1_detect.py",
                                   "--flag", "benchmarks.table1.run"])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc == skipped_benchmark("table1", title="Table 1", command="python benchmarks/table1_detect.py",
                                    flag="benchmarks.table1.run")
    assert set(doc) == {"format", "format_version", "name", "title", "command", "columns", "rows", "notes"} \
        and doc["rows"] == []
    assert "benchmarks.table1.run is false" in doc["notes"][0]
