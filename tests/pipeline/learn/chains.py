"""Synthetic joint chains with known geometry for the kinematic-model tests."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


def transform(rotation: np.ndarray, translation: Sequence[float] | np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def random_transform(rng: np.random.Generator, reach: float = 0.3) -> np.ndarray:
    return transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-reach, reach, 3))


def joint_motion(kind: str, alpha: np.ndarray) -> np.ndarray:
    """``(n, 4, 4)`` rotations about z by ``alpha`` (revolute) or translations along z (prismatic)."""
    out = np.tile(np.eye(4), (len(alpha), 1, 1))
    if kind == "revolute":
        out[:, :3, :3] = Rotation.from_rotvec(np.outer(alpha, [0.0, 0.0, 1.0])).as_matrix()
    else:
        out[:, 2, 3] = alpha
    return out


@dataclass(frozen=True)
class Chain:
    """``a_from_b(q) = fixed[0] J_1(s_1 q_1) fixed[1] ...`` with ``J`` about z of ``fixed``'s frames."""

    kinds: tuple[str, ...]
    fixed: tuple[np.ndarray, ...]
    scales: tuple[float, ...]

    def __call__(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64).reshape(len(q), -1)
        out = np.broadcast_to(self.fixed[0], (len(q), 4, 4)).copy()
        for i, kind in enumerate(self.kinds):
            out = out @ joint_motion(kind, self.scales[i] * q[:, i]) @ self.fixed[i + 1]
        return out

    def joint_frame(self, i: int) -> np.ndarray:
        """Frame of joint ``i`` at q = 0 in frame a (its z axis is the joint axis)."""
        out = self.fixed[0]
        for j in range(i):
            out = out @ self.fixed[j + 1]
        return out


def random_chain(rng: np.random.Generator, kinds: Sequence[str], *, scales: Sequence[float] | None = None) -> Chain:
    k = len(kinds)
    s = tuple(float(v) for v in (scales if scales is not None else np.ones(k)))
    return Chain(tuple(kinds), tuple(random_transform(rng) for _ in range(k + 1)), s)


def add_noise(poses: np.ndarray, rng: np.random.Generator, sigma_t: float, sigma_r: float) -> np.ndarray:
    """Poses ``(..., 4, 4)`` times a random transform: per-axis translation and rotation-vector noise."""
    lead = poses.shape[:-2]
    noise = np.tile(np.eye(4), (*lead, 1, 1))
    noise[..., :3, :3] = Rotation.from_rotvec(rng.normal(0.0, sigma_r, (*lead, 3)).reshape(-1, 3)).as_matrix(
    ).reshape(*lead, 3, 3)
    noise[..., :3, 3] = rng.normal(0.0, sigma_t, (*lead, 3))
    return poses @ noise


def axis_angle_error(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad) between two directions."""
    return float(np.arccos(np.clip(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0)))


def line_distance(point: np.ndarray, axis: np.ndarray, other_point: np.ndarray) -> float:
    """Distance (m) of ``other_point`` from the line through ``point`` along ``axis``."""
    d = other_point - point
    u = axis / np.linalg.norm(axis)
    return float(np.linalg.norm(d - np.dot(d, u) * u))
