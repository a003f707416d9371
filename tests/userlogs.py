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
