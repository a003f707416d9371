"""Pre-detected tags: logs whose detector already published AprilTagDetectionArray messages (apriltag_ros
for ROS 1 and 2, isaac_ros), decoded from the type definitions the log carries; one part per tag id."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.errors import LogFormatError
from pipeline.perception.extraction import ExtractParams
from pipeline.stages.extract import extract
from pipeline.transforms import CAMERA_FRAME, matrix_from_pose, matrix_from_rotvec, pose_from_matrix
from tests.helpers import run_main

N = 40
APRILTAG_ROS = ("apriltag_ros/msg/AprilTagDetection", "int32[] id\nfloat64[] size\n"
                "geometry_msgs/PoseWithCovarianceStamped pose\n")
ISAAC_ROS = ("isaac_ros_apriltag_interfaces/msg/AprilTagDetection", "string family\nint32 id\n"
             "geometry_msgs/Point center\ngeometry_msgs/Point[4] corners\n"
             "geometry_msgs/PoseWithCovarianceStamped pose\n")
CORNERS_ONLY = ("apriltag_msgs/msg/AprilTagDetection", "string family\nint32 id\nint32 hamming\n"
                "float32 goodness\nfloat32 decision_margin\n")


def typestore(detection: tuple[str, str], ros_version: int):  # type: ignore[no-untyped-def]
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros_version == 2 else Stores.ROS1_NOETIC)
    name, text = detection
    array = name.replace("AprilTagDetection", "AprilTagDetectionArray")
    store.register(get_types_from_msg(text, name))
    store.register(get_types_from_msg("std_msgs/Header header\nAprilTagDetection[] detections\n", array))
    return store, array


def scene(k: int) -> tuple[float, dict[str, np.ndarray]]:
    """Command and true tag poses at step k: tag 3 fixed to the camera's world, tag 7 on a link that
    turns with the command about a vertical axis 0.2 m beside it, tag 9 seen twice only, a bundle (1, 2)."""
    q = math.sin(0.37 * k) * 1.2
    base = np.eye(4)
    base[:3, 3] = (0.1, 0.0, 1.2)
    link = base @ matrix_from_rotvec(np.array([0.0, q, 0.0]))
    tag7 = link.copy()
    tag7[:3, 3] += link[:3, :3] @ np.array([0.2, 0.0, 0.0])
    poses = {"3": base, "7": tag7, "1_2": base @ matrix_from_rotvec(np.array([0.3, 0.0, 0.0]))}
    if k in (5, 17):
        poses["9"] = base
    return q, poses


def detection(style: tuple[str, str], key: str, pose: np.ndarray, t_ns: int) -> dict[str, Any]:
    t, qv = pose_from_matrix(pose)
    stamped = {"header": {"stamp": {"sec": t_ns // 10**9, "nanosec": t_ns % 10**9}, "frame_id": CAMERA_FRAME},
               "pose": {"pose": {"position": dict(zip("xyz", map(float, t))),
                                 "orientation": dict(zip("xyzw", map(float, qv)))},
                        "covariance": [0.0] * 36}}
    ids = [int(i) for i in key.split("_")]
    if style is APRILTAG_ROS:
        return {"id": ids, "size": [0.05] * len(ids), "pose": stamped}
    point = {"x": 0.0, "y": 0.0, "z": 0.0}
    return {"family": "tag36h11", "id": ids[0], "center": point, "corners": [point] * 4, "pose": stamped}


def write_mcap(path: Path, style: tuple[str, str], *, keys: tuple[str, ...] = ("3", "7", "9", "1_2")) -> None:
    from mcap_ros2.writer import Writer

    from pipeline.io.logs import msgdef

    store, array = typestore(style, 2)
    with open(path, "wb") as f:
        w = Writer(f)
        cmd = w.register_msgdef("sensor_msgs/msg/JointState", msgdef("sensor_msgs/msg/JointState"))
        tags = w.register_msgdef(array, store.generate_msgdef(array, ros_version=2)[0])
        for k in range(N):
            t = (k + 1) * 10**9
            q, poses = scene(k)
            header = {"stamp": {"sec": k + 1, "nanosec": 0}, "frame_id": CAMERA_FRAME}
            w.write_message("/joint_command", cmd, {"header": header, "name": ["j1"], "position": [q],
                                                    "velocity": [], "effort": []}, log_time=t, publish_time=t)
            dets = [detection(style, key, pose, t) for key, pose in poses.items() if key in keys and
                    (style is APRILTAG_ROS or "_" not in key)]
            w.write_message("/tag_detections", tags, {"header": header, "detections": dets}, log_time=t,
                            publish_time=t)
        w.finish()


def write_bag(path: Path, ros_version: int) -> None:
    """A ROS 1 ``.bag`` or a ROS 2 bag directory (rosbags' writers, which store the definitions)."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2

    store, array = typestore(APRILTAG_ROS, ros_version)
    T = store.types
    serialize = store.serialize_ros1 if ros_version == 1 else store.serialize_cdr
    with (Writer1(path) if ros_version == 1 else Writer2(path, version=8)) as w:
        c_cmd = w.add_connection("/joint_command", "sensor_msgs/msg/JointState", typestore=store)
        c_tag = w.add_connection("/tag_detections", array, typestore=store)
        for k in range(N):
            t = (k + 1) * 10**9
            q, poses = scene(k)
            stamp = T["builtin_interfaces/msg/Time"](sec=k + 1, nanosec=0)
            header = T["std_msgs/msg/Header"](**({"seq": k} if ros_version == 1 else {}), stamp=stamp,
                                              frame_id=CAMERA_FRAME)
            cmd = T["sensor_msgs/msg/JointState"](header=header, name=["j1"], position=np.array([q]),
                                                  velocity=np.zeros(0), effort=np.zeros(0))
            dets = []
            for key, pose in poses.items():
                tv, qv = pose_from_matrix(pose)
                p = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](*map(float, tv)),
                                                orientation=T["geometry_msgs/msg/Quaternion"](*map(float, qv)))
                stamped = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                    header=header, pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=np.zeros(36)))
                ids = np.array([int(i) for i in key.split("_")], dtype=np.int32)
                dets.append(T[APRILTAG_ROS[0]](id=ids, size=np.full(len(ids), 0.05), pose=stamped))
            w.write(c_cmd, t, serialize(cmd, "sensor_msgs/msg/JointState"))
            w.write(c_tag, t, serialize(T[array](header=header, detections=dets), array))


@pytest.mark.parametrize("kind", ["apriltag_ros-ros2", "isaac_ros-ros2", "apriltag_ros-ros1", "apriltag_ros-rosbag2"])
def test_tag_detections_become_parts(tmp_path: Path, kind: str) -> None:
    if kind.endswith("ros1"):
        log = tmp_path / "tags.bag"
        write_bag(log, 1)
    elif kind.endswith("rosbag2"):
        log = tmp_path / "tags"
        write_bag(log, 2)
    else:
        log = tmp_path / "tags.mcap"
        write_mcap(log, APRILTAG_ROS if kind.startswith("apriltag") else ISAAC_ROS)
    # tags 3 and 1_2 sit on one rigid body: one part, named after the lower, posed from both
    result = extract(log, ExtractParams(command_topic="/joint_command", observed_topic="/tag_detections"))
    s = result.summary
    isaac = kind.startswith("isaac")
    assert s.source == "poses" and s.steps == N and s.parts == ["tag_3" if isaac else "tag_1_2", "tag_7"]
    assert s.parts_left_out == {"tag_9": 2 / N}  # seen in 5 % of the steps, below --min-visibility
    if not isaac:
        assert s.bundles["tag_1_2"].markers == ["tag_1_2", "tag_3"] and s.bundle_warnings == []
        assert max(s.bundles["tag_1_2"].residual_mm.values()) < 1e-6  # type: ignore[type-var]
        obs = result.observations.to_pandas()
        rows = obs[obs.part == "tag_1_2"]
        assert len(rows) == N and set(rows.n_markers) == {2}
        for _, row in rows.iloc[[0, 20]].iterrows():  # the frame: 1_2's orientation at the tags' centre
            pose = matrix_from_pose([row.tx, row.ty, row.tz], [row.qx, row.qy, row.qz, row.qw])
            np.testing.assert_allclose(pose, scene(0)[1]["1_2"], atol=1e-9)
    # --no-bundles: one tag id, one part, posed as the detector said
    result = extract(log, ExtractParams(command_topic="/joint_command", observed_topic="/tag_detections",
                                        bundles=False))
    s = result.summary
    bundle = [] if isaac else ["tag_1_2"]
    assert s.parts == [*bundle, "tag_3", "tag_7"] and s.bundles == {}
    obs = result.observations.to_pandas()
    for k in (0, 11, 39):
        _, truth = scene(k)
        for part in ("tag_3", "tag_7"):
            row = obs[(obs.step == k) & (obs.part == part)].iloc[0]
            pose = matrix_from_pose([row.tx, row.ty, row.tz], [row.qx, row.qy, row.qz, row.qw])
            np.testing.assert_allclose(pose, truth[part[4:]], atol=1e-9)
    # with --min-visibility 0 the rare tag stays
    kept = extract(log, ExtractParams(command_topic="/joint_command", observed_topic="/tag_detections",
                                      min_visibility=0.0))
    assert "tag_9" in kept.summary.parts and kept.summary.parts_left_out == {}


def test_tag_parts_learn_their_structure(tmp_path: Path) -> None:
    log = tmp_path / "tags.mcap"
    write_mcap(log, ISAAC_ROS)
    out = run_main(["extract", str(log), "-o", str(tmp_path / "ex"), "--command-topic", "/joint_command",
                    "--observed-topic", "/tag_detections", "--json"])
    assert out.exit_code == 0, out.output
    assert "left out 1 part(s) seen in fewer than 20% of the steps: tag_9 (5%)" in out.output
    assert json.loads(out.stdout)["parts_left_out"] == {"tag_9": 0.05}
    out = run_main(["fit", str(tmp_path / "ex"), "-o", str(tmp_path / "m"), "--theta-t", "0.01",
                    "--theta-r-deg", "1", "--test-every", "4"])
    assert out.exit_code == 0, out.output
    out = run_main(["select", str(tmp_path / "m"), "--json"])
    assert out.exit_code == 0, out.output
    edges = {e["child"]: (e["parent"], e["actions"]) for e in json.loads(out.stdout)["edges"]}
    assert edges == {"tag_3": (CAMERA_FRAME, []), "tag_7": ("tag_3", ["j1"])}


def test_detections_without_poses_are_refused(tmp_path: Path) -> None:
    from mcap_ros2.writer import Writer

    from pipeline.io.logs import msgdef

    store, array = typestore(CORNERS_ONLY, 2)
    log = tmp_path / "corners.mcap"
    with open(log, "wb") as f:
        w = Writer(f)
        cmd = w.register_msgdef("sensor_msgs/msg/JointState", msgdef("sensor_msgs/msg/JointState"))
        tags = w.register_msgdef(array, store.generate_msgdef(array, ros_version=2)[0])
        header = {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": CAMERA_FRAME}
        w.write_message("/cmd", cmd, {"header": header, "name": ["j1"], "position": [0.0], "velocity": [],
                                      "effort": []}, log_time=10**9, publish_time=10**9)
        det = {"family": "36h11", "id": 4, "hamming": 0, "goodness": 0.0, "decision_margin": 50.0}
        w.write_message("/tags", tags, {"header": header, "detections": [det]}, log_time=10**9, publish_time=10**9)
        w.finish()
    rare = tmp_path / "rare.mcap"
    write_mcap(rare, ISAAC_ROS, keys=("9",))
    with pytest.raises(LogFormatError, match=r"no part is seen in at least 20% of the 40 steps \(the most often seen, "
                                             r"tag_9, in 5%\); lower --min-visibility"):
        extract(rare, ExtractParams(command_topic="/joint_command", observed_topic="/tag_detections"))
    with pytest.raises(LogFormatError, match=r"carries tag detections without poses.*--marker-size"):
        extract(log, ExtractParams(command_topic="/cmd", observed_topic="/tags"))
    out = run_main(["extract", str(log), "-o", str(tmp_path / "x"), "--command-topic", "/cmd",
                    "--observed-topic", "/tags"])
    assert out.exit_code == 1 and out.output.startswith("pipeline: error: ") and out.output.count("\n") == 1
