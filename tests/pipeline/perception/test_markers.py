from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.perception.markers import (
    CornerRefinement,
    FiducialLayout,
    ImageDetector,
    MarkerDetection,
    PartKind,
    PerceptionParams,
    PoseMethod,
    detect_markers,
    detect_parts,
    dictionary_size,
    estimate_part_poses,
    layout_from_json,
    marker_names_from_yaml,
    marker_parts_layout,
    resolve_dictionary,
    square_corners,
)
from pipeline.transforms import (
    invert,
    matrix_from_rotvec,
    pose_from_matrix,
    poses_from_tf,
    rotation_angle,
)

W, H = 640, 480
K = np.array([[433.0, 0.0, 320.0], [0.0, 433.0, 239.0], [0.0, 0.0, 1.0]])
SUPERSAMPLE = 4
CUBE_FACES = (  # (normal, marker x, marker y) in the cube frame, as the recorder's cubes (no marker on -z)
    ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),
    ((-1, 0, 0), (0, -1, 0), (0, 0, 1)),
    ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
    ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
)


# --- synthetic scenes -------------------------------------------------------------------------
def cube_layout_json(ids: tuple[int, ...] = (0, 1, 2, 3, 4), size: float = 0.075, name: str = "cube",
                     extra_parts: list[dict] | None = None) -> dict:
    half = size * 8 / 6 / 2  # one-cell quiet zone on each side, as the recorder's cubes
    markers = []
    for marker_id, (normal, x_axis, y_axis) in zip(ids, CUBE_FACES):
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2] = x_axis, y_axis, normal
        m[:3, 3] = np.array(normal, dtype=float) * half
        t, q = pose_from_matrix(m)
        markers.append({"id": marker_id, "size": size, "part_from_marker": {"t": t.tolist(), "q": q.tolist()}})
    parts = [{"name": name, "kind": "cube", "markers": markers}] + (extra_parts or [])
    return {"dictionary": "DICT_4X4_50", "marker_frame": "opencv-aruco", "parts": parts}


def flat_part(name: str, marker_id: int, size: float) -> dict:
    return {"name": name, "kind": "marker",
            "markers": [{"id": marker_id, "size": size, "part_from_marker": {"t": [0, 0, 0], "q": [0, 0, 0, 1]}}]}


def cells_across(dictionary: str) -> int:
    """Cells across a marker's black square: its bits and a one-cell black border on each side."""
    return int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)).markerSize) + 2


def marker_texture(marker_id: int, px_per_cell: int = 24, dictionary: str = "DICT_4X4_50") -> np.ndarray:
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    img = cv2.aruco.generateImageMarker(d, marker_id, cells_across(dictionary) * px_per_cell)
    return cv2.copyMakeBorder(img, px_per_cell, px_per_cell, px_per_cell, px_per_cell, cv2.BORDER_CONSTANT, value=255)


def render(faces: list[tuple[int, float, np.ndarray]], background: int = 110, dictionary: str = "DICT_4X4_50"
           ) -> np.ndarray:
    """Grey frame showing each (marker id, size, cam_from_marker) facing the camera, with a one-cell
    white quiet zone; rendered at 4x and area-averaged down (anti-aliased edges, pixel centres at
    integer coordinates in both)."""
    s = SUPERSAMPLE
    k_hi = np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1]]) @ K
    frame = np.full((H * s, W * s), background, np.uint8)
    for marker_id, size, cam_from_marker in faces:
        if cam_from_marker[:3, 2] @ cam_from_marker[:3, 3] >= 0:
            continue  # back-facing
        tex = marker_texture(marker_id, dictionary=dictionary)
        n = tex.shape[0]
        cells = cells_across(dictionary)
        extent = size * (cells + 2) / cells
        # texture pixel (x, y) -> marker plane: pixel centres at integers, the texture spans the face
        tex_to_plane = np.array([[extent / n, 0, -extent / 2 + extent / (2 * n)],
                                 [0, -extent / n, extent / 2 - extent / (2 * n)], [0, 0, 1]])
        plane_to_img = k_hi @ cam_from_marker[:3][:, [0, 1, 3]]
        H_ = plane_to_img @ tex_to_plane
        cv2.warpPerspective(tex, H_, (W * s, H * s), dst=frame, flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_TRANSPARENT)
    return cv2.resize(frame, (W, H), interpolation=cv2.INTER_AREA)


def cube_faces(layout: FiducialLayout, cam_from_part: np.ndarray, part: str = "cube") -> list:
    spec = next(p for p in layout.parts if p.name == part)
    return [(m.marker_id, m.size, cam_from_part @ m.part_from_marker) for m in spec.markers]


def look_at(eye: np.ndarray, target: np.ndarray | None = None) -> np.ndarray:
    """cam_from_world of an OpenCV camera at `eye` looking at `target` (the origin), world z up."""
    up = np.array([0.0, 0.0, 1.0])
    z = (np.zeros(3) if target is None else target) - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    world_from_cam = np.eye(4)
    world_from_cam[:3, 0], world_from_cam[:3, 1], world_from_cam[:3, 2], world_from_cam[:3, 3] = x, y, z, eye
    return invert(world_from_cam)


def errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Translation error (mm) and rotation error (deg)."""
    return (float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]) * 1e3),
            float(np.degrees(rotation_angle(truth[:3, :3].T @ estimate[:3, :3]))))


def marker_pose(distance: float, tilt_deg: float, axis: tuple[float, float, float] = (0.3, 1.0, 0.0),
                offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """cam_from_marker: the marker facing the camera (its z towards it), tilted about `axis`."""
    facing = np.diag([1.0, -1.0, -1.0, 1.0])  # marker z = -camera z, marker y up = -camera y
    a = np.array(axis, dtype=float)
    tilt = matrix_from_rotvec(np.radians(tilt_deg) * a / np.linalg.norm(a))
    out = facing @ tilt
    out[:3, 3] = (offset[0], offset[1], distance)
    return out


# --- layout and parameters --------------------------------------------------------------------
def test_layout_parses_corners_in_part_frame() -> None:
    layout = layout_from_json(cube_layout_json(size=0.09))
    assert layout.part_names == ("cube",)
    part = layout.parts[0]
    assert part.kind is PartKind.CUBE and len(part.markers) == 5
    top = layout.marker(4)
    assert top is not None and layout.part_of(4) is part
    # the +z face: corners at z = half the face side, TL at (-s/2, +s/2)
    np.testing.assert_allclose(top.corners_in_part[:, 2], 0.06, atol=1e-9)
    np.testing.assert_allclose(top.corners_in_part[0, :2], [-0.045, 0.045], atol=1e-9)
    np.testing.assert_allclose(top.part_from_marker @ top.marker_from_part, np.eye(4), atol=1e-12)
    assert layout.marker(7) is None and layout.part_of(7) is None


def test_layout_errors_name_the_problem() -> None:
    with pytest.raises(ConfigError, match=r"no fiducials.json layout.*recorder record"):
        layout_from_json(None)
    with pytest.raises(ConfigError, match=r"fiducials.json: dictionary: .*'DICT_9X9_1'"):
        layout_from_json({**cube_layout_json(), "dictionary": "DICT_9X9_1"})
    dup = cube_layout_json(extra_parts=[flat_part("other", 3, 0.05)])
    with pytest.raises(ConfigError, match=r"marker id 3 is used twice \(also on part 'cube'\)"):
        layout_from_json(dup)
    broken = cube_layout_json()
    del broken["parts"][0]["markers"][1]["size"]
    with pytest.raises(ConfigError, match=r"parts\[0\] \(cube\)\.markers\[1\]: missing key 'size'"):
        layout_from_json(broken)


def test_params_reject_unknown_keys_and_bad_values() -> None:
    assert PerceptionParams.from_mapping({"refinement": "apriltag"}).refinement is CornerRefinement.APRILTAG
    with pytest.raises(ConfigError, match=r"unknown parameter\(s\) \['max_rms'\]"):
        PerceptionParams.from_mapping({"max_rms": 1.0})
    with pytest.raises(ConfigError, match="refinement must be one of"):
        PerceptionParams(refinement="fancy")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="max_rms_px must be positive"):
        PerceptionParams(max_rms_px=0)


# --- single markers ---------------------------------------------------------------------------
FLAT = layout_from_json({"dictionary": "DICT_4X4_50", "parts": [flat_part("plate", 7, 0.075)]})


@pytest.mark.parametrize(("distance", "tilt", "offset"), [(0.5, 0.0, (0.0, 0.0)), (0.5, 35.0, (0.08, -0.05)),
                                                        (0.6, 50.0, (-0.1, 0.06)), (0.45, 25.0, (0.02, 0.1))])
def test_synthetic_marker_recovered_at_its_pose(distance: float, tilt: float, offset: tuple[float, float]) -> None:
    truth = marker_pose(distance, tilt, offset=offset)
    gray = render([(7, 0.075, truth)])
    (obs,) = detect_parts(gray, K, np.zeros(5), FLAT)
    assert obs.part == "plate" and obs.n_markers == 1 and obs.n_corners == 4
    assert obs.method is PoseMethod.SINGLE_MARKER
    t_err, r_err = errors(obs.cam_from_part, truth)
    assert t_err < 2.0 and r_err < 1.0
    assert obs.reprojection_px < 0.3


def test_edge_refined_corners_are_unbiased() -> None:
    """Mean corner error over many poses: no shift, no shrinking (the SUBPIX failure), unlike NONE."""
    rng = np.random.default_rng(3)
    shifts: list[np.ndarray] = []
    radial: list[np.ndarray] = []
    radial_none: list[np.ndarray] = []
    for _ in range(12):
        truth = marker_pose(rng.uniform(0.6, 1.0), rng.uniform(0, 45), axis=tuple(rng.normal(size=3)),
                            offset=tuple(rng.uniform(-0.12, 0.12, 2)))
        gray = render([(7, 0.075, truth)])
        exact = cv2.projectPoints(square_corners(0.075), cv2.Rodrigues(truth[:3, :3])[0], truth[:3, 3], K, None)[0]
        exact = exact.reshape(4, 2)
        outward = exact - exact.mean(0)
        outward /= np.linalg.norm(outward, axis=1, keepdims=True)
        for params, sink in ((PerceptionParams(), radial), (PerceptionParams(refinement=CornerRefinement.NONE),
                                                            radial_none)):
            (det,) = detect_markers(gray, FLAT, params)
            d = det.corners - exact
            sink.append((d * outward).sum(1))
            if sink is radial:
                shifts.append(d)
    shift = np.concatenate(shifts).mean(0)
    assert np.all(np.abs(shift) < 0.05), shift
    assert abs(np.mean(radial)) < 0.05
    assert np.mean(radial_none) < -0.2  # the unrefined quads sit inside the square
    assert np.median(np.abs(np.concatenate(shifts))) < 0.15


def test_unknown_marker_id_is_ignored() -> None:
    truth = marker_pose(0.5, 20.0, offset=(-0.1, 0.0))
    stranger = marker_pose(0.5, 10.0, offset=(0.12, 0.02))
    gray = render([(7, 0.075, truth), (42, 0.075, stranger)])
    all_ids = {d.marker_id for d in detect_markers(gray, layout_from_json(
        {"dictionary": "DICT_4X4_50", "parts": [flat_part("plate", 7, 0.075), flat_part("x", 42, 0.075)]}))}
    assert all_ids == {7, 42}  # both are visible and decodable...
    assert [d.marker_id for d in detect_markers(gray, FLAT)] == [7]  # ...but 42 is not in the layout
    (obs,) = detect_parts(gray, K, None, FLAT)
    assert obs.marker_ids == (7,) and errors(obs.cam_from_part, truth)[0] < 2.0
    # an unknown id handed to the pose stage directly is skipped too
    extra = MarkerDetection(42, np.array([[300.0, 200], [330, 200], [330, 230], [300, 230]]))
    assert [o.part for o in estimate_part_poses([extra], K, None, FLAT)] == []


def test_distortion_is_handled_in_the_pose_stage() -> None:
    dist = np.array([-0.25, 0.08, 0.001, -0.001, 0.0])
    truth = marker_pose(0.7, 30.0, offset=(0.2, 0.12))
    rvec = cv2.Rodrigues(truth[:3, :3])[0]
    corners = cv2.projectPoints(square_corners(0.075), rvec, truth[:3, 3], K, dist)[0].reshape(4, 2)
    (obs,) = estimate_part_poses([MarkerDetection(7, corners)], K, dist, FLAT)
    t_err, r_err = errors(obs.cam_from_part, truth)
    assert t_err < 0.1 and r_err < 0.05
    # without the distortion model the same corners give a visibly wrong pose
    (naive,) = estimate_part_poses([MarkerDetection(7, corners)], K, None, FLAT,
                                   PerceptionParams(max_rms_px=50, max_flip_ratio=1.0))
    assert errors(naive.cam_from_part, truth)[0] > 5.0


def _cube_flip_cases(n: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Small cube faces tilted ~25 deg (a neighbour at ~65 deg): (truth, gray, noisy corners of face 0)."""
    rng = np.random.default_rng(11)
    layout = layout_from_json(cube_layout_json())
    spec = layout.marker(0)
    assert spec is not None
    out = []
    for _ in range(n):
        # camera ~1.6 m away looking at the +x face, 25 deg off its normal: the face is ~20 px wide
        azimuth, elevation = np.radians(rng.choice([-1, 1]) * 25 + rng.normal(0, 3)), np.radians(rng.normal(0, 5))
        eye = 1.6 * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                              np.sin(elevation)])
        cam_from_part = look_at(eye)
        gray = render(cube_faces(layout, cam_from_part))
        exact = (cam_from_part @ spec.part_from_marker)
        corners = cv2.projectPoints(square_corners(spec.size), cv2.Rodrigues(exact[:3, :3])[0], exact[:3, 3], K,
                                    None)[0].reshape(4, 2)
        out.append((cam_from_part, gray, corners + rng.normal(0, 0.3, (4, 2))))
    return out


@pytest.mark.slow
def test_flip_ambiguity_resolved_by_the_cubes_other_faces() -> None:
    """One detected face with noisy corners: where reprojection error picks the wrong flip, the image of
    the neighbouring (undetected) face picks the right one; it never picks a wrong one; and with the
    default parameters a pose is right or absent."""
    layout = layout_from_json(cube_layout_json())
    loose = PerceptionParams(max_flip_ratio=1.0, face_evidence_veto=1e9)  # keep coin tosses, to see them
    flipped_blind = fixed = decided = kept = 0
    for truth, gray, corners in _cube_flip_cases(30):
        detections = [MarkerDetection(0, corners)]
        (blind,) = estimate_part_poses(detections, K, None, layout, loose)  # no image: reprojection only
        (seeing,) = estimate_part_poses(detections, K, None, layout, loose, gray=gray)
        right = errors(seeing.cam_from_part, truth)[1] < 15
        if seeing.method is PoseMethod.SINGLE_MARKER_FACES:
            decided += 1
            assert right, "the face evidence picked the wrong flip"
        if errors(blind.cam_from_part, truth)[1] > 20:
            flipped_blind += 1
            fixed += right
        for obs in estimate_part_poses(detections, K, None, layout, gray=gray):
            kept += 1
            assert errors(obs.cam_from_part, truth)[1] < 15
    assert flipped_blind >= 3  # the cases are genuinely ambiguous
    assert fixed >= 1
    assert decided >= 18 and kept >= 20


def test_single_marker_flip_chosen_by_reprojection() -> None:
    """Small far markers: the two IPPE solutions are tens of degrees apart; with accurate corners the
    one with the lower reprojection error is the right one."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        truth = marker_pose(1.6, rng.uniform(20, 40), axis=(rng.normal(), rng.normal(), 0.0))
        exact = cv2.projectPoints(square_corners(0.075), cv2.Rodrigues(truth[:3, :3])[0], truth[:3, 3], K,
                                  None)[0].reshape(4, 2)
        corners = exact + rng.normal(0, 0.02, (4, 2))
        n, rvecs, _, _ = cv2.solvePnPGeneric(square_corners(0.075), corners, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        assert n == 2
        apart = np.degrees(rotation_angle(cv2.Rodrigues(rvecs[0])[0].T @ cv2.Rodrigues(rvecs[1])[0]))
        assert apart > 30  # a genuine two-fold ambiguity
        (obs,) = estimate_part_poses([MarkerDetection(7, corners)], K, None, FLAT)
        assert errors(obs.cam_from_part, truth)[1] < 3
        assert obs.flip_ratio < PerceptionParams().max_flip_ratio


def test_coin_toss_flips_are_dropped() -> None:
    """Noisy corners on a small far flat marker: what is kept has a clear flip winner; the rest is
    dropped by default, kept with ``max_flip_ratio=1``."""
    rng = np.random.default_rng(8)
    params = PerceptionParams()
    dropped = 0
    for _ in range(40):
        truth = marker_pose(1.6, rng.uniform(15, 35), axis=tuple(rng.normal(size=3)))
        exact = cv2.projectPoints(square_corners(0.075), cv2.Rodrigues(truth[:3, :3])[0], truth[:3, 3], K,
                                  None)[0].reshape(4, 2)
        det = [MarkerDetection(7, exact + rng.normal(0, 0.3, (4, 2)))]
        (loose,) = estimate_part_poses(det, K, None, FLAT, PerceptionParams(max_flip_ratio=1.0))
        kept = estimate_part_poses(det, K, None, FLAT, params)
        if kept:
            assert kept[0].flip_ratio <= params.max_flip_ratio
            np.testing.assert_allclose(kept[0].cam_from_part, loose.cam_from_part)
        else:
            dropped += 1
            assert loose.flip_ratio > params.max_flip_ratio
    assert 5 <= dropped <= 35


# --- clusters ---------------------------------------------------------------------------------
def _corner_view() -> tuple[FiducialLayout, np.ndarray, np.ndarray]:
    """A cube seen from above a corner at 0.8 m: three faces (+x, +y, +z) visible."""
    layout = layout_from_json(cube_layout_json())
    truth = look_at(np.array([0.5, 0.45, 0.45]), np.zeros(3))
    return layout, truth, render(cube_faces(layout, truth))


def test_cube_cluster_fuses_all_visible_faces() -> None:
    layout, truth, gray = _corner_view()
    dets = detect_markers(gray, layout)
    assert sorted(d.marker_id for d in dets) == [0, 1, 4]
    (obs,) = detect_parts(gray, K, None, layout)
    assert obs.method is PoseMethod.CLUSTER and obs.n_markers == 3 and obs.n_corners == 12
    t_err, r_err = errors(obs.cam_from_part, truth)
    assert t_err < 1.5 and r_err < 0.5


@pytest.mark.parametrize("corruption", ["shifted", "rotated-order", "misplaced-duplicate"])
def test_cluster_with_one_wrong_marker_is_still_right(corruption: str) -> None:
    layout, truth, gray = _corner_view()
    dets = detect_markers(gray, layout)
    good = {d.marker_id: d for d in dets}
    expect: tuple[int, ...]
    if corruption == "shifted":  # marker 1's corners moved 12 px (e.g. a misread elsewhere)
        dets = [d if d.marker_id != 1 else MarkerDetection(1, d.corners + [12.0, -5.0]) for d in dets]
        expect = (0, 4)
    elif corruption == "rotated-order":  # marker 1 decoded with the wrong orientation
        dets = [d if d.marker_id != 1 else MarkerDetection(1, np.roll(d.corners, 1, axis=0)) for d in dets]
        expect = (0, 4)
    else:  # a second "marker 2" decoded somewhere in the background
        dets = [*dets, MarkerDetection(2, np.array([[100.0, 100], [125, 101], [124, 126], [99, 125]]))]
        expect = (0, 1, 4)
    (obs,) = estimate_part_poses(dets, K, None, layout, gray=gray)
    assert tuple(sorted(obs.marker_ids)) == expect
    t_err, r_err = errors(obs.cam_from_part, truth)
    assert t_err < 2.0 and r_err < 1.0
    # the clean detections give the same pose
    (clean,) = estimate_part_poses(list(good.values()), K, None, layout)
    assert errors(obs.cam_from_part, clean.cam_from_part)[0] < 2.0


def test_one_bad_corner_is_left_out() -> None:
    layout, truth, gray = _corner_view()
    dets = detect_markers(gray, layout)
    bent = [MarkerDetection(d.marker_id, d.corners + ([[0, 0], [0, 0], [4.0, 3.0], [0, 0]] if d.marker_id == 4 else 0))
            for d in dets]
    (obs,) = estimate_part_poses(bent, K, None, layout)
    assert obs.n_markers == 3 and obs.n_corners == 11
    assert errors(obs.cam_from_part, truth)[0] < 2.0


def test_two_disagreeing_markers_drop_the_part() -> None:
    layout, _, gray = _corner_view()
    dets = [d for d in detect_markers(gray, layout) if d.marker_id in (0, 1)]
    wrong = [d if d.marker_id != 1 else MarkerDetection(1, d.corners + [40.0, 25.0]) for d in dets]
    assert estimate_part_poses(wrong, K, None, layout) == []
    # with conflicts allowed, one of the two markers' poses is reported
    (obs,) = estimate_part_poses(wrong, K, None, layout, PerceptionParams(reject_conflicts=False, max_flip_ratio=1))
    assert obs.n_markers == 1


# --- a rendered log ---------------------------------------------------------------------------
@pytest.mark.sim
def test_rendered_sturm6_log_poses_match_ground_truth(tmp_path: Path) -> None:
    from recorder.babble import ObserveMode
    from tests.helpers import record_log

    path = tmp_path / "run.mcap"
    record_log(path, arm="sturm6", steps=16, seed=1, observe=ObserveMode.CAMERA)
    reader = L.LogReader(path)
    detector = ImageDetector(reader.header().json_attachment(C.ATTACHMENT_FIDUCIALS))
    layout = detector.layout
    K_log = dist = None
    truth: dict[str, np.ndarray] = {}
    t_err, r_err, z_err = [], [], []
    frames = posed = 0
    for msg in reader.messages([C.TOPIC_CAMERA_INFO, C.TOPIC_GROUND_TRUTH, C.TOPIC_IMAGE]):
        if msg.topic == C.TOPIC_CAMERA_INFO:
            K_log, dist = np.array(msg.message.k).reshape(3, 3), np.array(msg.message.d)
        elif msg.topic == C.TOPIC_GROUND_TRUTH:
            truth = poses_from_tf(msg.message)
        else:
            assert K_log is not None
            frames += 1
            found = detector.detect_compressed(bytes(msg.message.data), K_log, dist)
            assert found is not None
            for obs in found:
                posed += 1
                te, re = errors(obs.cam_from_part, truth[obs.part])
                t_err.append(te)
                r_err.append(re)
                z_err.append((obs.cam_from_part[2, 3] - truth[obs.part][2, 3]) * 1e3)
    assert frames == 16
    rate = posed / (frames * len(layout.parts))
    summary = f"posed {rate:.0%}, median {np.median(t_err):.1f} mm / {np.median(r_err):.2f} deg, depth {np.mean(z_err):+.1f} mm"
    assert rate > 0.7, summary
    assert np.median(t_err) < 5.0 and np.median(r_err) < 1.5, summary
    assert abs(np.mean(z_err)) < 5.0, summary  # SUBPIX corners would put this at about +18 mm


def test_image_detector_decodes_frames() -> None:
    truth = marker_pose(0.5, 20.0)
    ok, png = cv2.imencode(".png", render([(7, 0.075, truth)]))
    assert ok
    detector = ImageDetector({"dictionary": "DICT_4X4_50", "parts": [flat_part("plate", 7, 0.075)]})
    found = detector.detect_compressed(png.tobytes(), K)
    assert found is not None and [o.part for o in found] == ["plate"]
    assert errors(found[0].cam_from_part, truth)[0] < 2.0 and found[0].reprojection_px < 0.3
    assert detector.detect_compressed(b"not an image", K) is None


def test_params_are_hashable_and_replaceable() -> None:
    p = dataclasses.replace(PerceptionParams(), refinement=CornerRefinement.APRILTAG)
    assert p.offset_px == (0.445, 0.445) and hash(p) == hash(dataclasses.replace(p))
    assert dataclasses.replace(p, corner_offset_px=(0.1, 0.2)).offset_px == (0.1, 0.2)


# --- hostile image logs (issue 14) -----------------------------------------------------------------
def _image_log(path: Path, frames: list[bytes], infos: list[list[float]], d: list[float] | None = None) -> Path:
    """A hand-made image log: one flat marker part, a command, a camera info (K as given) and the
    frame bytes per step."""
    import json

    with L.LogWriter(path) as w:
        layout = {"dictionary": "DICT_4X4_50", "parts": [flat_part("plate", 7, 0.075)]}
        w.add_attachment(C.ATTACHMENT_FIDUCIALS, json.dumps(layout).encode())
        for k, (frame, k_values) in enumerate(zip(frames, infos)):
            t = 1_000_000_000 * (k + 1)
            w.write(C.TOPIC_COMMAND, C.TYPE_JOINT_STATE, {"header": L.header(t), "name": ["j"], "position": [0.1 * k],
                                                          "velocity": [], "effort": []}, t)
            w.write(C.TOPIC_CAMERA_INFO, C.TYPE_CAMERA_INFO, {
                "header": L.header(t, "camera_optical"), "height": H, "width": W, "distortion_model": "plumb_bob",
                "d": d or [0.0] * 5, "k": k_values, "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": [0.0] * 12,
                "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}, t)
            w.write(C.TOPIC_IMAGE, C.TYPE_COMPRESSED_IMAGE, {"header": L.header(t, "camera_optical"),
                                                             "format": "png", "data": frame}, t)
    return path


def _png(pose: np.ndarray) -> bytes:
    ok, png = cv2.imencode(".png", render([(7, 0.075, pose)]))
    assert ok
    return png.tobytes()


GOOD_K = K.reshape(9).tolist()


@pytest.mark.parametrize("bad_k", [[0.0] * 9, [float("nan")] * 9, [433.0, 0, 320, 0, 0.0, 239, 0, 0, 1],
                                   [433.0, 0, 320, 0, 433.0, 239, 0, 0, 0.0], [1e300, 0, 320, 0, 1e300, 239, 0, 0, 1]])
def test_camera_intrinsics_that_are_not_a_camera_are_dropped(tmp_path: Path, bad_k: list[float]) -> None:
    """Was: camera intrinsics zero or NaN gave cv2.error in perception (and LinAlgError in extract)."""
    from pipeline.stages.extract import extract

    frame = _png(marker_pose(0.5, 20.0))
    log = _image_log(tmp_path / "k.mcap", [frame] * 4, [bad_k, GOOD_K, bad_k, GOOD_K])
    result = extract(log)
    d = result.summary.damage
    assert d.invalid == {"camera_info": 2, "frame_without_intrinsics": 1} and d.steps_lost == 1
    assert result.actions.column("step").to_pylist() == [1, 2, 3]  # step 2 uses the last valid intrinsics
    assert result.observations.column("part").to_pylist() == ["plate"] * 3


def test_an_undecodable_frame_keeps_the_step_numbers_and_is_counted(tmp_path: Path) -> None:
    """Was: an undecodable camera frame was dropped, later steps renumbered, visible only in summary.json."""
    from pipeline.stages.extract import extract
    from tests.helpers import run_main

    frame = _png(marker_pose(0.5, 20.0))
    broken = frame[:60] + bytes(200) + frame[260:]  # a PNG whose chunk CRCs no longer match
    log = _image_log(tmp_path / "u.mcap", [frame, broken, b"GIF89a not a frame", frame], [GOOD_K] * 4)
    result = extract(log)
    assert result.actions.column("step").to_pylist() == [0, 3]
    assert result.summary.undecodable_images == 2 and result.summary.damage.invalid == {"image": 2}
    res = run_main(["extract", str(log), "-o", str(tmp_path / "x")])
    assert res.exit_code == 0 and "dropped as invalid: 2 image; 2 step(s) lost" in res.stderr
    assert "libpng" not in res.stderr  # the frame was refused before libpng saw it


def test_a_decompression_bomb_is_refused_from_its_header() -> None:
    import struct
    import zlib

    from pipeline.perception.images import MAX_IMAGE_PIXELS, ImageTooLarge, compressed_size, decode_gray

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    side = 100_000  # 10 G pixels in a few hundred bytes: zeros compress to nothing
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    bomb = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(bytes(side + 1) * 64)) + \
        chunk(b"IEND", b"")
    assert compressed_size(bomb) == (side, side) and side * side > MAX_IMAGE_PIXELS
    with pytest.raises(ImageTooLarge, match="declares 100000x100000 pixels"):
        decode_gray(bomb)
    ok, jpeg = cv2.imencode(".jpg", np.full((48, 64), 128, np.uint8))
    assert ok and compressed_size(jpeg.tobytes()) == (64, 48)
    assert compressed_size(b"\xff\xd8\xff") is None and compressed_size(b"") is None


# --- markers as parts (no layout) ---------------------------------------------------------------
def test_apriltag_markers_are_parts_of_their_own() -> None:
    """Three AprilTag 36h11 tags, drawn as OpenCV generates them, each found as a part in its own frame."""
    dictionary = resolve_dictionary("tag36h11")
    assert dictionary == "DICT_APRILTAG_36h11" == resolve_dictionary("DICT_APRILTAG_36h11")
    names = marker_names_from_yaml({5: "gripper", 300: {"size": 0.06}}, source="names.yaml")
    layout = marker_parts_layout(dictionary, 0.08, names)
    assert len(layout.parts) == dictionary_size(dictionary) == 587
    truths = {5: marker_pose(0.7, 20.0, offset=(-0.12, 0.0)), 42: marker_pose(0.8, 35.0, offset=(0.1, 0.08)),
              300: marker_pose(0.6, 10.0, axis=(1.0, 0.2, 0.0), offset=(0.06, -0.1))}
    sizes = {5: 0.08, 42: 0.08, 300: 0.06}
    gray = render([(i, sizes[i], T) for i, T in truths.items()], dictionary=dictionary)
    found = {o.part: o for o in ImageDetector(layout).detect(gray, K)}
    assert set(found) == {"gripper", "marker_42", "marker_300"}
    for marker_id, name in ((5, "gripper"), (42, "marker_42"), (300, "marker_300")):
        t_err, r_err = errors(found[name].cam_from_part, truths[marker_id])
        assert found[name].marker_ids == (marker_id,) and t_err < 3.0 and r_err < 1.5, (name, t_err, r_err)
    # the same image read as 4x4 ArUco markers finds nothing, and a wrong size scales the distance
    assert ImageDetector(marker_parts_layout("DICT_4X4_50", 0.08)).detect(gray, K) == []
    wrong = {o.part: o for o in ImageDetector(marker_parts_layout(dictionary, 0.08)).detect(gray, K)}
    assert np.linalg.norm(wrong["marker_300"].cam_from_part[:3, 3]) > 1.2 * np.linalg.norm(truths[300][:3, 3])


def test_marker_names_and_dictionaries_are_checked() -> None:
    with pytest.raises(ConfigError, match=r"--dictionary 'DICT_9X9_1' is not an OpenCV marker dictionary"):
        resolve_dictionary("DICT_9X9_1")
    with pytest.raises(ConfigError, match=r"n.yaml: key 'x' is not a marker id"):
        marker_names_from_yaml({"x": "a"}, source="n.yaml")
    # markers named alike are one part (its bundle learned from the log); a layout of one marker per
    # part cannot hold them
    assert marker_names_from_yaml({1: "a", 2: "a"}, source="n.yaml").names == {1: "a", 2: "a"}
    with pytest.raises(ConfigError, match=r"markers 1 and 2 are both named 'a'; without bundle learning"):
        marker_parts_layout("DICT_4X4_50", 0.05, marker_names_from_yaml({1: "a", 2: "a"}, source="n.yaml"),
                            source="n.yaml")
    with pytest.raises(ConfigError, match=r"marker 3: size must be a positive number of metres, got nan"):
        marker_names_from_yaml({3: {"size": float("nan")}}, source="n.yaml")
    with pytest.raises(ConfigError, match=r"marker 3: unknown key 'colour'"):
        marker_names_from_yaml({3: {"colour": "red"}}, source="n.yaml")
    with pytest.raises(ConfigError, match=r"camera's frame"):
        marker_names_from_yaml({3: "camera_optical"}, source="n.yaml")
    with pytest.raises(ConfigError, match=r"expected a mapping of marker id to part name"):
        marker_names_from_yaml(["a"], source="n.yaml")
    with pytest.raises(ConfigError, match=r"n.yaml: marker id 50 is not in DICT_4X4_50 \(ids 0..49\)"):
        marker_parts_layout("DICT_4X4_50", 0.05, marker_names_from_yaml({50: "a"}, source="n.yaml"), source="n.yaml")
    with pytest.raises(ConfigError, match=r"'marker_4' is the default name of marker 4"):
        marker_parts_layout("DICT_4X4_50", 0.05, marker_names_from_yaml({3: "marker_4"}, source="n.yaml"))
