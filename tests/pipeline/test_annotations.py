"""``detect --annotations``: the learned tree, events and failing edges as an MCAP file aligned with the
log; and Foxglove's own TypeScript reader and ROS 2 deserializer decode every message of a recorded
log and of an annotations file (tools/foxglove-check, run with node)."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli.main import cli
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.transforms import pose_errors, poses_from_tf
from recorder.babble import ObserveMode
from tests.helpers import record_log

#: the whole module is slow (real logs recorded and replayed, clusters started): make test runs it, test-quick not
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
CHECK = ROOT / "tools" / "foxglove-check"
ARGS = ["--theta-t", "0.075", "--theta-r-deg", "18", "--no-report"]


@pytest.fixture(scope="module")
def annotated(sturm4_blocked_log: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A blocked-joint log (fault at step 100 of 230) and its run directory with annotations.mcap."""
    d = tmp_path_factory.mktemp("annotated")
    log = sturm4_blocked_log
    res = CliRunner().invoke(cli, ["detect", str(log), "-o", str(d / "run"), "--cache", str(d / "cache"),
                                   "--annotations", *ARGS])
    assert res.exit_code == 0, res.output
    assert "annotations.mcap" in res.stderr
    return log, d / "run"


def by_topic(path: Path) -> dict[str, list[C.LogMessage]]:
    out: dict[str, list[C.LogMessage]] = {}
    for m in L.LogReader(path).messages():
        out.setdefault(m.topic, []).append(m)
    return out


def test_annotations_follow_the_log_and_show_the_fault(annotated: tuple[Path, Path]) -> None:
    log, run = annotated
    notes = by_topic(run / C.ANNOTATIONS_FILE)
    logged = by_topic(log)
    step_times = [m.log_time_ns for m in logged[C.TOPIC_COMMAND]]
    status = notes[C.TOPIC_DETECT_STATUS]
    # one status per step, at the step's own log time
    assert [m.log_time_ns for m in status] == step_times
    steps = [json.loads(m.message.data) for m in status]
    assert [s["step"] for s in steps] == list(range(230))
    # the tree predicts every part once learned, near where the ground truth is while it is valid
    tf = notes[C.TOPIC_TF]
    assert len(tf) == sum(not s["learning"] for s in steps) > 50
    truth = {m.log_time_ns: poses_from_tf(m.message) for m in logged[C.TOPIC_GROUND_TRUTH]}
    errors = []
    for m in tf:
        frames = {t.child_frame_id: t for t in m.message.transforms}
        assert set(frames) == {f"{C.PREDICTED_FRAME_PREFIX}{p}" for p in ("base", "column", "upper_arm", "forearm",
                                                                           "hand")}
        k = step_times.index(m.log_time_ns)
        if k < 100 and steps[k]["tree_valid"]:
            cam_from_part = _chain(frames, f"{C.PREDICTED_FRAME_PREFIX}hand")
            errors.append(pose_errors(cam_from_part, truth[m.log_time_ns]["hand"])[0])
    assert errors and float(np.median(errors)) < 0.05  # m: 10 mm noise, a tree learned from 100 steps
    # the detection is an event at its step, in JSON and in the Log panel's words
    events = json.loads((run / "events.json").read_text())["events"]
    docs = [C.EventDoc.model_validate_json(m.message.data) for m in notes[C.TOPIC_DETECT_EVENTS]]
    assert events and docs[0].detected_step == events[0]["detected_step"]
    assert notes[C.TOPIC_DETECT_EVENTS][0].log_time_ns == step_times[events[0]["detected_step"]]
    assert "detected at step" in notes[C.TOPIC_DETECT_LOG][0].message.msg
    # the failing edge is drawn red and labelled while the tree is invalid
    failing = [m for m in notes[C.TOPIC_DETECT_MARKERS]
               if any(mk.type == 9 and mk.action == 0 for mk in m.message.markers)]
    assert failing and all(step_times.index(m.log_time_ns) >= 100 for m in failing)
    label = next(mk.text for mk in failing[0].message.markers if mk.type == 9)
    assert label.startswith("failing: ") and label[len("failing: "):] in {e["label"] for e in events[0]["mismatching"]}


def _chain(frames: dict, frame: str) -> np.ndarray:
    m = np.eye(4)
    while frame in frames:
        t = frames[frame]
        m = poses_from_tf({"transforms": [t]})[frame] @ m
        frame = t.header.frame_id
    assert frame == "camera_optical"
    return m


def test_a_run_without_annotations_removes_an_old_file(annotated: tuple[Path, Path], tmp_path: Path) -> None:
    log, run = annotated
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    res = CliRunner().invoke(cli, ["detect", str(log), "-o", str(copy), "--cache", str(tmp_path / "c"), *ARGS])
    assert res.exit_code == 0, res.output
    assert not (copy / C.ANNOTATIONS_FILE).exists()


def foxglove_check(*files: Path) -> list[dict]:
    if shutil.which("node") is None:
        pytest.skip("node is not installed: Foxglove's TypeScript reader cannot run (apt-get install nodejs npm)")
    if not (CHECK / "node_modules" / "@mcap" / "core").is_dir():
        pytest.skip(f"{CHECK}/node_modules is missing: run .ci/install-foxglove-check (npm ci there)")
    proc = subprocess.run(["node", str(CHECK / "check.mjs"), *map(str, files)], capture_output=True, text=True,
                          timeout=300)
    results = [json.loads(line) for line in proc.stdout.splitlines()]
    assert proc.returncode == 0, (proc.stderr, [r["errors"] for r in results])
    return results


def python_counts(path: Path) -> dict[str, int]:
    return {t: len(ms) for t, ms in by_topic(path).items()}


def test_foxglove_decodes_every_message_of_a_log_and_its_annotations(annotated: tuple[Path, Path]) -> None:
    log, run = annotated
    for result, path in zip(foxglove_check(log, run / C.ANNOTATIONS_FILE), (log, run / C.ANNOTATIONS_FILE)):
        assert result["errors"] == []
        counts = {t: v["count"] for t, v in result["topics"].items()}
        assert counts == python_counts(path) and result["messages"] == sum(counts.values())
    log_result, notes_result = foxglove_check(log, run / C.ANNOTATIONS_FILE)
    assert log_result["topics"][C.TOPIC_TF]["schema"] == C.TYPE_TF
    # what Foxglove decoded is what we wrote
    first_tf = by_topic(log)[C.TOPIC_TF][0].message
    theirs = log_result["topics"][C.TOPIC_TF]["first"]["transforms"]
    assert [t["child_frame_id"] for t in theirs] == [t.child_frame_id for t in first_tf.transforms]
    assert theirs[0]["transform"]["rotation"]["w"] == pytest.approx(first_tf.transforms[0].transform.rotation.w)
    assert notes_result["topics"][C.TOPIC_DETECT_LOG]["schema"] == C.TYPE_ROS_LOG
    assert notes_result["topics"][C.TOPIC_DETECT_MARKERS]["schema"] == C.TYPE_MARKER_ARRAY
    urdf = log_result["topics"][C.TOPIC_ROBOT_DESCRIPTION]["first"]["data"]
    assert urdf.startswith("<") and "<robot" in urdf


@pytest.mark.sim
def test_foxglove_decodes_a_rendered_log(tmp_path: Path) -> None:
    log = tmp_path / "camera.mcap"
    record_log(log, arm="sturm4", steps=3, seed=2, observe=ObserveMode.CAMERA, teleport=True)
    (result,) = foxglove_check(log)
    assert result["topics"][C.TOPIC_IMAGE]["count"] == 3
    assert {t: v["count"] for t, v in result["topics"].items()} == python_counts(log)


def layout_topics(value: object) -> set[str]:
    """Every topic a Foxglove layout names (keys of `topics`, image/calibration/log topics, message paths)."""
    out: set[str] = set()
    if isinstance(value, dict):
        for k, v in value.items():
            if k == "topics" and isinstance(v, dict):
                out.update(v)
            elif k in ("imageTopic", "calibrationTopic", "topicToRender", "topicPath", "value") and isinstance(v, str):
                out.add(v.split(".", 1)[0])
            else:
                out |= layout_topics(v)
    elif isinstance(value, list):
        for v in value:
            out |= layout_topics(v)
    return out


def test_the_foxglove_layout_names_only_topics_we_write(annotated: tuple[Path, Path]) -> None:
    log, run = annotated
    layout = json.loads((ROOT / "docs" / "foxglove" / "bodyschema.json").read_text())
    assert set(layout["configById"]) >= {"3D!arm", "Image!camera", "Log!events", "Plot!error"}
    written = set(by_topic(log)) | set(by_topic(run / C.ANNOTATIONS_FILE)) | {C.TOPIC_TARGET, C.TOPIC_IMAGE}
    named = layout_topics(layout["configById"])
    assert {C.TOPIC_ROBOT_DESCRIPTION, C.TOPIC_DETECT_LOG, C.TOPIC_DETECT_MARKERS} <= named
    assert named <= written, f"the layout names topics nobody writes: {sorted(named - written)}"
