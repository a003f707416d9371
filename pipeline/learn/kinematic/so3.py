"""Small SO(3) / SE(3) helpers on stacks of rotations and transforms."""
from __future__ import annotations

import numpy as np


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products of ``(..., 3)`` stacks (broadcasting); faster than numpy.cross on stacks."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _skew(v: np.ndarray) -> np.ndarray:
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)``."""
    from scipy.spatial.transform import Rotation  # here: scipy.spatial is 0.5 s of a command's start-up

    return Rotation.from_rotvec(phi.reshape(-1, 3)).as_matrix().reshape(*phi.shape[:-1], 3, 3)


def _rotation_about(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations ``(m, n, 3, 3)`` about unit axes ``(m, 3)`` by angles ``(m, n)``."""
    p, q, s = _rotation_terms(axis)
    c, sn = np.cos(angle)[..., None, None], np.sin(angle)[..., None, None]
    return p[:, None] + c * q[:, None] + sn * s[:, None]


def _rotation_terms(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(u u^T, I - u u^T, [u]x)`` of unit axes ``(..., 3)``: ``R(alpha) = P + cos(alpha) Q + sin(alpha) S``."""
    p = axis[..., :, None] * axis[..., None, :]
    return p, np.eye(3) - p, _skew(axis)


def _log_relative(rot_pred: np.ndarray, rot_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``log(R_pred R_obs^T)`` as rotation vectors ``(..., 3)`` and their angles ``(...)`` (rad).

    Built from the columns (``vee`` of the skew part is ``1/2 sum_j o_j x p_j``) and the trace,
    without forming the product; the angle is ``atan2(|sin|, cos)``, accurate for small angles."""
    o, p = rot_obs, rot_pred
    w = 0.5 * np.stack([(o[..., 1, :] * p[..., 2, :] - o[..., 2, :] * p[..., 1, :]).sum(-1),
                        (o[..., 2, :] * p[..., 0, :] - o[..., 0, :] * p[..., 2, :]).sum(-1),
                        (o[..., 0, :] * p[..., 1, :] - o[..., 1, :] * p[..., 0, :]).sum(-1)], axis=-1)
    cos = 0.5 * ((o * p).sum(axis=(-2, -1)) - 1.0)
    sin = np.linalg.norm(w, axis=-1)
    angle = np.arctan2(sin, cos)
    factor = np.where(sin > 1e-12, angle / np.maximum(sin, 1e-300), 1.0)
    return w * factor[..., None], angle


def _frame_from_axis(axis: np.ndarray) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` whose third column is the unit ``axis (..., 3)``."""
    z = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-300)
    helper = np.where((np.abs(z[..., 0]) < 0.9)[..., None], np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    x = _cross(helper, z)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    return np.stack([x, _cross(z, x), z], axis=-1)


def _homogeneous(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    out = np.zeros((*rot.shape[:-2], 4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = trans
    out[..., 3, 3] = 1.0
    return out


def _top_eigenvector(sym: np.ndarray) -> np.ndarray:
    """Eigenvector of the largest eigenvalue of symmetric ``(..., 3, 3)`` stacks."""
    _, vec = np.linalg.eigh(sym)
    return vec[..., :, -1]
