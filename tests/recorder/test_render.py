"""Rendered camera frames: they decode, and the markers in them are where the log says they are."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline import logs as L
from pipeline.transforms import matrix_from_pose, transform_from_ros
from recorder.babble import ObserveMode
from tests.helpers import record_log

pytestmark = pytest.mark.sim


def _detections(path: Path) -> tuple[dict[str, float], np.ndarray, int]:
    """Per part: fraction of frames with at least one marker detected; corner errors (px) of
    the detections against the ground-truth projection; frames decoded."""
    reader = L.LogReader(path)
    layout = reader.header().json_attachment(L.ATTACHMENT_FIDUCIALS)
    markers = {}
    for part in layout["parts"]:
        for m in part["markers"]:
            markers[m["id"]] = (part["name"], matrix_from_pose(m["part_from_marker"]["t"], m["part_from_marker"]["q"]),
                                m["size"])
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, layout["dictionary"])),
                                       cv2.aruco.DetectorParameters())
    K, truth, frames = None, {}, 0
    seen: dict[str, int] = {p["name"]: 0 for p in layout["parts"]}
    errors = []
    for m in reader.messages([L.TOPIC_CAMERA_INFO, L.TOPIC_GROUND_TRUTH, L.TOPIC_IMAGE]):
        if m.topic == L.TOPIC_CAMERA_INFO:
            K = np.array(m.message.k).reshape(3, 3)
        elif m.topic == L.TOPIC_GROUND_TRUTH:
            truth = {t.child_frame_id: transform_from_ros(t.transform) for t in m.message.transforms}
        else:
            img = cv2.imdecode(np.frombuffer(m.message.data, np.uint8), cv2.IMREAD_COLOR)
            assert img is not None and img.shape == (480, 640, 3)
            frames += 1
            corners, ids, _ = detector.detectMarkers(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
            parts_here = set()
            for c, i in zip(corners, [] if ids is None else ids.ravel()):
                assert i in markers, f"marker {i} is not in the layout"
                part, part_from_marker, s = markers[i]
                parts_here.add(part)
                h = s / 2
                corners3d = np.array([[-h, h, 0, 1], [h, h, 0, 1], [h, -h, 0, 1], [-h, -h, 0, 1]]).T
                p = K @ (truth[part] @ part_from_marker @ corners3d)[:3]
                errors.append(np.linalg.norm((p[:2] / p[2]).T - c[0], axis=1))
            for part in parts_here:
                seen[part] += 1
    return {p: n / frames for p, n in seen.items()}, np.concatenate(errors), frames


@pytest.fixture(scope="module")
def rendered_sturm6(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("render") / "sturm6.mcap"
    record_log(path, arm="sturm6", steps=40, seed=0, observe=ObserveMode.CAMERA)
    return path


def test_markers_are_detectable_and_where_the_log_says(rendered_sturm6: Path) -> None:
    rates, errors, frames = _detections(rendered_sturm6)
    assert frames == 40
    # plain OpenCV defaults already find every part in most frames (self-occlusion takes the rest)
    assert np.mean(list(rates.values())) > 0.75, rates
    assert min(rates.values()) > 0.5, rates
    # rendered corners match the layout + ground truth + CameraInfo to the detector's half pixel
    assert np.median(errors) < 1.0 and np.percentile(errors, 95) < 2.5


def test_planar_arm_markers_always_seen(tmp_path: Path) -> None:
    path = tmp_path / "sturm2.mcap"
    record_log(path, arm="sturm2", steps=20, seed=1, observe=ObserveMode.CAMERA, image_format="jpeg")
    rates, errors, _ = _detections(path)
    assert min(rates.values()) >= 0.9, rates
    assert np.median(errors) < 1.0


def test_moved_camera_still_sees_the_arm(tmp_path: Path) -> None:
    path = tmp_path / "moved.mcap"
    summary = record_log(path, arm="sturm6", scenario="camera-moved", steps=215, seed=0, teleport=True)
    assert summary.events and summary.events[0]["kind"] == "move-camera"
    info = [m.message for m in L.LogReader(path).messages([L.TOPIC_CAMERA_INFO])]
    assert list(info[0].k) == list(info[-1].k)  # intrinsics unchanged: only the pose moved
    assert min(summary.in_view_rate.values()) > 0.95
