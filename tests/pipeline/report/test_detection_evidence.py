"""Every detection explained: the report draws, for each detection, the statistic its test judged
above the threshold it was judged by, and the timeline's columns agree with the decisions."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from pipeline.report.build import detection_panels
from pipeline.report.figures import axis_top
from pipeline.stages.report import load_run


def _check_run(run_dir: Path, n_events: int | None = None) -> None:
    run = load_run(run_dir)
    assert run.events and (n_events is None or len(run.events) == n_events)
    panels = detection_panels(run)
    assert {p.title.split(":")[0] for p in panels} == {
        f"event {e['index']} ({e['trigger']}, step {e['detected_step']})" for e in run.events}
    for e in run.events:
        mine = [p for p in panels if p.title.startswith(f"event {e['index']} ")]
        # at the step the edge was found failing, a drawn statistic at or above its drawn threshold
        # (a switch may have fired on its third CUSUM, of the two ratios summed, at the same threshold)
        assert any(p.at == p.steps[-1] and (p.statistic_t[-1] >= p.threshold_t or p.statistic_r[-1] >= p.threshold_r
                                            or (math.isfinite(p.at_joint) and p.at_joint >= p.threshold_t))
                   for p in mine), (e, [(p.at_t, p.at_r, p.at_joint, p.threshold_t, p.threshold_r) for p in mine])
        for p in mine:  # and the axes show the threshold and the value
            for values, limit, at in ((p.statistic_t, p.threshold_t, p.at_t), (p.statistic_r, p.threshold_r, p.at_r)):
                top = axis_top(values, limit, at)
                assert math.isfinite(limit) and 0 < limit < top and (not math.isfinite(at) or at < top)
    summary = json.loads((run_dir / "summary.json").read_text())
    test = summary["test"]
    trees = json.loads((run_dir / "trees.json").read_text())
    assert trees["test"] == test
    # provenance names the thresholds in force, not the parameters' defaults
    assert summary["provenance"]["params"]["theta_t"] == pytest.approx(test["theta_t_m"])
    assert isinstance(summary["ground_truth"]["false_detections"], int)
    for row_valid, edges in zip(run.timeline["tree_valid"], run.edges):
        for edge in edges or []:
            crossed = edge["statistic_t"] >= edge["threshold_t"] or edge["statistic_r"] >= edge["threshold_r"]
            if test["test"] == "cusum":
                assert edge["threshold_t"] == pytest.approx(test["cusum_threshold"])
                assert not (crossed and edge["valid"]), edge  # an edge over its threshold is invalid
            assert not (row_valid and not edge["valid"]), edge  # a valid tree has only valid edges
    for m in summary["ground_truth"]["matched"]:
        if m["recovered_step"] is not None:
            assert m["recovery_time"] == m["recovered_step"] - m["step"] >= m["delay"]


def test_each_detection_of_a_run_is_drawn_above_its_threshold(blocked_run: Path) -> None:
    _check_run(blocked_run)


@pytest.mark.slow  # a replay of its own (seconds)
def test_the_window_test_explains_its_detections_too(blocked_log: Path, tmp_path: Path) -> None:
    from tests.pipeline.report.runs import detect

    run = detect(blocked_log, tmp_path / "window", "--test", "window", "--no-report")
    test = json.loads((run / "summary.json").read_text())["test"]
    assert test["test"] == "window"
    _check_run(run)
    # the paper's rule: a missing valid tree is a body change after d_test steps without one
    waits = [e["detected_step"] - e["first_invalid_step"] + 1 for e in load_run(run).events
             if e["trigger"] == "no-valid-tree" and e.get("first_invalid_step") is not None]
    assert waits and all(w == test["d_test"] for w in waits), waits
