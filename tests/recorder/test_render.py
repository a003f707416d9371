"""Rendered camera frames: they decode, and the markers in them are where the log says they are."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.transforms import CAMERA_FRAME
from recorder.babble import ObserveMode
from recorder.visibility import marker_visibility
from tests.helpers import record_log

pytestmark = pytest.mark.sim


def _detections(path: Path) -> tuple[dict[str, float], np.ndarray, int]:
    v = marker_visibility(path)
    return v.rate, v.corner_errors_px, v.frames


@pytest.fixture(scope="module")
def rendered_sturm6(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("render") / "sturm6.mcap"
    record_log(path, arm="sturm6", steps=40, seed=0, observe=ObserveMode.CAMERA)
    return path


def test_frames_decode(rendered_sturm6: Path) -> None:
    import cv2

    images = [m.message for m in L.LogReader(rendered_sturm6).messages([C.TOPIC_IMAGE])]
    assert len(images) == 40 and images[0].format == "png" and images[0].header.frame_id == CAMERA_FRAME
    img = cv2.imdecode(np.frombuffer(images[0].data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (960, 1280, 3) and img.std() > 10  # a real picture, not a blank frame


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
    info = [m.message for m in L.LogReader(path).messages([C.TOPIC_CAMERA_INFO])]
    assert list(info[0].k) == list(info[-1].k)  # intrinsics unchanged: only the pose moved
    assert min(summary.in_view_rate.values()) > 0.95


def _pose_errors_mm(path: Path) -> np.ndarray:
    """Translation errors (mm) of every extracted part pose against the log's ground truth."""
    from pipeline.stages.extract import extract
    from pipeline.transforms import poses_from_tf

    truth = [poses_from_tf(m.message) for m in L.LogReader(path).messages([C.TOPIC_GROUND_TRUTH])]
    obs = extract(path).observations.to_pandas()
    return np.array([1e3 * np.linalg.norm(np.array([r.tx, r.ty, r.tz]) - truth[int(r.step)][r.part][:3, 3])
                     for r in obs.itertuples()])


def test_a_supersampled_camera_is_where_its_camera_info_says_and_sharper(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from recorder.cli import cli

    # at 640x480 (sturm6's own camera is 1280x960: supersampled, 2560x1920 renders)
    small = ["record", "--arm", "sturm6", "--steps", "40", "--seed", "0", "--width", "640", "--height", "480"]
    path, plain = tmp_path / "sturm6-ss2.mcap", tmp_path / "sturm6-640.mcap"
    result = CliRunner().invoke(cli, [*small, "--supersample", "2", "-o", str(path)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(cli, [*small, "-o", str(plain)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert L.LogReader(path).header().metadata[C.METADATA_RECORDING]["supersample"] == "2"
    # the principal point of the averaged image: its corners are where the projection puts them
    offsets = marker_visibility(path).corner_offsets_px
    assert np.all(np.abs(np.median(offsets, axis=0)) < 0.1), np.median(offsets, axis=0)
    # averaged pixels carry the edges' sub-pixel positions: extracted poses are more accurate
    fine, coarse = _pose_errors_mm(path), _pose_errors_mm(plain)
    assert fine.size > 0.9 * coarse.size
    assert np.percentile(fine, 95) < 0.8 * np.percentile(coarse, 95)
    bad = CliRunner().invoke(cli, ["record", "--arm", "sturm6", "--steps", "2", "--supersample", "9",
                                   "-o", str(tmp_path / "bad.mcap")])
    assert bad.exit_code == 2 and "'--supersample': 9 is not in the range 1<=x<=4" in bad.output  # a usage error
    assert not (tmp_path / "bad.mcap").exists()
