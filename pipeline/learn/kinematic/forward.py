"""The model state and its forward kinematics: poses, joint frames and the analytic Jacobian
(internal, shared with `pipeline.learn.refine` and `pipeline.learn.kinematic.chain`)."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.learn.kinematic.kinds import HOME_SLOTS, JOINT_SLOTS, MAX_CHAIN_JOINTS
from pipeline.learn.kinematic.so3 import _cross, _exp_so3, _homogeneous, _rotation_terms


@dataclass
class _State:
    """Mutable parameter arrays of ``m`` chains of ``k`` joints (chain order)."""

    home_rot: np.ndarray  # (m, 3, 3)
    home_trans: np.ndarray  # (m, 3)
    frame_rot: np.ndarray  # (m, k, 3, 3)
    frame_origin: np.ndarray  # (m, k, 3)
    scale: np.ndarray  # (m, k)

    @property
    def m(self) -> int:
        return int(self.home_rot.shape[0])

    @property
    def k(self) -> int:
        return int(self.scale.shape[1])

    def take(self, idx: np.ndarray) -> _State:
        return _State(self.home_rot[idx], self.home_trans[idx], self.frame_rot[idx], self.frame_origin[idx],
                      self.scale[idx])

    def assign(self, idx: np.ndarray, other: _State) -> None:
        self.home_rot[idx] = other.home_rot
        self.home_trans[idx] = other.home_trans
        self.frame_rot[idx] = other.frame_rot
        self.frame_origin[idx] = other.frame_origin
        self.scale[idx] = other.scale

    def copy(self) -> _State:
        return self.take(np.arange(self.m))

    @classmethod
    def concatenate(cls, states: Sequence[_State]) -> _State:
        return cls(*(np.concatenate([getattr(s, f) for s in states]) for f in
                     ("home_rot", "home_trans", "frame_rot", "frame_origin", "scale")))


@dataclass
class _Forward:
    """Per-sample quantities of a forward pass (``m`` models, ``n`` samples, ``k`` joints)."""

    pose: np.ndarray  # (m, n, 3, 4): [R | t] of a_from_b
    frames: list[np.ndarray]  # k x (m, n, 3, 4): joint frame i at the sample, before its own motion
    basis: np.ndarray  # (m, n, k, 3): (1, cos, sin) of revolute angles, (1, alpha, 0) prismatic


def _joint_terms(state: _State, revolute: np.ndarray) -> np.ndarray:
    """``(m, k, 3, 4, 4)`` terms ``E_a`` with ``T_i(alpha) = E_0 + f_1(alpha) E_1 + f_2(alpha) E_2``:
    revolute ``f = (cos, sin)``, prismatic ``f = (alpha, 0)``."""
    m, k = state.scale.shape
    u = state.frame_rot[..., :, 2]
    origin = state.frame_origin
    p, q, s = _rotation_terms(u)
    out = np.zeros((m, k, 3, 4, 4))
    out[..., 0, :3, :3] = p
    out[..., 0, :3, 3] = np.einsum("mkij,mkj->mki", q, origin)
    out[..., 0, 3, 3] = 1.0
    out[..., 1, :3, :3] = q
    out[..., 1, :3, 3] = -out[..., 0, :3, 3]
    out[..., 2, :3, :3] = s
    out[..., 2, :3, 3] = -_cross(u, origin)
    if not revolute.all():
        prismatic = np.zeros((m, k, 3, 4, 4))
        prismatic[..., 0, :, :] = np.eye(4)
        prismatic[..., 1, :3, 3] = u
        out = np.where(revolute[:, :, None, None, None], out, prismatic)
    return out


def _joint_basis(revolute: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """``(m, 3, n)`` basis of one joint at ``alpha (m, n)``: ``(1, cos, sin)`` where ``revolute (m,)``,
    ``(1, alpha, 0)`` (prismatic) elsewhere; the joint's transform is ``E_0 + f_1 E_1 + f_2 E_2``."""
    m, n = alpha.shape
    f = np.zeros((m, 3, n))
    f[:, 0] = 1.0
    if revolute.all():
        f[:, 1], f[:, 2] = np.cos(alpha), np.sin(alpha)
    else:
        f[:, 1] = alpha
        if revolute.any():  # trigonometric functions only where they are needed: they cost
            f[revolute, 1], f[revolute, 2] = np.cos(alpha[revolute]), np.sin(alpha[revolute])
    return f


def _basis(revolute: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """``(m, n, k, 3)`` per-joint bases (`_joint_basis`) at angles/displacements ``alpha (m, n, k)``."""
    k = alpha.shape[2]
    return np.stack([_joint_basis(revolute[:, i], alpha[:, :, i]) for i in range(k)], axis=-1).transpose(0, 2, 3, 1) \
        if k else np.ones((*alpha.shape, 3))


def _forward(state: _State, revolute: np.ndarray, theta: np.ndarray) -> _Forward:
    """Poses and joint frames at chain displacements ``theta (m, n, k)`` (command - reference).

    The chain product is multilinear in the per-joint bases, so every per-sample quantity is a
    batched matrix product of the tensor basis ``(m, n, 3^i)`` with per-model coefficients
    (``3^i x 12``) built from the joint terms: no per-sample 3x3 products."""
    prepared = _prepare(state, revolute)
    if prepared is None:  # 3^k coefficients would cost more than k products per sample
        return _forward_direct(state, revolute, theta)
    return _forward_prepared(prepared, revolute, theta)


@dataclass(frozen=True)
class _Prepared:
    """The part of `_forward` that does not depend on the samples: per joint the coefficients
    ``(m, 3^i, 12)`` of its frame in the tensor basis of the joints before it, and those of the pose
    ``(m, 3^k, 12)`` (computed once for a model that predicts step after step)."""

    frame_coefs: tuple[np.ndarray, ...]
    pose_coef: np.ndarray
    scale: np.ndarray  # (m, k)


def _prepare(state: _State, revolute: np.ndarray) -> _Prepared | None:
    """`_Prepared` of a state (None for chains longer than `MAX_CHAIN_JOINTS`)."""
    m, k = state.scale.shape
    if k > MAX_CHAIN_JOINTS:
        return None
    terms = _joint_terms(state, revolute)
    prefix = np.broadcast_to(np.eye(4), (m, 1, 4, 4))
    coefs = []
    for i in range(k):
        frame = _homogeneous(state.frame_rot[:, i], state.frame_origin[:, i])
        coefs.append((prefix @ frame[:, None])[:, :, :3, :].reshape(m, -1, 12))
        prefix = (prefix[:, :, None] @ terms[:, i, None]).reshape(m, -1, 4, 4)
    home = _homogeneous(state.home_rot, state.home_trans)
    return _Prepared(tuple(coefs), (prefix @ home[:, None])[:, :, :3, :].reshape(m, -1, 12), state.scale)


def _forward_prepared(prepared: _Prepared, revolute: np.ndarray, theta: np.ndarray) -> _Forward:
    """`_forward` from its prepared coefficients: the per-sample tensor bases and one product each."""
    m, n, k = theta.shape
    basis = _basis(revolute, prepared.scale[:, None, :] * theta)
    beta = np.ones((m, n, 1))
    frames = []
    for i in range(k):
        frames.append((beta @ prepared.frame_coefs[i]).reshape(m, n, 3, 4))
        beta = (beta[..., :, None] * basis[:, :, i, None, :]).reshape(m, n, -1)
    return _Forward((beta @ prepared.pose_coef).reshape(m, n, 3, 4), frames, basis)


def _forward_direct(state: _State, revolute: np.ndarray, theta: np.ndarray) -> _Forward:
    """`_forward` by per-sample products of the joint transforms (for long chains)."""
    m, n, k = theta.shape
    alpha = state.scale[:, None, :] * theta
    basis = _basis(revolute, alpha)
    frame = _homogeneous(state.frame_rot, state.frame_origin)  # (m, k, 4, 4)
    frame_inv = _homogeneous(np.swapaxes(state.frame_rot, -1, -2),
                             -np.einsum("mkji,mkj->mki", state.frame_rot, state.frame_origin))
    prefix = np.broadcast_to(np.eye(4), (m, n, 4, 4))
    frames = []
    for i in range(k):
        g = prefix @ frame[:, None, i]
        frames.append(g[..., :3, :])
        motion = np.broadcast_to(np.eye(4), (m, n, 4, 4)).copy()
        c, s = basis[:, :, i, 1], basis[:, :, i, 2]
        rev = revolute[:, i, None]
        motion[..., 0, 0] = np.where(rev, c, 1.0)
        motion[..., 1, 1] = np.where(rev, c, 1.0)
        motion[..., 0, 1] = np.where(rev, -s, 0.0)
        motion[..., 1, 0] = np.where(rev, s, 0.0)
        motion[..., 2, 3] = np.where(rev, 0.0, alpha[:, :, i])
        prefix = g @ motion @ frame_inv[:, None, i]
    home = _homogeneous(state.home_rot, state.home_trans)
    return _Forward((prefix @ home[:, None])[..., :3, :], frames, basis)


def _jacobian(fwd: _Forward, revolute: np.ndarray, theta: np.ndarray, reference_point: np.ndarray | None = None
              ) -> np.ndarray:
    """``(m, n, 6, 6 + 5k)`` derivative of the residual ``(t_pred - t_obs, log(R_pred R_obs^T))``
    with respect to the tangent slots (unwhitened: metres and radians).

    ``reference_point (m, n, 3)``: the point whose translation is the residual, in frame ``a``
    (default: the origin of ``b``, the model's own prediction). `pipeline.learn.refine` passes
    the position of a part further down a tree."""
    m, n, k = theta.shape
    rot, trans = fwd.pose[..., :3], fwd.pose[..., 3]
    jac = np.zeros((m, n, 6, HOME_SLOTS + JOINT_SLOTS * k))
    jac[..., 0:3, 0:3] = rot
    jac[..., 3:6, 3:6] = rot
    if reference_point is None:
        reference_point = trans
    else:
        jac[..., 0:3, 3:6] = np.swapaxes(_cross((trans - reference_point)[..., None, :], np.swapaxes(rot, -1, -2)),
                                         -1, -2)
    for i in range(k):
        g = fwd.frames[i]
        gx, gy, gz, gt = g[..., 0], g[..., 1], g[..., 2], g[..., 3]
        f1, f2 = fwd.basis[:, :, i, 1, None], fwd.basis[:, :, i, 2, None]
        th = theta[:, :, i, None]
        base = HOME_SLOTS + JOINT_SLOTS * i
        rev = revolute[:, i]
        if rev.any():
            lever = gt - reference_point
            ax = (1.0 - f1) * gx - f2 * gy
            ay = f2 * gx + (1.0 - f1) * gy
            cols_t = [ax, ay, _cross(lever, ax), _cross(lever, ay), th * _cross(lever, gz)]
            cols_r = [None, None, ax, ay, th * gz]
            sel = rev[:, None, None]
            for j in range(JOINT_SLOTS):
                jac[..., 0:3, base + j] = np.where(sel, cols_t[j], 0.0) if not rev.all() else cols_t[j]
                col_r = cols_r[j]
                if col_r is not None:
                    jac[..., 3:6, base + j] = np.where(sel, col_r, 0.0) if not rev.all() else col_r
        if not rev.all():
            pri = ~rev[:, None, None]
            # alpha = f1 for a prismatic joint
            for j, col in ((2, -f1 * gy), (3, f1 * gx), (4, th * gz)):
                jac[..., 0:3, base + j] = np.where(pri, col, jac[..., 0:3, base + j])
    return jac


def _retract(state: _State, delta: np.ndarray) -> _State:
    """The state moved by tangent steps ``delta (m, 6 + 5k)`` (slot layout of the module docstring)."""
    rho, phi = delta[:, 0:3], delta[:, 3:6]
    home_rot = state.home_rot @ _exp_so3(phi)
    home_trans = state.home_trans + np.einsum("mij,mj->mi", state.home_rot, rho)
    k = state.k
    if k == 0:
        return _State(home_rot, home_trans, state.frame_rot.copy(), state.frame_origin.copy(), state.scale.copy())
    joint = delta[:, HOME_SLOTS:].reshape(-1, k, JOINT_SLOTS)
    zeros = np.zeros(joint.shape[:2])
    local_rho = np.stack([joint[..., 0], joint[..., 1], zeros], axis=-1)
    local_phi = np.stack([joint[..., 2], joint[..., 3], zeros], axis=-1)
    frame_rot = state.frame_rot @ _exp_so3(local_phi)
    frame_origin = state.frame_origin + np.einsum("mkij,mkj->mki", state.frame_rot, local_rho)
    return _State(home_rot, home_trans, frame_rot, frame_origin, state.scale + joint[..., 4])


def _inactive_slots(revolute: np.ndarray, translation_only: np.ndarray | None = None) -> np.ndarray:
    """``(m, 6 + 5k)`` bool: slots that are not parameters (the ``rho`` slots of prismatic joints;
    the home rotation of a translation-only model, which moves no origin)."""
    m, k = revolute.shape
    out = np.zeros((m, HOME_SLOTS + JOINT_SLOTS * k), dtype=bool)
    if translation_only is not None:
        out[:, 3:HOME_SLOTS] = translation_only[:, None]
    for i in range(k):
        out[:, HOME_SLOTS + JOINT_SLOTS * i] = ~revolute[:, i]
        out[:, HOME_SLOTS + JOINT_SLOTS * i + 1] = ~revolute[:, i]
    return out
