"""The recorder's /tf, /tf_static and /robot_description: the URDF's forward kinematics (computed
independently with yourdfpy) at the measured joint states, the camera where the ground truth puts it."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.transforms import CAMERA_FRAME, invert, matrix_from_pose, pose_errors, poses_from_tf
from tests.helpers import record_log

yourdfpy = pytest.importorskip("yourdfpy", reason="yourdfpy is a test dependency (pip install -e '.[test]')")


def tf_parents(messages: list[C.LogMessage]) -> dict[str, tuple[str, np.ndarray]]:
    """child -> (parent, parent_from_child) of TFMessages, later messages winning."""
    out = {}
    for m in messages:
        for t in m.message.transforms:
            out[t.child_frame_id] = (t.header.frame_id, poses_from_tf({"transforms": [t]})[t.child_frame_id])
    return out


def world_from(frame: str, tree: dict[str, tuple[str, np.ndarray]]) -> np.ndarray:
    m = np.eye(4)
    while frame != C.WORLD_FRAME:
        parent, parent_from_child = tree[frame]
        m = parent_from_child @ m
        frame = parent
    return m


@pytest.mark.parametrize("arm", ["sturm4", "kuka_iiwa"])
def test_tf_is_the_urdf_forward_kinematics_at_the_measured_joints(arm: str, tmp_path: Path) -> None:
    log = tmp_path / f"{arm}.mcap"
    record_log(log, arm=arm, steps=6, seed=4, teleport=True)
    reader = L.LogReader(log)
    header = reader.header()
    urdf_text = header.attachments[C.ATTACHMENT_URDF].decode()
    truth = header.json_attachment(C.ATTACHMENT_GROUND_TRUTH)
    by_topic: dict[str, list[C.LogMessage]] = {}
    for m in reader.messages():
        by_topic.setdefault(m.topic, []).append(m)
    (description,) = by_topic[C.TOPIC_ROBOT_DESCRIPTION]
    assert description.message.data == urdf_text and description.typename == C.TYPE_STRING
    (static,) = by_topic[C.TOPIC_TF_STATIC]
    assert static.typename == C.TYPE_TF and len(by_topic[C.TOPIC_TF]) == 6
    robot = yourdfpy.URDF.load(io.StringIO(urdf_text), load_meshes=False, build_scene_graph=True,
                               build_collision_scene_graph=False, load_collision_meshes=False)
    links = [link.name for link in robot.robot.links]
    world_from_camera = matrix_from_pose(truth["world_from_camera"]["t"], truth["world_from_camera"]["q"])
    for tf, joints, gt in zip(by_topic[C.TOPIC_TF], by_topic[C.TOPIC_JOINT_STATE], by_topic[C.TOPIC_GROUND_TRUTH]):
        assert tf.log_time_ns == joints.log_time_ns == gt.log_time_ns
        tree = tf_parents([static, tf])
        assert set(links) <= set(tree), "every URDF link is a frame of /tf or /tf_static"
        # yourdfpy's forward kinematics at the measured joint states; hidden (deformation) joints at 0
        robot.update_cfg({**{j: 0.0 for j in robot.actuated_joint_names},
                          **dict(zip(joints.message.name, joints.message.position))})
        root = robot.base_link
        world_from_root = world_from(root, tree)
        for link in links:
            expected = world_from_root @ robot.get_transform(frame_to=link, frame_from=root)
            dt, dr = pose_errors(world_from(link, tree), expected)
            # hidden joints are not measured: they hold at 0 rigidly, up to a sag of hundredths of a degree
            assert dt < 1e-3 and dr < 2e-3, f"{arm} link {link}: /tf is {dt * 1e3:.3f} mm, {np.degrees(dr):.4f} deg off"
        # the camera where the ground truth says, and every part's ground truth on its link's /tf frame
        assert np.allclose(world_from(CAMERA_FRAME, tree), world_from_camera, atol=1e-9)
        cam_from_part = poses_from_tf(gt.message)
        for part, spec in truth["parts"].items():
            link_from_part = matrix_from_pose(spec["link_from_part"]["t"], spec["link_from_part"]["q"])
            via_tf = invert(world_from_camera) @ world_from(spec["link"], tree) @ link_from_part
            dt, dr = pose_errors(via_tf, cam_from_part[part])
            assert dt < 1e-6 and dr < 1e-6, f"{arm} part {part}"


def test_learning_never_reads_the_viewer_topics() -> None:
    for topic in (C.TOPIC_TF, C.TOPIC_TF_STATIC, C.TOPIC_ROBOT_DESCRIPTION):
        assert topic in C.GROUND_TRUTH_TOPICS
    from pipeline.perception.extraction import ExtractParams, plan_extraction

    topics = {t: (C.TYPE_TF, 1) for t in (C.TOPIC_TF, C.TOPIC_TF_STATIC, C.TOPIC_OBSERVED)}
    topics[C.TOPIC_COMMAND] = (C.TYPE_JOINT_STATE, 1)
    plan = plan_extraction(topics, ExtractParams(), log="x.mcap")
    assert not {C.TOPIC_TF, C.TOPIC_TF_STATIC, C.TOPIC_ROBOT_DESCRIPTION} & set(plan.topics)
