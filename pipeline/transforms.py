"""SE(3) transforms: the one place that converts poses, quaternion orders and ROS messages.

Conventions used everywhere in the project:
- a transform is a ``(4, 4)`` float64 array, a batch is ``(n, 4, 4)``;
- names read ``a_from_b``: ``cam_from_part`` maps points in the part's frame to the camera frame;
- quaternions are ``(x, y, z, w)`` (ROS order, also scipy's and PyBullet's);
- translations are metres, angles radians.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.params import CAMERA_FRAME as CAMERA_FRAME

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

# OpenGL cameras look down -Z with +Y up; OpenCV's optical frame looks down +Z with +Y down.
CV_FROM_GL = np.diag([1.0, -1.0, -1.0, 1.0])

#: a pose farther than this from the camera is not a body part's (and overflows the models' arithmetic)
MAX_POSE_DISTANCE_M = 1e3

# CAMERA_FRAME (from pipeline.params): the camera's optical frame (OpenCV convention), the root of every
# body schema, a virtual body part whose pose is the identity at every step


def _rotation() -> type[Rotation]:
    """scipy's Rotation, imported on first use (scipy.spatial costs most of a command's start-up)."""
    from scipy.spatial.transform import Rotation

    return Rotation


def _matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(n, 3, 3)`` of quaternions ``(n, 4)`` (x, y, z, w; normalised here), as
    scipy's ``Rotation.from_quat(q).as_matrix()`` (equal to within rounding; measured 7e-16)."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    out = np.empty((len(q), 3, 3))
    out[:, 0, 0] = 1 - 2 * (y * y + z * z)
    out[:, 0, 1] = 2 * (x * y - z * w)
    out[:, 0, 2] = 2 * (x * z + y * w)
    out[:, 1, 0] = 2 * (x * y + z * w)
    out[:, 1, 1] = 1 - 2 * (x * x + z * z)
    out[:, 1, 2] = 2 * (y * z - x * w)
    out[:, 2, 0] = 2 * (x * z - y * w)
    out[:, 2, 1] = 2 * (y * z + x * w)
    out[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def _quat_from_rotation(m: list[list[float]]) -> list[float] | None:
    """Quaternion (x, y, z, w) of one proper rotation matrix (nested lists), by the algorithm of scipy's
    ``Rotation.from_matrix`` (the same arithmetic, so the same bits); None when `m` is not orthonormal
    to 1e-9 (scipy first projects such a matrix onto the rotations)."""
    (a, b, c), (d, e, f), (g, h, i) = m
    for j, k in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)):
        u, v = m[j], m[k]
        dot = u[0] * v[0] + u[1] * v[1] + u[2] * v[2]
        if abs(dot - (1.0 if j == k else 0.0)) > 1e-9:
            return None
    trace = a + e + i
    choice = max(range(4), key=lambda k: (a, e, i, trace)[k])  # the first maximum, as numpy's argmax
    if choice == 3:
        q = [h - f, c - g, d - b, 1 + trace]
    else:
        q = [0.0, 0.0, 0.0, 0.0]
        i0 = choice
        j0 = (i0 + 1) % 3
        k0 = (j0 + 1) % 3
        q[i0] = 1 - trace + 2 * m[i0][i0]
        q[j0] = m[j0][i0] + m[i0][j0]
        q[k0] = m[k0][i0] + m[i0][k0]
        q[3] = m[k0][j0] - m[j0][k0]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return [v / norm for v in q]


def _matrix_from_one_quat(q: list[float]) -> list[list[float]]:
    """`_matrix_from_quat` of one quaternion in plain floats (the same arithmetic, so the same bits;
    18 times faster than the array version for one pose)."""
    x, y, z, w = q
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]


def matrix_from_pose(translation: Any, quat_xyzw: Any) -> np.ndarray:
    """Transform(s) from translation ``(..., 3)`` and quaternion ``(..., 4)`` (x, y, z, w)."""
    t = np.asarray(translation, dtype=np.float64)
    q = np.asarray(quat_xyzw, dtype=np.float64)
    if t.shape == (3,) and q.shape == (4,):  # one pose (the recorder's, a message's): plain floats
        out1 = np.eye(4)
        out1[:3, :3] = _matrix_from_one_quat(q.tolist())
        out1[:3, 3] = t
        return out1
    batch = t.ndim > 1
    t2 = t.reshape(-1, 3)
    q2 = q.reshape(-1, 4)
    out = np.zeros((len(t2), 4, 4))
    out[:, :3, :3] = _matrix_from_quat(q2)
    out[:, :3, 3] = t2
    out[:, 3, 3] = 1.0
    return out if batch else out[0]


def pose_from_matrix(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation ``(..., 3)`` and unit quaternion ``(..., 4)`` (x, y, z, w, with w >= 0)."""
    m = np.asarray(transform, dtype=np.float64)
    batch = m.ndim == 3
    if not batch:  # one transform (the recorder's messages): plain floats, no array overhead
        q1 = _quat_from_rotation(m[:3, :3].tolist())
        if q1 is not None:
            if q1[3] < 0:
                q1 = [-v for v in q1]
            return m[:3, 3].copy(), np.array(q1)
    m3 = m.reshape(-1, 4, 4)
    q = _rotation().from_matrix(m3[:, :3, :3]).as_quat()
    q = np.where(q[:, 3:4] < 0, -q, q)
    t = m3[:, :3, 3].copy()
    return (t, q) if batch else (t[0], q[0])


def matrix_from_rotvec(rotvec: Any, translation: Any = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Transform from a rotation vector (axis times angle, radians) and a translation."""
    out = np.eye(4)
    out[:3, :3] = _rotation().from_rotvec(np.asarray(rotvec, dtype=np.float64)).as_matrix()
    out[:3, 3] = np.asarray(translation, dtype=np.float64)
    return out


def matrix_from_xyz_rpy(xyz: Any, rpy: Any) -> np.ndarray:
    """Transform from URDF-style ``xyz`` and ``rpy`` (fixed-axis roll, pitch, yaw; radians).

    Only for reading URDF and spec files, which use this convention; stored data never does.
    """
    out = np.eye(4)
    out[:3, :3] = _rotation().from_euler("xyz", np.asarray(rpy, dtype=np.float64)).as_matrix()
    out[:3, 3] = np.asarray(xyz, dtype=np.float64)
    return out


def xyz_rpy_from_matrix(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """URDF-style ``xyz`` and ``rpy`` of a transform (for writing URDF only)."""
    return transform[:3, 3].copy(), _rotation().from_matrix(transform[:3, :3]).as_euler("xyz")


def invert(transform: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) ``(4, 4)`` or ``(n, 4, 4)``, exact for proper rotations."""
    m = np.asarray(transform, dtype=np.float64)
    rot = m[..., :3, :3]
    rot_t = np.swapaxes(rot, -1, -2)
    out = np.zeros_like(m)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def rotation_angle(rotation: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians) of rotation matrices ``(..., 3, 3)``.

    Uses ``atan2(|sin|, cos)`` rather than ``arccos`` of the trace, which loses half the digits for
    small angles (held-out errors are small angles)."""
    r = np.asarray(rotation, dtype=np.float64)
    cos = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], axis=-1)
    return np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), cos)


def geodesic_angle(rotation_a: np.ndarray, rotation_b: np.ndarray) -> np.ndarray:
    """Angle (radians) of ``rotation_a^T rotation_b`` for rotations ``(..., 3, 3)``."""
    return rotation_angle(np.swapaxes(rotation_a, -1, -2) @ rotation_b)


def pose_errors(predicted: np.ndarray, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and geodesic rotation (rad) errors of transforms ``(..., 4, 4)``."""
    p = np.asarray(predicted, dtype=np.float64)
    o = np.asarray(observed, dtype=np.float64)
    return np.linalg.norm(p[..., :3, 3] - o[..., :3, 3], axis=-1), geodesic_angle(p[..., :3, :3], o[..., :3, :3])


def vector_from_transform(transform: np.ndarray) -> np.ndarray:
    """12-vectors ``(..., 12)`` (rotation row-major, then translation) of transforms ``(..., 4, 4)``."""
    t = np.asarray(transform, dtype=np.float64)
    return np.concatenate([t[..., :3, :3].reshape(*t.shape[:-2], 9), t[..., :3, 3]], axis=-1)


def transform_from_vector(vector: np.ndarray) -> np.ndarray:
    """Transforms ``(..., 4, 4)`` from 12-vectors ``(..., 12)``, the rotation part projected to the
    nearest proper rotation by SVD (for a mean of rotations this is the chordal mean)."""
    v = np.asarray(vector, dtype=np.float64)
    out = np.zeros((*v.shape[:-1], 4, 4))
    out[..., :3, :3] = project_to_rotation(v[..., :9].reshape(*v.shape[:-1], 3, 3))
    out[..., :3, 3] = v[..., 9:12]
    out[..., 3, 3] = 1.0
    return out


def project_to_rotation(matrix: np.ndarray) -> np.ndarray:
    """Nearest proper rotation(s) to ``(..., 3, 3)`` matrices in the Frobenius sense (SVD)."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=np.float64))
    det = np.linalg.det(u @ vt)
    d = np.ones(u.shape[:-1])
    d[..., -1] = det
    return (u * d[..., None, :]) @ vt


def transform_to_ros(transform: np.ndarray) -> dict[str, dict[str, float]]:
    """``geometry_msgs/Transform`` as a dict (for the MCAP writers)."""
    t, q = pose_from_matrix(transform)
    return {
        "translation": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
        "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
    }


def transform_from_ros(msg: Any) -> np.ndarray:
    """Transform from a decoded ``geometry_msgs/Transform`` (attribute or dict access)."""
    tr = _field(msg, "translation")
    rot = _field(msg, "rotation")
    t = [_field(tr, k) for k in "xyz"]
    q = [_field(rot, k) for k in "xyzw"]
    return matrix_from_pose(t, q)


def poses_from_tf(msg: Any) -> dict[str, np.ndarray]:
    """``child_frame_id -> transform`` of a decoded ``tf2_msgs/TFMessage`` (each parent_from_child)."""
    return {_field(t, "child_frame_id"): transform_from_ros(_field(t, "transform")) for t in _field(msg, "transforms")}


def pose_from_ros(msg: Any) -> np.ndarray:
    """Transform from a decoded ``geometry_msgs/Pose`` (position + orientation)."""
    pos = _field(msg, "position")
    rot = _field(msg, "orientation")
    return matrix_from_pose([_field(pos, k) for k in "xyz"], [_field(rot, k) for k in "xyzw"])


def _field(msg: Any, name: str) -> Any:
    return msg[name] if isinstance(msg, dict) else getattr(msg, name)
