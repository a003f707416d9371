"""Logs written the way other people's tools write them, made from a recorder log.

`repack_as_realsense_bag` turns a rendered log into a ROS 2 bag (rosbags' writer) with the topics a
RealSense driver and a robot publish, no attachments, no ground truth and no scenario events: what a
user with tags stuck on a real arm has. `write_tag_array_bag` writes a tag detector's output
(apriltag_ros ``AprilTagDetectionArray``, one detection per tag id) for the same steps.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from pipeline.io import contracts as C
from pipeline.transforms import pose_from_matrix

#: the topics of a RealSense camera driver and a robot's command topic
REALSENSE_IMAGE = "/camera/color/image_raw/compressed"
REALSENSE_INFO = "/camera/color/camera_info"
ROBOT_COMMAND = "/joint_command"
TAG_TOPIC = "/tag_detections"
OPTICAL_FRAME = "camera_color_optical_frame"
APRILTAG_ROS = ("apriltag_ros/msg/AprilTagDetection", "int32[] id\nfloat64[] size\n"
                "geometry_msgs/PoseWithCovarianceStamped pose\n")


def _typestore():  # type: ignore[no-untyped-def]
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(APRILTAG_ROS[1], APRILTAG_ROS[0]))
    store.register(get_types_from_msg("std_msgs/Header header\nAprilTagDetection[] detections\n",
                                      "apriltag_ros/msg/AprilTagDetectionArray"))
    return store


def repack_as_realsense_bag(src: Path, dst: Path) -> int:
    """Copy `src`'s frames, camera info and commands into a ROS 2 bag directory `dst` under the
    RealSense driver's topic names and frame id; returns the number of frames."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Writer

    store = _typestore()
    wanted = {C.TOPIC_IMAGE: REALSENSE_IMAGE, C.TOPIC_CAMERA_INFO: REALSENSE_INFO, C.TOPIC_COMMAND: ROBOT_COMMAND}
    frames = 0
    with AnyReader([Path(src)], default_typestore=store) as reader, Writer(Path(dst), version=8) as writer:
        conns = [c for c in reader.connections if c.topic in wanted]
        out = {c.topic: writer.add_connection(wanted[c.topic], c.msgtype, typestore=store) for c in conns}
        for conn, t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic != C.TOPIC_COMMAND:
                msg.header.frame_id = OPTICAL_FRAME
            frames += conn.topic == C.TOPIC_IMAGE
            writer.write(out[conn.topic], t, store.serialize_cdr(msg, conn.msgtype))
    return frames


def write_tag_array_bag(dst: Path, commands: Iterable[tuple[int, list[str], np.ndarray]],
                        tags: Mapping[int, Mapping[int, np.ndarray]], *, size: float) -> None:
    """A ROS 2 bag with ``/joint_command`` and an apriltag_ros ``/tag_detections`` message per
    command: `commands` (t_ns, joint names, positions), `tags` t_ns -> tag id -> camera-from-tag."""
    from rosbags.rosbag2 import Writer

    store = _typestore()
    T = store.types
    array = "apriltag_ros/msg/AprilTagDetectionArray"
    with Writer(Path(dst), version=8) as w:
        c_cmd = w.add_connection(ROBOT_COMMAND, "sensor_msgs/msg/JointState", typestore=store)
        c_tag = w.add_connection(TAG_TOPIC, array, typestore=store)
        for t_ns, names, positions in commands:
            stamp = T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
            header = T["std_msgs/msg/Header"](stamp=stamp, frame_id=OPTICAL_FRAME)
            cmd = T["sensor_msgs/msg/JointState"](header=header, name=list(names),
                                                  position=np.asarray(positions, dtype=np.float64),
                                                  velocity=np.zeros(0), effort=np.zeros(0))
            dets = []
            for tag_id, pose in sorted(tags.get(t_ns, {}).items()):
                tv, qv = pose_from_matrix(pose)
                p = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](*map(float, tv)),
                                                orientation=T["geometry_msgs/msg/Quaternion"](*map(float, qv)))
                stamped = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                    header=header, pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=p, covariance=np.zeros(36)))
                dets.append(T[APRILTAG_ROS[0]](id=np.array([tag_id], dtype=np.int32), size=np.array([size]),
                                               pose=stamped))
            w.write(c_cmd, t_ns, store.serialize_cdr(cmd, "sensor_msgs/msg/JointState"))
            w.write(c_tag, t_ns, store.serialize_cdr(T[array](header=header, detections=dets), array))


#: ros2_control's forward position controller's command topic, and JointTrajectoryController's
ARRAY_COMMAND = "/forward_position_controller/commands"
TRAJECTORY_COMMAND = "/joint_trajectory_controller/joint_trajectory"
MEASURED = "/joint_states"


def ros2_control_urdf(urdf: str, joints: Iterable[str]) -> str:
    """`urdf` with a ``<ros2_control>`` block giving `joints` a position command interface (as a robot's
    description for ros2_control has)."""
    block = "".join(f'<joint name="{j}"><command_interface name="position"/><state_interface name="position"/>'
                    "</joint>" for j in joints)
    return urdf.replace("</robot>", f'<ros2_control name="arm" type="system">{block}</ros2_control></robot>')


def repack_commands_as(src: Path, dst: Path, kind: str, *, robot_description: str | None = None) -> int:
    """Copy a fast-mode log's observed poses (``/fiducials/observed``) and measured joint states (as
    ``/joint_states``, efforts included) into a ROS 2 bag directory `dst`, with its commands as a robot
    publishes them: ``JointState`` on `ROBOT_COMMAND`, ros2_control's ``Float64MultiArray`` on
    `ARRAY_COMMAND` (no joint names: `robot_description`, if given, is published on
    ``/robot_description`` first) or a one-point ``JointTrajectory`` on `TRAJECTORY_COMMAND`. Returns
    the number of commands."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Writer

    store = _typestore()
    T = store.types
    topic = {"JointState": ROBOT_COMMAND, "Float64MultiArray": ARRAY_COMMAND, "JointTrajectory": TRAJECTORY_COMMAND}[kind]
    typename = {"JointState": "sensor_msgs/msg/JointState", "Float64MultiArray": "std_msgs/msg/Float64MultiArray",
                "JointTrajectory": "trajectory_msgs/msg/JointTrajectory"}[kind]
    n = 0
    with AnyReader([Path(src)], default_typestore=store) as reader, Writer(Path(dst), version=8) as writer:
        conns = [c for c in reader.connections if c.topic in (C.TOPIC_COMMAND, C.TOPIC_OBSERVED, C.TOPIC_JOINT_STATE)]
        c_cmd = writer.add_connection(topic, typename, typestore=store)
        c_obs = writer.add_connection(C.TOPIC_OBSERVED, C.TYPE_TF, typestore=store)
        c_js = writer.add_connection(MEASURED, C.TYPE_JOINT_STATE, typestore=store)
        if robot_description is not None:
            c_rd = writer.add_connection(C.TOPIC_ROBOT_DESCRIPTION, C.TYPE_STRING, typestore=store)
            writer.write(c_rd, 0, store.serialize_cdr(T["std_msgs/msg/String"](data=robot_description),
                                                      C.TYPE_STRING))
        for conn, t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == C.TOPIC_OBSERVED:
                writer.write(c_obs, t, raw)
                continue
            if conn.topic == C.TOPIC_JOINT_STATE:
                msg.effort = np.zeros(len(msg.name))
                writer.write(c_js, t, store.serialize_cdr(msg, C.TYPE_JOINT_STATE))
                continue
            n += 1
            if kind == "JointState":
                out = msg
            elif kind == "Float64MultiArray":
                layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
                out = T["std_msgs/msg/Float64MultiArray"](layout=layout, data=np.asarray(msg.position, dtype=np.float64))
            else:
                zero = T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0)
                point = T["trajectory_msgs/msg/JointTrajectoryPoint"](
                    positions=np.asarray(msg.position, dtype=np.float64), velocities=np.zeros(0),
                    accelerations=np.zeros(0), effort=np.zeros(0), time_from_start=zero)
                header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                                                  frame_id="")
                out = T["trajectory_msgs/msg/JointTrajectory"](header=header, joint_names=list(msg.name),
                                                               points=[point])
            writer.write(c_cmd, t, store.serialize_cdr(out, typename))
    return n
