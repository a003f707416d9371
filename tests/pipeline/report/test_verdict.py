"""The verdict: a run that learned no schema worth believing says so, in summary.json, on the
terminal and in the report, and no report calls a step healthy without ground truth."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli.main import cli
from pipeline.report.build import _frame_caption
from pipeline.report.verdict import describe_verdict, end_effector_spread, judge_run
from pipeline.stages.report import load_run
from tests.helpers import record_log, strip_ground_truth
from tests.pipeline.report.runs import ARGS, NOISE, detect

N = 200
LEARNING = np.arange(N) < 100
SEEN = {"base": 0.9, "column": 0.92, "upper_arm": 0.88, "hand": 0.91}


def judge(**changes: object):  # type: ignore[no-untyped-def]
    """A healthy run of `N` steps (learned on the first 100, valid since, 20 mm end-effector error
    against a 75 mm threshold) with `changes`."""
    args: dict[str, object] = {"learning": LEARNING, "tree_valid": ~LEARNING, "end_effector_error_t":
                               np.where(LEARNING, np.nan, 0.020), "theta_t": 0.075, "visibility": SEEN,
                               "start": "scratch", "learn_steps": 100}
    args.update(changes)
    return judge_run(**args)  # type: ignore[arg-type]


def test_a_healthy_run_is_reliable() -> None:
    v = judge()
    assert v.reliable and v.reasons == [] and v.advice == [] and describe_verdict(v) == ""
    assert v.valid_tree_fraction_after_learning == 1.0 and v.noise_m == pytest.approx(0.025)
    assert v.median_visibility == pytest.approx(0.905)


def test_learning_steps_do_not_count_against_the_tree() -> None:
    # valid on 50 % of all the steps, but on every step the monitor judged
    assert judge().reliable and judge(tree_valid=~LEARNING).valid_tree_fraction_after_learning == 1.0


def test_a_tree_valid_on_fewer_than_half_the_steps_after_learning() -> None:
    valid = ~LEARNING & (np.arange(N) % 10 < 4)  # 40 % of the 100 steps after learning
    v = judge(tree_valid=valid)
    assert not v.reliable and len(v.reasons) == 1
    assert v.reasons[0].startswith("a valid tree held on only 40% of the 100 steps after learning (fewer than 50%)")
    assert "`pipeline detect --learn-steps N` (this run learned from 100)" in v.advice[0]
    assert describe_verdict(v).startswith("no reliable body schema: a valid tree held on only 40%")
    assert judge(tree_valid=~LEARNING & (np.arange(N) % 2 == 0)).reliable  # exactly half is enough


def test_a_monitor_that_never_finished_learning() -> None:
    v = judge(learning=np.ones(N, dtype=bool), tree_valid=np.zeros(N, dtype=bool),
              end_effector_error_t=np.full(N, np.nan))
    assert not v.reliable and v.valid_tree_fraction_after_learning is None
    assert v.reasons == ["the monitor never learned a schema: it was still learning after all 200 steps"]
    why = "--theta auto cannot estimate the noise: every part is moved by more actions than any candidate has"
    v = judge(learning=np.ones(N, dtype=bool), tree_valid=np.zeros(N, dtype=bool),
              end_effector_error_t=np.full(N, np.nan), learning_obstacle=why)
    assert v.reasons == [f"the monitor never learned a schema: it was still learning after all 200 steps ({why})"]


def test_too_few_steps_left_after_learning_to_test_the_schema() -> None:
    late = np.arange(N) < 190  # asked to learn from 100 steps, it found a tree only at step 190
    assert judge(learning=late, tree_valid=~late).reliable  # the window unknown: no rule on it
    v = judge(learning=late, tree_valid=~late, test_window=15)
    assert not v.reliable and v.valid_tree_fraction_after_learning == 1.0
    assert v.reasons == ["the first schema was learned only at step 190 (learning was to take 100): 10 steps were "
                         "left to test it, fewer than the 15-step window"]
    assert v.advice[0].startswith("Give the monitor steps to test its schema: a longer log")
    assert judge(test_window=15).reliable  # 100 steps after learning


def test_an_end_effector_error_above_three_times_the_noise() -> None:
    # theta_t 75 mm stands for 25 mm of noise: 75 mm is the limit, 90 mm is 3.6 times the noise
    assert judge(end_effector_error_t=np.where(LEARNING, np.nan, 0.074)).reliable
    v = judge(end_effector_error_t=np.where(LEARNING, np.nan, 0.090))
    assert not v.reliable
    assert v.reasons == ["the end-effector's median prediction error is 90 mm, 4 times the observation noise of "
                         "25.0 mm the thresholds stand for (more than 3 times)"]


def test_an_end_effector_error_near_how_far_it_moves() -> None:
    # thresholds wide enough to pass anything (a noise estimate from too few steps): the spread still tells
    error = np.where(LEARNING, np.nan, 0.300)
    assert judge(end_effector_error_t=error, theta_t=1.2).reliable  # the spread unknown: no rule on it
    v = judge(end_effector_error_t=error, theta_t=1.2, end_effector_spread_m=0.280)
    assert not v.reliable and v.end_effector_spread_m == 0.280
    assert v.reasons == ["the end-effector's median prediction error is 300 mm, 1.1 times the 280 mm it moves about "
                         "its mean position (more than 0.5 times): the schema predicts it little better than its "
                         "average position"]
    assert judge(end_effector_error_t=error, theta_t=1.2, end_effector_spread_m=0.601).reliable


def test_end_effector_spread_is_the_median_distance_from_the_mean() -> None:
    square = np.array([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0]]) + [0.5, 0.2, 3.0]
    assert end_effector_spread(square) == pytest.approx(np.sqrt(2))
    assert end_effector_spread(np.vstack([square, np.full((3, 3), np.nan)])) == pytest.approx(np.sqrt(2))
    assert end_effector_spread(square[:1]) is None


def test_parts_mostly_unseen() -> None:
    v = judge(visibility={f"marker_{k}": 0.2 + 0.01 * k for k in range(23)})
    assert not v.reliable and v.median_visibility == pytest.approx(0.31)
    assert v.reasons == ["the median body part was seen in only 31% of the steps (23 of 23 parts in fewer than 50%)"]
    assert "--layout fiducials.json" in v.advice[0] and "more or bigger markers" in v.advice[0]
    assert len(v.advice) == 1  # the schema itself was fine: no advice about learning


def test_advice_follows_how_the_monitor_started() -> None:
    bad = ~LEARNING & (np.arange(N) % 10 < 2)
    assert "without --initial" in judge(tree_valid=bad, start="initial").advice[0]
    assert "without --state" in judge(tree_valid=bad, start="state").advice[0]


# --- whole runs ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sparse_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fault-free fast-mode sturm4 log whose parts are each seen in about half of the steps."""
    log = tmp_path_factory.mktemp("sparse") / "sparse.mcap"
    record_log(log, arm="sturm4", steps=120, seed=1, noise_mm=10.0, noise_deg=3.0, dropout=0.5, teleport=True)
    return log


def _top(run: Path) -> str:
    html = (run / "report.html").read_text()
    return html[:html.index('<section id="log">')]


# Thresholds wide enough to pass any model (1 m, 90 deg) given for 10 learning steps: the simplest
# models are selected, the sequential test rejects them on most later steps, and the tree is valid on
# 16 % of the steps after learning. (Learning alone no longer gives a bad schema here: from 10, 20 or
# 30 steps of these half-seen parts `--theta auto` learns the right tree, valid on 91-100 % of the
# later steps, with a 20 mm end-effector error for 20 mm of noise.)
WIDE = ("--theta", "params", "--theta-t", "1.0", "--theta-r-deg", "90", "--learn-steps", "10")


@pytest.mark.slow
def test_a_schema_that_does_not_hold_gets_no_green_banner(sparse_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = CliRunner().invoke(cli, ["detect", str(sparse_log), "-o", str(out), "--cache", str(tmp_path / "cache"),
                                   *WIDE])
    assert res.exit_code == 0, res.output
    verdict = json.loads((out / "summary.json").read_text())["verdict"]
    assert verdict["reliable"] is False and verdict["valid_tree_fraction_after_learning"] < 0.5
    assert verdict["reasons"][0].startswith("a valid tree held on only ")
    assert "--learn-steps N" in verdict["advice"][0] and "learned from 10" in verdict["advice"][0]
    assert verdict["end_effector_spread_m"] > 0.2  # measured by the run, for the rule on the spread
    lines = [line for line in res.stderr.splitlines() if "no reliable body schema" in line]
    assert len(lines) == 1 and "a valid tree held on only" in lines[0] and "--learn-steps N" in lines[0]
    top = _top(out)
    assert "No reliable body schema" in top and "Nothing was wrong" not in top and 'class="verdict ok"' not in top
    assert "A valid tree held on only" in top and "<code>pipeline detect --learn-steps N</code>" in top


@pytest.mark.slow
@pytest.mark.parametrize("steps", [10, 30])
def test_a_few_learning_steps_of_half_seen_parts_learn_a_schema_that_holds(sparse_log: Path, tmp_path: Path,
                                                                          steps: int) -> None:
    # (from 20 steps the tree is valid throughout too, but since chains are not searched where small
    # candidates explain other parts, its end-effector error is 91 mm for 42 mm of noise, was 19 mm)
    run = detect(sparse_log, tmp_path / "run", "--no-report", args=("--theta", "auto", "--learn-steps", str(steps)))
    verdict = json.loads((run / "summary.json").read_text())["verdict"]
    assert verdict["reliable"] is True and verdict["valid_tree_fraction_after_learning"] >= 0.9
    assert verdict["end_effector_error_median_m"] < 2 * verdict["noise_m"]


@pytest.mark.slow
def test_the_same_log_learned_long_enough_stays_green(sparse_log: Path, tmp_path: Path) -> None:
    run = detect(sparse_log, tmp_path / "run")  # the default 100 learning steps and the given thresholds
    verdict = json.loads((run / "summary.json").read_text())["verdict"]
    assert verdict["reliable"] is True and verdict["reasons"] == []
    top = _top(run)
    assert "Nothing was wrong" in top and 'class="verdict ok"' in top and "No reliable body schema" not in top


@pytest.mark.slow
def test_a_healthy_run_says_nothing_was_wrong(tmp_path: Path) -> None:
    log = tmp_path / "babble.mcap"
    record_log(log, arm="sturm4", steps=120, seed=2, **NOISE)
    res = CliRunner().invoke(cli, ["detect", str(log), "-o", str(tmp_path / "run"), "--cache", str(tmp_path / "c"),
                                   *ARGS])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["verdict"]["reliable"] is True
    assert "no reliable body schema" not in res.stderr
    assert "Nothing was wrong" in _top(tmp_path / "run")


@pytest.mark.slow
def test_an_old_summary_without_a_verdict_is_judged_by_the_report(sparse_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    detect(sparse_log, out, "--no-report", args=WIDE)
    summary = json.loads((out / "summary.json").read_text())
    del summary["verdict"]
    (out / "summary.json").write_text(json.dumps(summary))
    res = CliRunner().invoke(cli, ["report", str(out)])
    assert res.exit_code == 0, res.output
    assert "No reliable body schema" in _top(out) and "Nothing was wrong" not in _top(out)


@pytest.mark.slow
def test_without_ground_truth_nothing_is_called_healthy(blocked_log: Path, tmp_path: Path) -> None:
    log = tmp_path / "no-truth.mcap"
    strip_ground_truth(blocked_log, log)
    run_dir = detect(log, tmp_path / "run")
    html = (run_dir / "report.html").read_text()
    assert not re.search(r"healthy", html, re.IGNORECASE)
    run = load_run(run_dir)
    assert run.ground_truth is None and run.events  # the block is detected by the monitor alone
    first = int(run.events[0]["detected_step"])
    assert _frame_caption(run, 10, 5, ["a"] * 4) == "Step 10 (no change detected yet): 5 markers, 4 parts posed."
    assert _frame_caption(run, first, 5, ["a"]).startswith(f"Step {first} (change detected at step {first}; "
                                                           "detected here: ")
    assert "healthy" not in _frame_caption(run, int(run.summary["steps"]) - 1, 5, ["a"])


def test_with_ground_truth_captions_say_what_the_truth_says(blocked_run: Path) -> None:
    run = load_run(blocked_run)
    assert _frame_caption(run, 10, 5, ["a"]) == "Step 10 (ground truth: no fault yet): 5 markers, 1 parts posed."
    assert "(ground truth: after the fault block-joint at step 100" in _frame_caption(run, 150, 5, ["a"])
