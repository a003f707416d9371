from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.transforms import (
    _quat_from_rotation,
    invert,
    matrix_from_pose,
    matrix_from_rotvec,
    pose_from_matrix,
    project_to_rotation,
    rotation_angle,
    transform_from_ros,
    transform_to_ros,
)


def _random_transforms(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.zeros((n, 4, 4))
    out[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    out[:, :3, 3] = rng.normal(size=(n, 3))
    out[:, 3, 3] = 1
    return out


def test_inverse_round_trip() -> None:
    t = _random_transforms(20)
    np.testing.assert_allclose(invert(t) @ t, np.broadcast_to(np.eye(4), t.shape), atol=1e-12)
    np.testing.assert_allclose(invert(t[0]) @ t[0], np.eye(4), atol=1e-12)


def test_pose_round_trip_and_quaternion_sign() -> None:
    t = _random_transforms(20, seed=1)
    trans, quat = pose_from_matrix(t)
    assert np.all(quat[:, 3] >= 0)
    np.testing.assert_allclose(matrix_from_pose(trans, quat), t, atol=1e-12)
    np.testing.assert_allclose(matrix_from_pose(trans, -quat), t, atol=1e-12)  # q and -q: the same rotation


def test_ros_message_round_trip() -> None:
    t = _random_transforms(1, seed=2)[0]
    np.testing.assert_allclose(transform_from_ros(transform_to_ros(t)), t, atol=1e-12)


def test_projection_to_a_proper_rotation() -> None:
    rng = np.random.default_rng(3)
    r = Rotation.random(10, random_state=3).as_matrix()
    noisy = r + rng.normal(scale=0.05, size=r.shape)
    p = project_to_rotation(noisy)
    np.testing.assert_allclose(p @ np.swapaxes(p, 1, 2), np.broadcast_to(np.eye(3), p.shape), atol=1e-12)
    assert np.allclose(np.linalg.det(p), 1.0)
    assert np.all(rotation_angle(np.swapaxes(p, 1, 2) @ r) < 0.15)
    reflection = np.diag([1.0, 1.0, -1.0])
    assert np.isclose(np.linalg.det(project_to_rotation(reflection)), 1.0)


def test_rotation_angle() -> None:
    for angle in (0.0, 0.3, 1.0, np.pi - 1e-9):
        m = matrix_from_rotvec(np.array([0.0, angle, 0.0]))
        assert np.isclose(rotation_angle(m[:3, :3]), angle, atol=1e-7)


def test_one_pose_is_converted_like_scipy_bit_for_bit() -> None:
    rotations = [*Rotation.random(300, random_state=7).as_matrix(), np.eye(3), np.diag([1.0, -1.0, -1.0]),
                 np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for r in rotations:
        # the fast path (plain floats) takes every rotation: it once took none, for 0.7 ms a pose
        assert _quat_from_rotation(r.tolist()) is not None
        m = np.eye(4)
        m[:3, :3] = r
        m[:3, 3] = [0.1, -0.2, 0.3]
        t, q = pose_from_matrix(m)
        expected = Rotation.from_matrix(r).as_quat()
        expected = -expected if expected[3] < 0 else expected
        assert np.array_equal(q, expected) and np.array_equal(t, m[:3, 3])
        assert np.allclose(matrix_from_pose(t, q), m, atol=1e-15)
    # a matrix that is not a rotation goes to scipy, which projects it onto the rotations first
    skewed = np.eye(4)
    skewed[:3, :3] = rotations[0] + 1e-3
    expected = Rotation.from_matrix(skewed[:3, :3]).as_quat()
    assert _quat_from_rotation(skewed[:3, :3].tolist()) is None
    assert np.allclose(pose_from_matrix(skewed)[1], expected if expected[3] >= 0 else -expected)
