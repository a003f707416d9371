"""Marker bundles learned from data: markers that move rigidly together are one part."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.perception.bundles import BundleParams, fuse_poses, learn_bundles
from pipeline.transforms import invert, matrix_from_rotvec

#: marker -> (link, link_from_marker): three markers on a static base, three on link 1, two on link 2
LINK_OF = {0: 0, 1: 0, 2: 0, 3: 1, 4: 1, 5: 1, 6: 2, 7: 2}


def _pose(rotvec: tuple[float, float, float], t: tuple[float, float, float]) -> np.ndarray:
    T = matrix_from_rotvec(np.array(rotvec, dtype=np.float64))
    T[:3, 3] = t
    return T


ON_LINK = {0: _pose((0, 0, 0), (0.05, 0, 0)), 1: _pose((0, 1.57, 0), (0, 0.05, 0)), 2: _pose((1.57, 0, 0), (0, 0, 0.05)),
           3: _pose((0, 0, 0), (0.3, 0.05, 0)), 4: _pose((0, -1.57, 0), (0.3, 0, 0.05)),
           5: _pose((0, 0, 3.1), (0.35, 0, 0)), 6: _pose((0, 0, 0), (0.1, 0, 0.04)), 7: _pose((1.57, 0, 0), (0.1, 0.04, 0))}


def world(steps: int = 160, *, seed: int = 0, blocked: tuple[int, int] = (0, 0), noise_m: float = 0.003,
          noise_deg: float = 1.0, flips: float = 0.05) -> tuple[dict[str, dict[int, np.ndarray]],
                                                                 dict[int, list[np.ndarray]]]:
    """Camera-from-marker poses of the three-link arm babbling two joints (joint 2 held still in the
    `blocked` steps), each marker seen in half of the steps, with noise and a few flipped poses;
    and the true camera-from-link poses per step."""
    rng = np.random.default_rng(seed)
    cam_from_base = _pose((0.3, 0.2, 0.1), (0.0, 0.1, 1.2))
    poses: dict[str, dict[int, np.ndarray]] = {str(m): {} for m in LINK_OF}
    truth = {}
    q2_held = 0.4
    for s in range(steps):
        q1, q2 = rng.uniform(-1.5, 1.5, size=2)
        if blocked[0] <= s < blocked[1]:
            q2 = q2_held
        link1 = cam_from_base @ matrix_from_rotvec(np.array([0.0, 0.0, q1]))
        link2 = link1 @ _pose((0, 0, 0), (0.4, 0, 0)) @ matrix_from_rotvec(np.array([0.0, q2, 0.0]))
        links = [cam_from_base, link1, link2]
        truth[s] = links
        for m, k in LINK_OF.items():
            if rng.random() < 0.5:
                continue
            noisy = links[k] @ ON_LINK[m] @ matrix_from_rotvec(rng.normal(0, np.radians(noise_deg), 3))
            noisy[:3, 3] += rng.normal(0, noise_m, 3)
            if rng.random() < flips:
                noisy = noisy @ matrix_from_rotvec(np.array([0.6, 0.0, 0.0]))
            poses[str(m)][s] = noisy
    return poses, truth


def groups(result) -> list[set[int]]:  # type: ignore[no-untyped-def]
    return sorted(({int(k) for k in b.keys} for b in result.bundles), key=min)


def test_rigid_markers_become_one_part_with_their_poses() -> None:
    poses, truth = world(blocked=(60, 100))  # joint 2 held for a quarter of the log: still two parts
    result = learn_bundles(poses, prefix_of={str(m): f"marker_{m}" for m in LINK_OF})
    assert groups(result) == [{0, 1, 2}, {3, 4, 5}, {6, 7}] and result.warnings == ()
    assert [b.name for b in result.bundles] == ["marker_0", "marker_3", "marker_6"]
    for b in result.bundles:
        # the learned marker poses relative to each other are the true ones
        first = b.markers[0]
        for m in b.markers[1:]:
            learned = invert(first.part_from_marker) @ m.part_from_marker
            true = invert(ON_LINK[int(first.key)]) @ ON_LINK[int(m.key)]
            assert np.linalg.norm(learned[:3, 3] - true[:3, 3]) < 0.004
            assert np.degrees(np.arccos(np.clip((np.trace(learned[:3, :3].T @ true[:3, :3]) - 1) / 2, -1, 1))) < 1.0
            assert m.residual_m is not None and m.residual_m < 0.01 and m.shared_steps > 20
        # the fused pose of the part is the true link pose times one fixed offset, whichever markers are seen
        fused = fuse_poses(b, poses)
        link = LINK_OF[int(first.key)]
        offsets = np.array([invert(truth[s][link]) @ T for s, (T, *_) in fused.items()])
        spread = np.linalg.norm(offsets[:, :3, 3] - np.median(offsets[:, :3, 3], axis=0), axis=1)
        # within the noise of one marker (3 mm per axis: 4.8 mm in 3D); the tail: lone flipped markers
        assert np.median(spread) < 0.006 and np.percentile(spread, 75) < 0.008


def test_names_join_markers_and_a_mistyped_one_is_split_off() -> None:
    poses, _ = world(seed=1)
    result = learn_bundles(poses, names={"6": "tool", "7": "tool", "40": "gripper"})
    assert {b.name: {int(k) for k in b.keys} for b in result.bundles}["tool"] == {6, 7}
    assert result.warnings == ("marker 40 is named 'gripper' but never seen",)
    # marker 5 sits on link 1, but the user named it as the tool's: it is left out of the tool, with a
    # warning that names it and its residual, and joins the markers it does move with
    result = learn_bundles(poses, names={"5": "tool", "6": "tool", "7": "tool"})
    by_name = {b.name: {int(k) for k in b.keys} for b in result.bundles}
    assert by_name["tool"] == {6, 7} and {3, 4, 5} in by_name.values()
    assert len(result.warnings) == 1
    assert result.warnings[0].startswith("marker 5 left out of part 'tool' (6, 7): it does not move rigidly with "
                                         "them: residual ")
    # alone, it stays a part of its own
    alone = {k: v for k, v in poses.items() if k not in ("3", "4")}
    result = learn_bundles(alone, names={"5": "tool", "6": "tool", "7": "tool"})
    assert {5} in groups(result) and {6, 7} in groups(result)
    # two different names never join, rigid or not
    result = learn_bundles(poses, names={"0": "base", "1": "plate"})
    assert {0} in groups(result) or {1} in groups(result)


def test_markers_never_seen_together_stay_apart_and_parameters_are_checked() -> None:
    poses, _ = world(seed=2)
    apart = {"0": poses["0"], "3": {s + 10_000: T for s, T in poses["3"].items()}}
    assert groups(learn_bundles(apart)) == [{0}, {3}]
    with pytest.raises(ConfigError, match="bundle parameter max_rotation_deg must be a positive number"):
        BundleParams(max_rotation_deg=0.0)
    with pytest.raises(ConfigError, match=r"min_agreement must be in \(0, 1\]"):
        BundleParams(min_agreement=1.5)


def test_corners_refine_the_bundle_geometry() -> None:
    """Pose-level geometry with a few mm of depth error per marker, refined on the markers' corners
    (0.2 px noise), comes out within a millimetre of the truth."""
    from pipeline.perception.bundles import Bundle, MarkerFit, refine_on_corners
    from pipeline.perception.markers import square_corners

    rng = np.random.default_rng(3)
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    size = 0.05
    # three faces of a bracket, tilted 40 deg from each other
    true = {"3": _pose((0, 0, 0), (0, 0, 0.03)), "4": _pose((0, 0.7, 0), (0.03, 0, 0.01)),
            "5": _pose((0.7, 0, 0), (0, -0.03, 0.01))}
    facing = _pose((np.pi, 0, 0), (0, 0, 0))  # the part's z towards the camera
    poses: dict[str, dict[int, np.ndarray]] = {k: {} for k in true}
    corners: dict[str, dict[int, np.ndarray]] = {k: {} for k in true}
    for s in range(60):
        cam_from_part = _pose(tuple(rng.uniform(-0.5, 0.5, 3)), (rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1),
                                                                  1.0)) @ facing
        for k, part_from_marker in true.items():
            T = cam_from_part @ part_from_marker
            if T[2, 2] > -0.2:  # facing away: not seen
                continue
            p = (T[:3, :3] @ square_corners(size).T).T + T[:3, 3]
            uv = (K @ p.T).T
            corners[k][s] = uv[:, :2] / uv[:, 2:] + rng.normal(0, 0.2, (4, 2))
            noisy = T.copy()
            noisy[:3, 3] *= 1 + rng.normal(0, 0.004)  # a lone marker's depth error
            poses[k][s] = noisy
    assert sum(len(v) for v in corners.values()) > 120
    guess = {k: T.copy() for k, T in true.items()}
    guess["4"][:3, 3] += (0.006, -0.004, 0.005)
    guess["5"][:3, 3] += (-0.005, 0.006, 0.004)
    bundle = Bundle("b", tuple(MarkerFit(k, T, None, None, 0) for k, T in guess.items()))

    def worst(b: Bundle) -> float:
        first = b.markers[0].part_from_marker
        return max(float(np.linalg.norm((invert(first) @ m.part_from_marker)[:3, 3] - (invert(true["3"]) @
                                                                                       true[m.key])[:3, 3]))
                   for m in b.markers[1:])

    refined = refine_on_corners(bundle, poses, corners, {k: size for k in true}, K)
    assert worst(bundle) > 0.007 and worst(refined) < 0.001, (worst(bundle), worst(refined))
