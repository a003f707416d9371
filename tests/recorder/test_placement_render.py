"""`recorder placement` checked by what the camera really sees: the prediction's geometry, rendered rates,
a hidden cube, the auto placement's warning and bad input."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from recorder.arms import CameraSpec, FiducialKind, FiducialSpec
from recorder.placement import auto_fiducials
from recorder.sim import CameraModel
from recorder.visibility import DetectionLimits, predicted_visibility
from tests.helpers import run_main

SO100 = Path(__file__).parents[1] / "data" / "so100.urdf"


def _camera() -> CameraModel:
    """A 640x480 camera at the origin looking along world +x (optical z), 60 degrees vertical."""
    cam = CameraModel.from_spec(CameraSpec(eye=(0.0, 0.0, 0.0), target=(1.0, 0.0, 0.0), fov_deg=60.0))
    return cam


def _facing_camera(cam: CameraModel, distance: float, yaw_deg: float = 0.0) -> np.ndarray:
    """cam_from_part of a cube straight ahead whose +x face turns to the camera, turned by `yaw_deg` about
    the camera's vertical axis (optical y)."""
    out = np.eye(4)
    # part +x -> camera -z (towards the camera), part +z -> camera -y (up in the image)
    r = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
    a = np.radians(yaw_deg)
    turn = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    out[:3, :3] = turn @ r
    out[:3, 3] = (0.0, 0.0, distance)
    return out


def _cube(part: str, size: float) -> FiducialSpec:
    return FiducialSpec(part, "link", FiducialKind.CUBE, size, np.eye(4), (0, 1, 2, 3, 4))


def test_the_prediction_asks_for_pixels_angle_and_a_clear_line_of_sight() -> None:
    cam = _camera()
    cube = _cube("a", 0.06)
    limits = DetectionLimits()
    # seen face-on from 1 m: about 25 px across, one face: the chance of a large marker
    assert predicted_visibility(cam, (cube,), (_facing_camera(cam, 1.0),)) == [pytest.approx(limits.marker_rate)]
    # turned 40 degrees: two faces seen obliquely, better than one
    assert predicted_visibility(cam, (cube,), (_facing_camera(cam, 1.0, 40.0),))[0] > limits.marker_rate + 0.01
    # the same cube 6 m away is a few pixels across: the ray test alone would count it
    assert predicted_visibility(cam, (cube,), (_facing_camera(cam, 6.0, 40.0),)) == [0.0]
    # at 2.5 m its face-on marker is about 10 px: a small chance, none with a higher minimum
    assert 0.0 < predicted_visibility(cam, (cube,), (_facing_camera(cam, 2.5),))[0] < 0.3
    assert predicted_visibility(cam, (cube,), (_facing_camera(cam, 2.5),), limits=DetectionLimits(min_side_px=11)) == [0.0]
    # turned 80 degrees about the vertical, an edge towards the camera: the +x face is too oblique, but the
    # side face then faces the camera within 10 degrees
    assert predicted_visibility(cam, (cube,), (_facing_camera(cam, 1.0, 80.0),)) == [pytest.approx(limits.marker_rate)]
    # a larger cube right in front of it hides it; the one in front is not hidden
    blocker = _cube("b", 0.15)
    seen = predicted_visibility(cam, (cube, blocker), (_facing_camera(cam, 1.0, 40.0), _facing_camera(cam, 0.6, 40.0)))
    assert seen[0] == 0.0 and seen[1] > 0.9
    # the arm hides everything: nothing counts
    assert predicted_visibility(cam, (cube,), (_facing_camera(cam, 1.0, 40.0),), lambda pts: True) == [0.0]
    # a flat marker seen from behind never counts
    flat = FiducialSpec("f", "link", FiducialKind.MARKER, 0.06, np.eye(4), (0,))
    front = _facing_camera(cam, 1.0) @ np.array([[0, 0, 1.0, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]])
    back = _facing_camera(cam, 1.0) @ np.array([[0, 0, -1.0, 0], [0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    assert predicted_visibility(cam, (flat,), (front,)) == [pytest.approx(limits.marker_rate)]
    assert predicted_visibility(cam, (flat,), (back,)) == [0.0]


@pytest.mark.sim
def test_placement_renders_and_reports_a_rate_per_part() -> None:
    out = run_main(["placement", "sturm2", "--configurations", "8", "--render", "8", "--json"], program="recorder")
    assert out.exit_code == 0, out.output
    report = json.loads(out.stdout)
    assert report["rendered_frames"] == 8 and len(report["parts"]) == 5
    for p in report["parts"]:
        assert 0.0 <= p["rendered"] <= 1.0 and 0.0 <= p["visible"] <= 1.0
        assert p["rendered"] * 8 == pytest.approx(round(p["rendered"] * 8))  # a count of frames
    assert max(p["rendered"] for p in report["parts"]) > 0.5  # the planar arm's markers face the camera
    assert "posed in" in out.stderr and "rendered" in out.stderr
    skipped = run_main(["placement", "sturm2", "--configurations", "4", "--render", "0", "--json"], program="recorder")
    assert skipped.exit_code == 0 and all(p["rendered"] is None for p in json.loads(skipped.stdout)["parts"])


@pytest.mark.sim
def test_a_cube_inside_its_link_is_posed_in_no_frame_and_warned_about(tmp_path: Path) -> None:
    placement = {"urdf": str(SO100), "commanded_joints": ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex"],
                 "fiducials": [
                     {"part": "buried", "link": "base", "kind": "cube", "marker_size": 0.02, "xyz": [0.0, 0.0, 0.025]},
                     {"part": "wrist", "link": "wrist", "kind": "cube", "marker_size": 0.045,
                      "xyz": [0.03, -0.05, 0.0], "rpy_deg": [90.0, 0.0, 0.0]}]}
    path = tmp_path / "buried.yaml"
    path.write_text(yaml.safe_dump(placement))
    out = run_main(["placement", str(SO100), "--fiducials", str(path), "--configurations", "10", "--render", "10",
                    "--json"], program="recorder")
    assert out.exit_code == 0, out.output
    seen = {p["part"]: p for p in json.loads(out.stdout)["parts"]}
    assert seen["buried"]["rendered"] == 0.0 and seen["buried"]["visible"] <= 0.1
    assert seen["wrist"]["rendered"] > 0.0
    warned = [line for line in out.stderr.splitlines() if line.startswith("recorder: warning: part buried ")]
    assert len(warned) == 1 and "posed in only 0% of 10 rendered frames" in warned[0]
    assert not any(line.startswith("recorder: warning: part wrist is posed") for line in out.stderr.splitlines())


@pytest.mark.sim
def test_auto_placement_warns_about_a_part_the_camera_cannot_pose(tmp_path: Path) -> None:
    # the camera 9 m away: every cube is a few pixels across, whatever its size or side
    far = CameraSpec(eye=(7.0, -6.0, 5.0), target=(0.0, 0.0, 0.2))
    warnings: list[str] = []
    placed = auto_fiducials(SO100, ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex"), far,
                            configurations=16, render=4, warn=warnings.append)
    assert len(warnings) == len(placed) >= 1
    for fid, line in zip(placed, warnings):
        assert "\n" not in line and fid.part in line and "posed in only 0% of 4 rendered" in line


@pytest.mark.sim
def test_auto_placement_grows_a_cube_the_camera_sees_too_small() -> None:
    # the SO-100's links are 3-4 cm wide: the size rule's 4 cm cube is under 10 px on its side at 1.6 m
    placed = auto_fiducials(SO100, ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex"), CameraSpec(),
                            configurations=24, render=0, warn=None)
    assert all(f.face_size > 0.04 + 1e-9 for f in placed)


def test_a_negative_render_count_is_a_usage_error() -> None:
    out = run_main(["placement", "sturm2", "--render", "-1"], program="recorder")
    assert out.exit_code == 2 and "Invalid value for '--render'" in out.output and "Traceback" not in out.output
