from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.errors import BodySchemaError, ConfigError, InputFileError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.extracted import write_extracted
from pipeline.io.schemas import load_schema
from pipeline.io.state import load_monitor, save_monitor
from pipeline.learn.candidates import FitParams
from pipeline.learn.dataset import CAMERA, dataset_from_tables
from pipeline.learn.evaluate import true_joints_between
from pipeline.learn.schema import AnalyticModel, BodySchema, ModelKind, SchemaEdge
from pipeline.monitor import (
    EventKind,
    EventTrigger,
    Monitor,
    MonitorParams,
    ReplacementSource,
    StepStatus,
    dataset_steps,
)
from pipeline.stages.extract import extract
from pipeline.stages.fit import run_fit
from pipeline.stages.select import run_select
from tests.helpers import record_log

# sturm4, 10 mm and 3 degrees per axis per part: the relative pose of two parts has a 3D RMS of
# sqrt(6) * 10 mm = 24 mm and about 7 degrees, so 3 sigma is about 75 mm and 20 degrees
PARAMS = MonitorParams(theta_t=0.075, theta_r_deg=18.0)
NOISE: dict[str, Any] = {"noise_mm": 10.0, "noise_deg": 3.0, "teleport": True}

Step = tuple[int, dict[str, float], dict[str, np.ndarray]]


@dataclass
class Log:
    path: Path
    steps: list[Step]
    truth: dict[str, Any]


def _log(directory: Path, scenario: str, *, seed: int, steps: int = 300, dropout: float = 0.1) -> Log:
    path = directory / f"{scenario}-{seed}.mcap"
    record_log(path, arm="sturm4", scenario=scenario, steps=steps, seed=seed, dropout=dropout, **NOISE)
    result = extract(path)
    ds = dataset_from_tables(result.observations, result.actions, result.summary.parts)
    truth = L.LogReader(path).header().json_attachment(C.ATTACHMENT_GROUND_TRUTH)
    assert truth is not None
    return Log(path, list(dataset_steps(ds)), truth)


def _replay(monitor: Monitor, steps: list[Step]) -> list[StepStatus]:
    out = []
    for step, actions, observed in steps:
        status = monitor.update(step, actions, observed).status
        assert status is not None
        out.append(status)
    return out


@pytest.fixture(scope="module")
def blocked(tmp_path_factory: pytest.TempPathFactory) -> Log:
    return _log(tmp_path_factory.mktemp("blocked"), "blocked-joint", seed=0)


@pytest.fixture(scope="module")
def blocked_run(blocked: Log) -> tuple[Monitor, list[StepStatus]]:
    monitor = Monitor(params=PARAMS)  # learns its schema from the first 100 (healthy) steps
    return monitor, _replay(monitor, blocked.steps)


def _fault_steps(truth: dict[str, Any]) -> list[tuple[int, str, str]]:
    return [(e["step"], e["action"], e.get("joint", "")) for e in truth["schedule"]]


@pytest.mark.slow
def test_blocked_joint_is_detected_localised_and_repaired(blocked: Log,
                                                          blocked_run: tuple[Monitor, list[StepStatus]]) -> None:
    monitor, statuses = blocked_run
    (fault_step, _, joint), _, _ = _fault_steps(blocked.truth)
    assert (fault_step, joint) == (100, "wrist_pitch")
    assert all(s.learning for s in statuses[:99]) and not statuses[100].learning
    events = monitor.events
    assert events, "the blocked joint was not detected"
    first = events[0]
    assert first.trigger is EventTrigger.NO_VALID_TREE and first.kind is EventKind.BODY_CHANGE
    assert fault_step <= first.detected_step <= fault_step + PARAMS.d_test + 10
    # the sequential test (the default) fires on the step its statistic crosses, which makes the
    # tree invalid: at most d_test steps after the first invalid one (the window test waits d_test)
    assert PARAMS.test == "cusum" and first.first_invalid_step is not None
    assert 1 <= first.detected_step - first.first_invalid_step + 1 <= PARAMS.d_test
    # localised: every mismatching edge's true kinematic path contains the blocked joint, and
    # only that edge was replaced
    assert first.mismatching
    for edge in first.mismatching:
        assert joint in true_joints_between(blocked.truth, edge.parent, edge.child), edge.label
    assert [r.replaced for r in first.replacements] == [e.label for e in first.mismatching]
    new = first.replacements[0]
    assert new.source is ReplacementSource.NEW and new.step > first.detected_step
    assert {new.edge.parent, new.edge.child} == {first.mismatching[0].parent, first.mismatching[0].child}
    assert first.recovered_step is not None and first.detected_step < first.recovered_step < 200
    by_step = {s.step: s for s in statuses}
    assert all(by_step[s].tree_valid for s in range(first.recovered_step, first.recovered_step + PARAMS.recovered_hold))
    assert not any(by_step[s].tree_valid for s in range(first.first_invalid_step, first.recovered_step))
    # the repaired schema predicts the end effector better than the stale one did
    stale = [by_step[s].end_effector_error_t for s in range(first.first_invalid_step, first.recovered_step)]
    repaired = [by_step[s].end_effector_error_t for s in range(first.recovered_step, 200)]
    assert np.nanmean(repaired) < 0.5 * np.nanmean(stale)
    assert np.nanmean(repaired) < PARAMS.theta_t
    # the untouched edges are the ones learned at the start; never refit everything
    untouched = {e.edge.model_id for e in statuses[100].edges} - {e.model_id for e in first.mismatching}
    assert untouched <= {e.edge.model_id for e in by_step[199].edges}
    assert max(s.n_training for s in statuses) == 1


def test_repair_switches_back_to_the_remembered_model(blocked: Log,
                                                      blocked_run: tuple[Monitor, list[StepStatus]]) -> None:
    monitor, statuses = blocked_run
    original = monitor.events[0].mismatching[0]
    learned = monitor.events[0].replacements[0].edge
    after = [e for e in monitor.events if e.detected_step >= 200]
    assert len(after) == 1
    recall = after[0]
    assert recall.trigger is EventTrigger.RECALLED
    assert [r.source for r in recall.replacements] == [ReplacementSource.HISTORY]
    assert recall.replacements[0].edge.model_id == original.model_id
    assert recall.mismatching[0].model_id == learned.model_id
    # at once: the switch test finds the remembered model better than the edge before the edge alarms,
    # so the tree never turns invalid
    assert [v.test for v in recall.evidence] == ["switch"] and recall.first_invalid_step is None
    assert max(recall.evidence[0].statistic_t, recall.evidence[0].statistic_r) >= recall.evidence[0].threshold_t
    assert recall.recovered_step is not None and recall.recovered_step - 200 <= 3
    by_step = {s.step: s for s in statuses}
    assert by_step[recall.recovered_step].tree_id == 0  # the very tree it started with
    assert all(s.tree_id == 0 for s in statuses if s.step >= recall.recovered_step)
    info = monitor.model_info(learned.model_id)
    assert info["in_history"] and not info["in_tree"] and not info["training"]
    # trained on the new regime only: from the change point the alarm estimated (not before the fault)
    fault_step = _fault_steps(blocked.truth)[0][0]
    assert fault_step <= info["interval"][0] <= monitor.events[0].detected_step
    assert monitor.n_models == len(statuses[-1].edges) + 1  # the tree plus the remembered blocked model


@pytest.mark.slow
def test_fault_free_log_raises_no_detection(tmp_path: Path) -> None:
    log = _log(tmp_path, "babble", seed=1)
    monitor = Monitor(params=PARAMS)
    statuses = _replay(monitor, log.steps)
    assert monitor.events == []
    monitored = statuses[100:]
    assert all(s.tree_valid and s.tree_id == 0 and s.n_training == 0 for s in monitored)
    assert {s.n_models for s in monitored} == {len(log.truth["parts"])}  # the tree's edges only
    errors = np.array([s.end_effector_error_t for s in monitored])
    assert 0.1 < np.isnan(errors).mean() < 0.3  # dropout 0.1 of the end effector (and NaN only then)
    assert np.nanmedian(errors) < PARAMS.theta_t


@pytest.mark.slow
def test_occlusion_alone_raises_no_detection(tmp_path: Path) -> None:
    log = _log(tmp_path, "babble", seed=2, dropout=0.3)
    hidden = "forearm"
    # on top of 30 % dropout, one part is out of sight for 80 steps
    steps = [(s, a, {p: t for p, t in o.items() if not (p == hidden and 150 <= s < 230)}) for s, a, o in log.steps]
    monitor = Monitor(params=PARAMS)
    statuses = _replay(monitor, steps)
    assert monitor.events == []
    assert all(s.tree_valid for s in statuses[100:])
    occluded = [e for s in statuses[150:230] for e in s.edges if hidden in (e.edge.parent, e.edge.child)]
    # while hidden its edges keep their verdict and their window
    assert occluded and all(math.isnan(e.error_t) and e.valid for e in occluded)
    windows: dict[str, set[tuple[float, float, int]]] = {}
    for e in occluded:
        windows.setdefault(e.edge.label, set()).add((e.window_t, e.window_r, e.n_window))
    assert len(windows) == 2 and all(len(w) == 1 for w in windows.values())


@pytest.mark.slow
def test_save_and_load_give_the_same_subsequent_events(blocked: Log, tmp_path: Path) -> None:
    ex, models = tmp_path / "ex", tmp_path / "models"
    write_extracted(extract(blocked.path), ex)
    run_fit(ex, models, FitParams(theta_t=PARAMS.theta_t, theta_r_deg=PARAMS.theta_r_deg, learn_steps=100))
    run_select(models)
    monitor = Monitor(load_schema(models), params=PARAMS)  # the engineered start
    statuses = _replay(monitor, blocked.steps)
    assert [e.trigger for e in monitor.events][:2] == [EventTrigger.NO_VALID_TREE, EventTrigger.RECALLED]
    # save while a candidate is in training (its samples must survive), and once more later
    cut = next(k for k, s in enumerate(statuses) if s.n_training)
    for k in (cut, cut + 40, 200):  # the last one while a remembered model's switch test adds up
        first = Monitor(load_schema(models), params=PARAMS)
        _replay(first, blocked.steps[:k + 1])
        save_monitor(first, tmp_path / f"state{k}")
        restored = load_monitor(tmp_path / f"state{k}")
        assert restored.events == first.events and restored.tree_id == first.tree_id
        rest = _replay(restored, blocked.steps[k + 1:])
        assert restored.events == monitor.events
        assert [repr(s) for s in rest] == [repr(s) for s in statuses[k + 1:]]
    json.dumps([e.to_dict() for e in monitor.events])
    # and while still learning from scratch
    learner = Monitor(params=PARAMS)
    _replay(learner, blocked.steps[:60])
    save_monitor(learner, tmp_path / "learning")
    resumed = load_monitor(tmp_path / "learning")
    assert resumed.learning and resumed.tree_id is None
    assert [repr(s) for s in _replay(resumed, blocked.steps[60:130])] == \
        [repr(s) for s in _replay(learner, blocked.steps[60:130])]


@pytest.mark.slow
def test_a_moved_camera_is_reported_as_such_and_re_anchored(tmp_path: Path) -> None:
    log = _log(tmp_path, "camera-moved", seed=3, steps=280)
    monitor = Monitor(params=MonitorParams(theta_t=PARAMS.theta_t, theta_r_deg=PARAMS.theta_r_deg, speculate=True))
    statuses = _replay(monitor, log.steps)
    assert len(monitor.events) == 1
    event = monitor.events[0]
    assert event.kind is EventKind.CAMERA_MOVED and 200 <= event.detected_step <= 200 + PARAMS.d_test + 10
    before = {e.edge.model_id: e.edge for e in statuses[199].edges}
    at_camera = {mid for mid, e in before.items() if e.parent == CAMERA}
    assert {e.model_id for e in event.mismatching} == at_camera
    assert event.recovered_step is not None
    after = {e.edge.model_id: e.edge for e in statuses[-1].edges}
    # the arm's edges are kept; the camera's were re-fitted on the same actions
    assert set(before) - at_camera <= set(after)
    assert sorted(r.edge.actions for r in event.replacements) == sorted(before[m].actions for m in at_camera)
    assert all(r.source is ReplacementSource.NEW for r in event.replacements)


def _rz(angle: float) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()
    return out


def _noisy(rng: np.random.Generator, pose: np.ndarray, mm: float, deg: float) -> np.ndarray:
    out = pose.copy()
    out[:3, :3] = Rotation.from_rotvec(rng.normal(0, math.radians(deg), 3)).as_matrix() @ pose[:3, :3]
    out[:3, 3] += rng.normal(0, mm / 1000, 3)
    return out


def test_analytic_start_detects_a_blocked_joint_and_learns_a_replacement() -> None:
    cam_from_p1 = np.eye(4)
    cam_from_p1[:3, 3] = (0.1, -0.2, 1.5)
    link = np.eye(4)
    link[0, 3] = 0.3
    schema = BodySchema(CAMERA, ("j0",), [
        SchemaEdge(CAMERA, "p1", (), ModelKind.ANALYTIC, False, analytic=AnalyticModel((cam_from_p1,), ())),
        SchemaEdge("p1", "p2", ("j0",), ModelKind.ANALYTIC, False,
                   analytic=AnalyticModel((np.eye(4), link), (np.array([0.0, 0.0, 1.0]),))),
    ])
    params = MonitorParams(theta_t=0.03, theta_r_deg=6.0, max_complexity=1)
    monitor = Monitor(schema, params=params)
    rng = np.random.default_rng(5)
    blocked_at = 0.3
    for step in range(160):
        command = float(rng.uniform(-1.5, 1.5))
        angle = blocked_at if step >= 60 else command
        observed = {"p1": _noisy(rng, cam_from_p1, 5, 1), "p2": _noisy(rng, cam_from_p1 @ _rz(angle) @ link, 5, 1)}
        monitor.update(step, {"j0": command}, {p: t for p, t in observed.items() if rng.random() > 0.1})
    event, = monitor.events
    assert 60 <= event.detected_step <= 60 + params.d_test + 10
    assert [e.label for e in event.mismatching] == ["p1 -> p2"]
    assert event.recovered_step is not None
    # the analytic camera edge stays; the repaired schema predicts the blocked arm whatever the command
    edges = monitor.tree_edges()
    assert edges[0].model_id == 0 and monitor.model_info(0)["kind"] == "analytic"
    # a repair learns a joint model (the accuracy issue: fewer samples than a GP); model_kinds="gp" the paper's GP
    assert monitor.model_info(edges[1].model_id)["kind"] == "kinematic"
    predicted = monitor.current_schema().predict({"j0": -1.2})["p2"]
    assert np.linalg.norm(predicted[:3, 3] - (cam_from_p1 @ _rz(blocked_at) @ link)[:3, 3]) < 0.02


def test_bad_input_is_named(tmp_path: Path) -> None:
    monitor = Monitor(params=PARAMS)
    monitor.update(3, {"a": 0.0, "b": 1.0}, {})
    with pytest.raises(BodySchemaError, match=r"steps must increase: got step 3 after step 3"):
        monitor.update(3, {"a": 0.0, "b": 1.0}, {})
    with pytest.raises(BodySchemaError, match=r"no value for action 'b' \(the monitor's joints: a, b\)"):
        monitor.update(4, {"a": 0.0}, {})
    with pytest.raises(BodySchemaError, match=r"observation of 'hand' must be a finite \(4, 4\)"):
        monitor.update(5, {"a": 0.0, "b": 1.0}, {"hand": np.eye(3)})
    with pytest.raises(ConfigError, match=r"min_test \(20\) must not exceed d_test \(15\)"):
        MonitorParams(min_test=20)
    with pytest.raises(InputFileError, match=r"has no monitor.json; save a monitor there first"):
        load_monitor(tmp_path)
    (tmp_path / "monitor.json").write_text('{"format": "something else"}')
    with pytest.raises(InputFileError, match=r"is not a monitor state"):
        load_monitor(tmp_path)


@pytest.mark.slow
def test_refining_grows_a_new_model_beyond_d_train_and_only_when_asked(blocked: Log,
                                                                        blocked_run: tuple[Monitor, list[StepStatus]],
                                                                        tmp_path: Path) -> None:
    plain, _ = blocked_run
    new_plain = plain.models()
    assert all(i["n_train"] <= PARAMS.d_train for i in new_plain if i["origin"] == "new")
    refining = Monitor(params=replace(PARAMS, refine_to=60, refine_every=5))
    _replay(refining, blocked.steps)
    grown = [i for i in refining.models() if i["origin"] == "new" and i["n_train"] > PARAMS.d_train]
    assert grown and all(i["n_train"] <= 60 for i in grown)
    # the detections themselves are the paper protocol's: refining starts after a model is valid
    assert [e.detected_step for e in refining.events][:1] == [e.detected_step for e in plain.events][:1]
    save_monitor(refining, tmp_path / "state")
    assert load_monitor(tmp_path / "state").params.refine_to == 60
    with pytest.raises(ConfigError, match="refine_to"):
        MonitorParams(refine_to=10)


@pytest.mark.slow  # records and replays two logs (10-16 s each): the slowest tests of make test-quick
@pytest.mark.parametrize(("arm_name", "seed"), [("pybullet_data:xarm/xarm6_robot.urdf", 9), ("sturm2", 11)])
def test_a_camera_move_is_repaired_within_40_steps(arm_name: str, seed: int, tmp_path: Path) -> None:
    # at the paper's noise, learned from scratch with the default parameters (bench_faults' protocol).
    # xArm6 seed 9: the camera -> link2 chain on [joint1, joint2] was never learned again from its own
    # samples (fits from a few noisy rows of two +-2 pi joints settled in wrong basins); re-anchoring
    # the failing chain at the camera's end needs one row per step. sturm2 seed 11 took 98 steps: its
    # shoulder was learned as a prismatic joint, because pairs moved by both joints fell within three
    # sigmas of a prismatic fit; a joint's kind is now decided on the pairs it moves alone
    from recorder.arms import AUTO_FIDUCIALS, load_arm
    from recorder.babble import (
        PAPER_NOISE_DEG_PER_AXIS,
        PAPER_NOISE_MM_PER_AXIS,
        ObserveMode,
        RecordSettings,
        record,
    )
    from recorder.scenarios import load_scenario

    arm = load_arm(arm_name, fiducials=AUTO_FIDUCIALS if ":" in arm_name else None, workdir=tmp_path)
    path = tmp_path / "camera-moved.mcap"
    record(arm, load_scenario("camera-moved", arm),
           RecordSettings(steps=260, seed=seed, observe=ObserveMode.SYNTHETIC, noise_mm=PAPER_NOISE_MM_PER_AXIS,
                          noise_deg=PAPER_NOISE_DEG_PER_AXIS, dropout=0.1, teleport=True), path)
    result = extract(path)
    steps = list(dataset_steps(dataset_from_tables(result.observations, result.actions, result.summary.parts)))
    monitor = Monitor()
    statuses = _replay(monitor, steps)
    assert set(monitor._joint_kinds.values()) == {"revolute"}
    assert [e.kind for e in monitor.events] == [EventKind.CAMERA_MOVED]
    event = monitor.events[0]
    assert event.recovered_step is not None and event.recovered_step - 200 <= 40
    # each failing edge at the camera replaced by a re-fit on its own actions (in the order they were accepted)
    assert {r.replaced: r.edge.actions for r in event.replacements} == {m.label: m.actions for m in event.mismatching}
    assert len(event.replacements) == len(event.mismatching)
    # saved while the re-anchored candidate trains, the monitor goes on as if it had not stopped
    cut = next(k for k, s in enumerate(statuses) if s.n_training and steps[k][0] > 200)
    first = Monitor()
    _replay(first, steps[:cut + 1])
    assert any(m.prior is not None for m in first._models.values())
    save_monitor(first, tmp_path / "state")
    restored = load_monitor(tmp_path / "state")
    assert [repr(s) for s in _replay(restored, steps[cut + 1:])] == [repr(s) for s in statuses[cut + 1:]]
    assert restored.events == monitor.events


def test_estimated_thresholds_widen_by_sqrt2_for_a_pair_of_two_observed_parts() -> None:
    # theta auto estimates one observation's noise; a relative pose of two observed parts carries two
    from collections import deque

    from pipeline.monitor.held import HeldModel
    from pipeline.monitor.windows import WindowJudge

    def held(a: str, b: str, error: float) -> HeldModel:
        return HeldModel(0, a, b, (), "initial", 0, np.zeros(0, dtype=np.intp),
                         deque([(k, error, 0.0) for k in range(15)], maxlen=15))

    for auto, between_parts in ((True, True), (False, False)):
        judge = WindowJudge(MonitorParams(theta_auto=auto), 0.010, 0.05)
        assert judge.window_verdict(held("hand", "tool", 0.013)) is between_parts
        assert judge.window_verdict(held(CAMERA, "tool", 0.013)) is False
        assert judge.window_verdict(held("hand", "tool", 0.015)) is False
        assert judge.recent_verdict(held("hand", "tool", 0.013)) is between_parts


@pytest.fixture(scope="module")
def paper_noise_babble(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """sturm4 at the paper's noise (25.4 mm / 8.66 deg per axis), 1,000 fault-free steps, seed 1."""
    path = tmp_path_factory.mktemp("paper-noise") / "babble.mcap"
    record_log(path, arm="sturm4", steps=1000, seed=1, noise_mm=25.4, noise_deg=8.66, dropout=0.1, teleport=True)
    result = extract(path)
    return dataset_from_tables(result.observations, result.actions, result.summary.parts)


@pytest.mark.slow
def test_the_noise_model_from_every_learning_step_raises_no_false_alarm(paper_noise_babble: Any) -> None:
    # learned from one split's 19 held-out steps the rotation noise came out 13 % low (variance 32 %):
    # the CUSUM of the static camera -> base fired at step 475 of this fault-free log
    monitor = Monitor(params=MonitorParams())
    _replay(monitor, list(dataset_steps(paper_noise_babble)))
    assert monitor.events == []
    sigma_r = math.degrees(monitor._noise[1] / math.sqrt(2))  # one observation's per-axis sigma
    assert sigma_r == pytest.approx(8.66, rel=0.08)


@pytest.mark.slow
def test_models_that_predict_alike_do_not_switch_back_and_forth(paper_noise_babble: Any) -> None:
    # a false alarm leaves two models of its pair that predict alike (the replacement and the model it
    # replaced); the switch test's ratio between them has zero mean, and without its margin it switched
    # back and forth (found at the paper's noise on this log; with a threshold for a false alarm per 300
    # steps per edge: alarms at 428 and 547, and with no margin three recalls instead of the second)
    monitor = Monitor(params=MonitorParams(false_alarm_steps=300))
    _replay(monitor, list(dataset_steps(paper_noise_babble)))
    assert monitor.events, "no false alarm: this test needs one to follow"
    assert not [e for e in monitor.events if e.trigger is EventTrigger.RECALLED]
    assert len(monitor.events) <= 2
