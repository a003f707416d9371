"""Commands as robots publish them (ros2_control's Float64MultiArray, a JointTrajectory), in ROS 2 bags
written with rosbags; and the warning for a command topic that carries measured joint states."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.errors import LogFormatError
from pipeline.io.extracted import write_extracted
from pipeline.io.schemas import load_schema
from pipeline.learn.candidates import FitParams
from pipeline.perception.extraction import ExtractParams
from pipeline.stages.extract import extract
from pipeline.stages.fit import run_fit
from pipeline.stages.select import run_select
from recorder.arms import load_arm
from tests.helpers import record_log, run_main
from tests.userlogs import (
    ARRAY_COMMAND,
    MEASURED,
    ROBOT_COMMAND,
    TRAJECTORY_COMMAND,
    repack_commands_as,
    ros2_control_urdf,
)

JOINTS = ("shoulder", "elbow")
pytestmark = pytest.mark.slow  # a recording and four bags (about 5 s)


@pytest.fixture(scope="module")
def fast_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    log = tmp_path_factory.mktemp("published") / "babble.mcap"
    record_log(log, arm="sturm2", steps=60, seed=3, noise_mm=4.0, noise_deg=2.0, teleport=True)
    return log


@pytest.fixture(scope="module")
def twins(fast_log: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("bags")
    with tempfile.TemporaryDirectory() as work:
        urdf = load_arm("sturm2", fiducials=None, workdir=Path(work)).urdf_text
    bags = {}
    for kind in ("JointState", "Float64MultiArray", "JointTrajectory"):
        bags[kind] = out / kind
        repack_commands_as(fast_log, bags[kind], kind, robot_description=ros2_control_urdf(urdf, JOINTS))
    bags["bare"] = out / "bare"
    repack_commands_as(fast_log, bags["bare"], "Float64MultiArray", robot_description=urdf)
    return bags


def _actions(bag: Path, **params: object) -> np.ndarray:
    topic = {"JointState": ROBOT_COMMAND, "Float64MultiArray": ARRAY_COMMAND, "JointTrajectory": TRAJECTORY_COMMAND}
    result = extract(bag, ExtractParams(command_topic=topic[bag.name], **params))  # type: ignore[arg-type]
    assert result.summary.joints == list(JOINTS)
    return np.column_stack([result.actions.column(j).to_numpy() for j in JOINTS])


def test_array_and_trajectory_commands_give_the_actions_of_their_joint_state_twin(twins: dict[str, Path]) -> None:
    reference = _actions(twins["JointState"])
    assert len(reference) == 60
    np.testing.assert_array_equal(_actions(twins["Float64MultiArray"]), reference)  # names from /robot_description
    np.testing.assert_array_equal(_actions(twins["Float64MultiArray"], joint_names="shoulder,elbow"), reference)
    np.testing.assert_array_equal(_actions(twins["JointTrajectory"]), reference)
    # the joint names in another order reorder the columns they name
    swapped = extract(twins["Float64MultiArray"], ExtractParams(command_topic=ARRAY_COMMAND, joint_names="elbow,shoulder"))
    np.testing.assert_array_equal(swapped.actions.column("shoulder").to_numpy(), reference[:, 1])


def test_an_array_command_bag_learns_the_schema_of_its_joint_state_twin(twins: dict[str, Path], tmp_path: Path) -> None:
    schemas = []
    for kind, topic in (("JointState", ROBOT_COMMAND), ("Float64MultiArray", ARRAY_COMMAND)):
        work = tmp_path / kind
        write_extracted(extract(twins[kind], ExtractParams(command_topic=topic)), work / "x")
        run_fit(work / "x", work / "m", FitParams())
        run_select(work / "m")
        schemas.append(load_schema(work / "m"))
        assert pq.read_table(work / "x" / "actions.parquet").num_rows == 60
    a, b = schemas
    assert [(e.parent, e.child, e.actions, e.kind) for e in a.edges] == \
        [(e.parent, e.child, e.actions, e.kind) for e in b.edges]
    assert len(a.edges) == len(a.parts) - 1 and any(e.actions for e in a.edges)
    x = np.array([[0.3, -0.4]])
    for ea, eb in zip(a.edges, b.edges):
        np.testing.assert_allclose(ea.model_predict(x[:, :len(ea.actions)]), eb.model_predict(x[:, :len(eb.actions)]))


def test_an_array_longer_than_the_joints_is_a_counted_skip_and_one_line(twins: dict[str, Path]) -> None:
    # the bare URDF names the arm's hidden deformation joints as well: 6 joints for 2 values
    with pytest.raises(LogFormatError, match=r"no frame could be paired.*2 values for 6 joints.*--joint-names"):
        extract(twins["bare"], ExtractParams(command_topic=ARRAY_COMMAND))
    with pytest.raises(LogFormatError, match=r"2 values for 3 joints"):
        extract(twins["bare"], ExtractParams(command_topic=ARRAY_COMMAND, joint_names="shoulder,elbow,wrist"))


def test_unknown_joint_names_are_one_line(twins: dict[str, Path]) -> None:
    with pytest.raises(LogFormatError, match=r"joint 'wrist' of --joint-names is not in the command .* shoulder, elbow"):
        extract(twins["JointState"], ExtractParams(command_topic=ROBOT_COMMAND, joint_names="shoulder,wrist"))


def test_an_array_without_names_anywhere_asks_for_them(fast_log: Path, tmp_path: Path) -> None:
    bag = tmp_path / "Float64MultiArray"
    repack_commands_as(fast_log, bag, "Float64MultiArray")
    with pytest.raises(LogFormatError, match=r"Float64MultiArray \(values without joint names\).*--joint-names"):
        extract(bag, ExtractParams(command_topic=ARRAY_COMMAND))


def test_measured_joint_states_as_commands_are_warned_about(twins: dict[str, Path]) -> None:
    result = extract(twins["Float64MultiArray"], ExtractParams(command_topic=MEASURED))
    [warning] = result.summary.warnings
    assert "--command-topic /joint_states looks like measured joint states" in warning
    assert "faults of the body (a blocked joint) will be invisible" in warning
    assert f"--command-topic {ARRAY_COMMAND}" in warning
    assert not extract(twins["Float64MultiArray"], ExtractParams(command_topic=ARRAY_COMMAND)).summary.warnings


def test_the_cli_prints_the_warning(twins: dict[str, Path], tmp_path: Path) -> None:
    result = run_main(["extract", str(twins["JointState"]), "--command-topic", MEASURED, "-o", str(tmp_path / "x")])
    assert result.exit_code == 0, result.output
    line = next(x for x in result.stderr.splitlines() if "looks like measured" in x)
    assert line.startswith("pipeline: warning: --command-topic /joint_states") and ROBOT_COMMAND in line


def test_a_stop_and_go_log_keeps_its_pairing_with_latency_zero(fast_log: Path) -> None:
    s = extract(fast_log).summary
    assert s.camera_latency_s == 0.0 and s.camera_latency is not None and s.camera_latency.method == "none"
    assert s.camera_latency.note == "" and not s.warnings  # nothing to warn about
    given = extract(fast_log, ExtractParams(camera_latency_ms=40.0))
    assert given.summary.camera_latency_s == 0.0 and "is not used" in given.summary.warnings[0]
    np.testing.assert_array_equal(given.actions.column("shoulder").to_numpy(),
                                  extract(fast_log).actions.column("shoulder").to_numpy())


def test_detect_extracts_a_log_with_extracts_options(fast_log: Path, tmp_path: Path) -> None:
    # a ros2_control bag whose array carries no names: `detect LOG` says how, then takes them as extract does
    bag = tmp_path / "Float64MultiArray"
    repack_commands_as(fast_log, bag, "Float64MultiArray")
    cache = tmp_path / "cache"
    res = run_main(["detect", str(bag), "-o", str(tmp_path / "refused"), "--cache", str(cache), "--no-report",
                    "--command-topic", ARRAY_COMMAND])
    assert res.exit_code == 1 and "--joint-names" in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    res = run_main(["detect", str(bag), "-o", str(tmp_path / "run"), "--cache", str(cache), "--no-report",
                    "--command-topic", ARRAY_COMMAND, "--joint-names", ",".join(JOINTS), "--learn-steps", "30"])
    assert res.exit_code == 0, res.stderr
    [made] = [d for d in cache.iterdir() if (d / "summary.json").is_file()]
    assert pq.read_table(made / "actions.parquet").column_names[-2:] == list(JOINTS)
    # the same log with extract's defaults is another extraction, not this one reused
    from pipeline.io.files import file_digest
    from pipeline.stages.detect import cache_directory

    digest = file_digest(bag)
    assert cache_directory(bag, cache, digest) != made
    assert cache_directory(bag, cache, digest, ExtractParams(command_topic=ARRAY_COMMAND,
                                                             joint_names=",".join(JOINTS))) == made
