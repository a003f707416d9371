from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from pipeline.cli.main import cli
from pipeline.errors import ConfigError, InputFileError, LogFormatError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.extracted import write_extracted
from pipeline.io.importers import import_measurements
from pipeline.perception.extraction import ExtractParams
from pipeline.stages.extract import extract
from pipeline.transforms import CAMERA_FRAME, matrix_from_pose, transform_from_ros, transform_to_ros
from tests.helpers import record_log

MEASUREMENTS = Path(__file__).resolve().parents[2] / "data" / "kinematic_calibration" / "measurements.yaml"


@pytest.fixture(scope="module")
def fast_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("extract") / "fast.mcap"
    record_log(path, arm="sturm6", scenario="babble", steps=30, seed=5, noise_mm=20.0, noise_deg=5.0, dropout=0.25,
               teleport=True)  # the recorder's physics path is tested in tests/recorder
    return path


@pytest.mark.slow
def test_fast_mode_passes_observations_through(fast_log: Path, tmp_path: Path) -> None:
    result = extract(fast_log)
    write_extracted(result, tmp_path)
    obs = pd.read_parquet(tmp_path / "observations.parquet")
    act = pd.read_parquet(tmp_path / "actions.parquet")
    assert list(act.columns[:2]) == ["step", "t_ns"] and len(act) == 30
    expected_obs, expected_cmd = [], []
    for m in L.LogReader(fast_log).messages([C.TOPIC_OBSERVED, C.TOPIC_COMMAND]):
        if m.topic == C.TOPIC_COMMAND:
            expected_cmd.append(list(m.message.position))
        else:
            expected_obs += [(m.log_time_ns, t.child_frame_id, transform_from_ros(t.transform)) for t in m.message.transforms]
    np.testing.assert_allclose(act.iloc[:, 2:].to_numpy(), np.array(expected_cmd), rtol=0, atol=0)
    assert len(obs) == len(expected_obs) < 30 * 7  # dropped parts are absent rows, never NaN poses
    for (t_ns, part, pose), row in zip(expected_obs, obs.itertuples()):
        assert (row.t_ns, row.part) == (t_ns, part)
        np.testing.assert_allclose(matrix_from_pose([row.tx, row.ty, row.tz], [row.qx, row.qy, row.qz, row.qw]), pose,
                                   atol=1e-12)
    assert obs["step"].dtype == np.int64 and obs["tx"].dtype == np.float64
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] == 30 and summary["source"] == "poses"
    assert 0.6 < np.mean(list(summary["detection_rate"].values())) < 0.9
    # 20 mm per axis: the 3D error's median is about 1.54 sigma
    assert 20 < summary["error_vs_ground_truth"]["translation_mm"]["median"] < 45
    assert summary["provenance"]["input_sha256"]


def test_truncated_log_keeps_complete_steps(fast_log: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    data = fast_log.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.85)])
    result = extract(cut)
    assert result.summary.truncated
    assert 0 < result.summary.steps < 30 and result.summary.steps % 10 == 0  # whole chunks of 10 steps
    runner = CliRunner()
    out = runner.invoke(cli, ["extract", str(cut), "-o", str(tmp_path / "x")])
    assert out.exit_code == 0 and "truncated; kept its" in out.output


def _write_log(path: Path, joints: list[str], poses: list[dict[str, np.ndarray]], *, command_offset_ns: int = 0,
               command_topic: str = C.TOPIC_COMMAND) -> None:
    with L.LogWriter(path) as w:
        for k, parts in enumerate(poses):
            t = 1_000_000_000 * (k + 1)
            w.write(command_topic, C.TYPE_JOINT_STATE,
                    {"header": L.header(t), "name": joints, "position": [0.1 * k] * len(joints),
                     "velocity": [], "effort": []}, t - command_offset_ns)
            w.write(C.TOPIC_OBSERVED, C.TYPE_TF, {"transforms": [
                {"header": L.header(t, CAMERA_FRAME), "child_frame_id": n, "transform": transform_to_ros(m)}
                for n, m in parts.items()]}, t)


def test_missing_topic_lists_what_the_log_has(tmp_path: Path) -> None:
    path = tmp_path / "other.mcap"
    _write_log(path, ["a"], [{"p": np.eye(4)}], command_topic="/robot/cmd")
    with pytest.raises(LogFormatError, match=r"no topic /arm/joint_command in .*it has /fiducials/observed, /robot/cmd; pass --command-topic"):
        extract(path)
    assert extract(path, ExtractParams(command_topic="/robot/cmd")).summary.steps == 1


def test_reserved_joint_name_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "reserved.mcap"
    _write_log(path, ["t_ns"], [{"p": np.eye(4)}])
    with pytest.raises(LogFormatError, match="joint named 't_ns' clashes with a reserved column"):
        extract(path)


def test_non_finite_poses_are_dropped_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "nan.mcap"
    bad = np.eye(4)
    bad[0, 3] = math.nan
    _write_log(path, ["a"], [{"p": np.eye(4), "q": bad}, {"p": np.eye(4)}])
    result = extract(path)
    assert result.observations.num_rows == 2 and result.summary.non_finite_poses_dropped == 1


def test_no_marker_ever_seen(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    _write_log(path, ["a"], [{}, {}])
    with pytest.raises(LogFormatError, match="no marker was ever seen in 2 steps"):
        extract(path)


def test_not_a_log(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_text("hello")
    with pytest.raises(LogFormatError, match="neither an MCAP file nor a ROS bag"):
        extract(path)


def test_settle_pairs_with_an_earlier_command_never_a_later_one(tmp_path: Path) -> None:
    path = tmp_path / "late.mcap"
    # commands 300 ms before each frame: with --settle-ms 500 each frame takes the previous command
    _write_log(path, ["a"], [{"p": np.eye(4)}] * 4, command_offset_ns=300_000_000)
    act = extract(path, ExtractParams(settle_ms=500)).actions.to_pandas()
    assert act["a"].round(6).tolist() == [0.0, 0.1, 0.2]  # the first frame had no command old enough
    act = extract(path, ExtractParams(settle_ms=100)).actions.to_pandas()
    assert act["a"].round(6).tolist() == [0.0, 0.1, 0.2, 0.3]


def _bag_messages(typestore, n: int = 5):  # type: ignore[no-untyped-def]
    import dataclasses

    T = typestore.types
    header_fields = {f.name for f in dataclasses.fields(T["std_msgs/msg/Header"])}
    for k in range(n):
        t = 1_000_000_000 * (k + 1)
        stamp = T["builtin_interfaces/msg/Time"](sec=k + 1, nanosec=0)
        extra = {"seq": k} if "seq" in header_fields else {}
        hdr = T["std_msgs/msg/Header"](stamp=stamp, frame_id=CAMERA_FRAME, **extra)
        cmd = T["sensor_msgs/msg/JointState"](header=hdr, name=["j1", "j2"], position=np.array([0.1 * k, -0.2 * k]),
                                               velocity=np.zeros(0), effort=np.zeros(0))
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=0.1 * k, y=0.0, z=1.0),
                                           orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
        arr = T["geometry_msgs/msg/PoseArray"](header=hdr, poses=[pose, pose])
        yield t, cmd, arr


@pytest.mark.parametrize("kind", ["ros2", "ros1"])
def test_bags_are_read(tmp_path: Path, kind: str) -> None:
    from rosbags.typesys import Stores, get_typestore

    if kind == "ros2":
        from rosbags.rosbag2 import Writer

        store = get_typestore(Stores.ROS2_HUMBLE)
        path = tmp_path / "bag2"
        writer = Writer(path, version=8)
    else:
        from rosbags.rosbag1 import Writer

        store = get_typestore(Stores.ROS1_NOETIC)
        path = tmp_path / "run.bag"
        writer = Writer(path)
    with writer:
        kw = {"typestore": store}
        c_cmd = writer.add_connection("/cmd", "sensor_msgs/msg/JointState", **kw)
        c_obs = writer.add_connection("/markers", "geometry_msgs/msg/PoseArray", **kw)
        ser = store.serialize_cdr if kind == "ros2" else store.serialize_ros1
        for t, cmd, arr in _bag_messages(store):
            writer.write(c_cmd, t, ser(cmd, "sensor_msgs/msg/JointState"))
            writer.write(c_obs, t, ser(arr, "geometry_msgs/msg/PoseArray"))
    result = extract(path, ExtractParams(command_topic="/cmd", observed_topic="/markers"))
    obs = result.observations.to_pandas()
    assert result.summary.steps == 5 and sorted(set(obs["part"])) == ["markers/0", "markers/1"]
    np.testing.assert_allclose(obs[obs.part == "markers/0"]["tx"], [0.0, 0.1, 0.2, 0.3, 0.4])
    np.testing.assert_allclose(result.actions.to_pandas()["j2"], [0.0, -0.2, -0.4, -0.6, -0.8])


def test_kinematic_calibration_measurements(tmp_path: Path) -> None:
    result = import_measurements(MEASUREMENTS)
    write_extracted(result, tmp_path)
    obs = pd.read_parquet(tmp_path / "observations.parquet")
    act = pd.read_parquet(tmp_path / "actions.parquet")
    assert len(obs) == len(act) == 205
    assert list(act.columns) == ["step", "t_ns", "joint_1", "joint_2"]
    assert obs["t_ns"].is_monotonic_increasing and set(obs["part"]) == {"target"}
    # first entry of the file (sorted by its timestamp key), read as cam_from_target
    first = obs.iloc[0]
    assert first.t_ns == 1593701755 * 10**9
    assert (first.tx, first.ty, first.tz) == pytest.approx((-0.5325496958762886, -0.7712137113402057, 0.935626211340206))
    assert np.allclose(np.linalg.norm(obs[["qx", "qy", "qz", "qw"]].to_numpy(), axis=1), 1.0)
    # the positioner is about 1.3 m from the camera and really moves
    dist = np.linalg.norm(obs[["tx", "ty", "tz"]].to_numpy(), axis=1)
    assert 0.8 < dist.mean() < 2.0 and np.ptp(act["joint_2"]) > 3.0


def test_measurements_errors(tmp_path: Path) -> None:
    bad = tmp_path / "m.yaml"
    bad.write_text("'1': {pose: {x: 1}, target_joints: [0.1]}\n")
    with pytest.raises(InputFileError, match=r"m.yaml\[1\].pose: expected numbers"):
        import_measurements(bad)


def test_failed_run_leaves_previous_outputs_intact(fast_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    runner = CliRunner()
    assert runner.invoke(cli, ["extract", str(fast_log), "-o", str(out)]).exit_code == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    broken = tmp_path / "broken.mcap"
    shutil.copy(fast_log, broken)
    broken.write_bytes(b"garbage")
    result = runner.invoke(cli, ["extract", str(broken), "-o", str(out)])
    assert result.exit_code != 0
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing half-written, nothing lost


@pytest.mark.sim
def test_rendered_log_poses_match_ground_truth(tmp_path: Path) -> None:
    from recorder.babble import ObserveMode

    log = tmp_path / "rendered.mcap"
    record_log(log, arm="sturm6", steps=25, seed=2, observe=ObserveMode.CAMERA)
    runner = CliRunner()
    result = runner.invoke(cli, ["extract", str(log), "-o", str(tmp_path / "out"), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["source"] == "images" and summary["steps"] == 25
    err = summary["error_vs_ground_truth"]
    assert err["translation_mm"]["median"] < 5.0 and err["rotation_deg"]["median"] < 1.0
    assert np.mean(list(summary["detection_rate"].values())) > 0.7
    obs = pd.read_parquet(tmp_path / "out" / "observations.parquet")
    assert (obs["n_markers"] >= 1).all() and (obs["reprojection_px"] < 2.0).all()


@pytest.mark.sim
def test_raw_images_give_the_same_poses_as_png(tmp_path: Path) -> None:
    import cv2

    from recorder.babble import ObserveMode

    png_log, raw_log = tmp_path / "png.mcap", tmp_path / "raw.mcap"
    record_log(png_log, arm="sturm4", steps=6, seed=4, observe=ObserveMode.CAMERA)
    reader = L.LogReader(png_log)
    header = reader.header()
    with L.LogWriter(raw_log) as w:
        for name, data in header.attachments.items():
            w.add_attachment(name, data)
        for m in reader.messages([C.TOPIC_COMMAND, C.TOPIC_CAMERA_INFO, C.TOPIC_IMAGE]):
            if m.topic == C.TOPIC_IMAGE:
                rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(m.message.data, np.uint8), cv2.IMREAD_COLOR),
                                   cv2.COLOR_BGR2RGB)
                msg = {"header": L.header(m.log_time_ns, CAMERA_FRAME), "height": rgb.shape[0], "width": rgb.shape[1],
                       "encoding": "rgb8", "is_bigendian": 0, "step": rgb.shape[1] * 3, "data": rgb.tobytes()}
                w.write("/camera/image_raw", C.TYPE_IMAGE, msg, m.log_time_ns)
            elif m.topic == C.TOPIC_COMMAND:
                w.write(m.topic, m.typename, {"header": L.header(m.log_time_ns), "name": list(m.message.name),
                                              "position": list(m.message.position), "velocity": [], "effort": []},
                        m.log_time_ns)
            else:
                info = m.message
                w.write(m.topic, m.typename, {
                    "header": L.header(m.log_time_ns, CAMERA_FRAME), "height": info.height, "width": info.width,
                    "distortion_model": info.distortion_model, "d": list(info.d), "k": list(info.k), "r": list(info.r),
                    "p": list(info.p), "binning_x": 0, "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}, m.log_time_ns)
    png = extract(png_log).observations.to_pandas()
    raw = extract(raw_log, ExtractParams(image_topic="/camera/image_raw")).observations.to_pandas()
    # frames detected in worker processes, ahead of the loop: the same tables, raw or compressed
    for path, params in ((png_log, ExtractParams()), (raw_log, ExtractParams(image_topic="/camera/image_raw"))):
        one, two = extract(path, params), extract(path, params, jobs=2)
        assert two.observations.equals(one.observations) and two.actions.equals(one.actions)
        assert two.markers is not None and one.markers is not None and two.markers.equals(one.markers)
    assert len(png) > 10
    # the same parts at the same steps; poses equal to well under a millimetre (the two grey
    # conversions round differently)
    assert png[["step", "part", "n_markers"]].equals(raw[["step", "part", "n_markers"]])
    np.testing.assert_allclose(raw[["tx", "ty", "tz"]], png[["tx", "ty", "tz"]], atol=5e-4)


def test_topic_of_the_wrong_type(fast_log: Path) -> None:
    with pytest.raises(LogFormatError, match=r"topic /fiducials/observed .* has type tf2_msgs/msg/TFMessage; --command-topic expects JointState"):
        extract(fast_log, ExtractParams(command_topic=C.TOPIC_OBSERVED))
    with pytest.raises(ConfigError, match="--settle-ms must be a finite"):
        extract(fast_log, ExtractParams(settle_ms=math.nan))


def test_truncated_before_any_chunk(fast_log: Path, tmp_path: Path) -> None:
    cut = tmp_path / "stub.mcap"
    cut.write_bytes(fast_log.read_bytes()[:2000])
    with pytest.raises(LogFormatError, match="no complete messages .*truncated before its first complete chunk"):
        extract(cut)


def test_measurements_bad_joint_names_and_zero_quaternion(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="repeated name"):
        import_measurements(MEASUREMENTS, joint_names=["a", "a"])
    bad = tmp_path / "m.yaml"
    bad.write_text("'1': {pose: {x: 1, y: 0, z: 1, qx: 0, qy: 0, qz: 0, qw: 0}, target_joints: [0.1]}\n")
    with pytest.raises(InputFileError, match="quaternion .* is zero"):
        import_measurements(bad)
