"""Serial chains of any length, found from scratch: one observed part behind many joints.

The model is `pipeline.learn.kinematic`'s product of exponentials (same `KinematicFit`, same state:
joint frames ``F_i`` at the reference command, unit-free scales, ``home``)::

    a_from_b(q) = T_1(s_1 (q_c1 - r_c1)) ... T_k(s_k (q_ck - r_ck)) · home,   T_i(alpha) = F_i J(alpha) F_i^-1

but fitted pose by pose: a forward pass is ``k`` batched 4x4 products per sample and the analytic
Jacobian comes from the spatial twists of the joints, so a chain of ``k`` joints costs ``O(n k)``
per evaluation where the coefficient-space solver of `pipeline.learn.kinematic` grows as ``3^k``
(a 7-joint chain there: 96 s and no convergence on 150 Panda poses).

Parameters (the tangent slots of `pipeline.learn.kinematic`, so covariances and `describe` agree):
``home <- home · exp(rho, phi)``; ``F_i <- F_i · exp(rho_x, rho_y, 0, phi_x, phi_y, 0)`` and
``s_i <- s_i + ds``. Sliding a joint frame along or turning it about its own axis changes nothing,
so those are no parameters: this is what fixes the gauge of parallel (and nearly parallel)
consecutive axes, whose common normal is undetermined -- a product of exponentials has no common
normal. Revolute scales are 1 (commands in radians) unless ``free_scales``; `fit_chain` then keeps
free scales only when the BIC says so by `SCALE_BIC_MARGIN` (`KinematicFit.reasons` stays empty;
`ChainFit.scales_free` says which).

Start (no nominal model): for a part whose orientation is observed, the joint axes come from a
harmonic regression of the rotations on ``(cos, sin)`` of every joint's angle (the other joints
average out; `pipeline.learn.kinematic._harmonic_rotation_axes`), the home rotation from the
chordal mean of the rotations turned back, the axis points and home translation from one linear
least-squares solve (translations are linear in them once the rotations are fixed). A first
Levenberg-Marquardt pass fits the rotations alone (the translation weighted down a thousandfold),
the points are solved again, then everything is refined. A position-only part starts from a
harmonic regression of its positions (`pipeline.learn.kinematic._harmonic_axes`). The chain order
is not known: the command order and its reverse are both fitted and the lower robust cost kept;
where neither explains the data to within the noise, more starts follow (`_restarts`), each the
best start with one joint's axis re-estimated by peeling the others off.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from pipeline.learn import gp
from pipeline.learn import kinematic as kin
from pipeline.learn.gp import single_blas_thread
from pipeline.transforms import project_to_rotation, transform_from_vector, vector_from_transform

#: BIC units by which free revolute scales must beat unit scales to be kept (a clear margin: 10
#: is "very strong" evidence on the usual scale)
SCALE_BIC_MARGIN = 10.0
#: a start whose robust residual sigma is this many times the given noise explains the pair
_EXPLAINED = 3.0
#: translation weight of the first, rotation-only pass
_ROTATION_PASS_WEIGHT = 1e-3
#: iterations each chain order gets before the best one is run to convergence
_RACE_ITERATIONS = 25


@dataclass(frozen=True)
class ChainFit:
    """One long chain per model and what was decided about its scales."""

    fit: kin.KinematicFit
    scales_free: np.ndarray  # (m,) bool: the BIC kept fitted scales (else every scale is 1)
    seconds: float


@dataclass
class _Chain:
    """One model's state in chain order."""

    home: np.ndarray  # (4, 4)
    frames: np.ndarray  # (k, 4, 4)
    scale: np.ndarray  # (k,)

    def copy(self) -> _Chain:
        return _Chain(self.home.copy(), self.frames.copy(), self.scale.copy())


def _rotz(alpha: np.ndarray) -> np.ndarray:
    out = np.zeros((alpha.size, 4, 4))
    c, s = np.cos(alpha), np.sin(alpha)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    out[:, 2, 2] = out[:, 3, 3] = 1.0
    return out


def _transz(alpha: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (alpha.size, 1, 1))
    out[:, 2, 3] = alpha
    return out


def _inverse(t: np.ndarray) -> np.ndarray:
    out = np.zeros_like(t)
    r = np.swapaxes(t[..., :3, :3], -1, -2)
    out[..., :3, :3] = r
    out[..., :3, 3] = -(r @ t[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def forward(chain: _Chain, revolute: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses ``(n, 4, 4)``, the joint frames at each sample before their own motion ``G_i = P_i-1 F_i``
    ``(n, k, 4, 4)`` and the joint motions ``J_i`` ``(n, k, 4, 4)`` at displacements ``theta (n, k)``."""
    n, k = theta.shape
    prefix = np.tile(np.eye(4), (n, 1, 1))
    frames = np.zeros((n, k, 4, 4))
    motions = np.zeros((n, k, 4, 4))
    inverse = _inverse(chain.frames)
    for i in range(k):
        alpha = chain.scale[i] * theta[:, i]
        motion = _rotz(alpha) if revolute[i] else _transz(alpha)
        g = prefix @ chain.frames[i]
        frames[:, i], motions[:, i] = g, motion
        prefix = g @ motion @ inverse[i]
    return prefix @ chain.home, frames, motions


def _adjoint_matrix(t: np.ndarray) -> np.ndarray:
    """``Ad_T`` ``(..., 6, 6)`` of transforms ``(..., 4, 4)`` for twists in ``(v, w)`` order:
    ``[[R, [p]x R], [0, R]]``."""
    r = t[..., :3, :3]
    out = np.zeros((*t.shape[:-2], 6, 6))
    out[..., :3, :3] = r
    out[..., 3:, 3:] = r
    out[..., :3, 3:] = kin._skew(t[..., :3, 3]) @ r
    return out


_UNIT = np.eye(6)
#: the joint frame's perturbation slots rho_x, rho_y, phi_x, phi_y as twists (columns)
_LOCAL = _UNIT[:, [0, 1, 3, 4]]


def _jacobian(chain: _Chain, revolute: np.ndarray, theta: np.ndarray, pose: np.ndarray, frames: np.ndarray,
              motions: np.ndarray) -> np.ndarray:
    """``(n, 6, 6 + 5k)`` derivative of the residual ``(t_pred - t_obs, log(R_pred R_obs^T))`` with
    respect to the tangent slots: each slot's first-order spatial twist ``eta = (v, w)`` moves the
    predicted pose as ``t <- t + v + w x t``, ``R <- exp(w) R`` (the rotation residual's derivative
    is that of its first order, exact at zero residual). A joint frame perturbation ``F <- F
    exp(delta)`` turns ``T_i`` into ``exp(Ad_F (delta - Ad_J delta)) T_i``, carried to the pose by
    the joints before it (``Ad_P``)."""
    n, k = theta.shape
    twists = np.zeros((n, 6, kin.HOME_SLOTS + kin.JOINT_SLOTS * k))
    twists[:, :, :6] = _adjoint_matrix(pose)
    if k:
        ad_g = _adjoint_matrix(frames)  # (n, k, 6, 6)
        local = np.zeros((n, k, 6, 5))
        local[..., :4] = _LOCAL - _adjoint_matrix(motions) @ _LOCAL
        local[..., 5, 4] = np.where(revolute, theta, 0.0)  # the scale: about z (revolute) or along it
        local[..., 2, 4] = np.where(revolute, 0.0, theta)
        joint = ad_g @ local  # (n, k, 6, 5)
        twists[:, :, kin.HOME_SLOTS:] = np.swapaxes(joint, 1, 2).reshape(n, 6, kin.JOINT_SLOTS * k)
    t = pose[:, :3, 3]
    jac = np.empty_like(twists)
    jac[:, :3] = twists[:, :3] - kin._skew(t) @ twists[:, 3:]  # v + w x t = v - [t]x w
    jac[:, 3:] = twists[:, 3:]
    return jac


def _retract(chain: _Chain, delta: np.ndarray) -> _Chain:
    k = chain.scale.size
    step = np.zeros((k + 1, 6))
    step[0] = delta[:6]
    joint = delta[kin.HOME_SLOTS:].reshape(k, kin.JOINT_SLOTS)
    step[1:, 0], step[1:, 1], step[1:, 3], step[1:, 4] = joint[:, 0], joint[:, 1], joint[:, 2], joint[:, 3]
    moves = np.tile(np.eye(4), (k + 1, 1, 1))
    moves[:, :3, :3] = kin._exp_so3(step[:, 3:])
    moves[:, :3, 3] = step[:, :3]
    return _Chain(chain.home @ moves[0], chain.frames @ moves[1:], chain.scale + joint[:, 4])


@dataclass
class _Problem:
    """One model's data in chain order, whitened."""

    theta: np.ndarray  # (n, k) displacements of the used rows
    revolute: np.ndarray  # (k,)
    obs: np.ndarray  # (n, 4, 4)
    weight: np.ndarray  # (n,)
    obj: kin._Objective
    translation_only: bool
    active: np.ndarray  # (6 + 5k,) bool: slots that are parameters


def _residuals(p: _Problem, pose: np.ndarray, t_weight: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Whitened residuals ``(n, 6)``, per-sample distance (m) and angle (rad)."""
    dt = pose[:, :3, 3] - p.obs[:, :3, 3]
    w, angle = kin._log_relative(pose[:, :3, :3], p.obs[:, :3, :3])
    if p.translation_only:
        w, angle = np.zeros_like(w), np.zeros_like(angle)
    r = np.concatenate([dt * (t_weight / p.obj.sigma_t), w / p.obj.sigma_r], axis=1)
    return r, np.linalg.norm(dt, axis=1), angle


def _cost(p: _Problem, r: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    z2 = (r * r).sum(1)
    rho, irls = p.obj.rho(z2)
    return float((p.weight * rho).sum()), irls, z2


def _solve(p: _Problem, start: _Chain, *, max_iterations: int, tolerance: float, t_weight: float = 1.0
           ) -> tuple[_Chain, float, np.ndarray, int, bool]:
    """Robust Levenberg-Marquardt (IRLS normal equations); the chain, its cost, whitened normal matrix
    (full slot layout), iterations and whether it converged."""
    chain = start
    pose, frames, motions = forward(chain, p.revolute, p.theta)
    r, _, _ = _residuals(p, pose, t_weight)
    cost, irls, _ = _cost(p, r)
    lam = 1e-3
    act = np.flatnonzero(p.active)
    scale_w = np.array([t_weight / p.obj.sigma_t] * 3 + [1.0 / p.obj.sigma_r] * 3)
    if p.translation_only:
        scale_w[3:] = 0.0
    hessian = np.zeros((p.active.size, p.active.size))
    converged = False
    it = 0
    while it < max_iterations:
        it += 1
        jac = _jacobian(chain, p.revolute, p.theta, pose, frames, motions)[:, :, act] * scale_w[None, :, None]
        w = p.weight * irls
        flat = jac.reshape(-1, act.size)
        jw = (jac * w[:, None, None]).reshape(-1, act.size)
        a = jw.T @ flat
        g = jw.T @ r.reshape(-1)
        hessian = np.zeros((p.active.size, p.active.size))
        hessian[np.ix_(act, act)] = a
        diag = np.maximum(np.diag(a), 1e-12 * max(float(np.max(np.diag(a))), 1e-300))
        improved = False
        for _ in range(12):
            try:
                step = -np.linalg.solve(a + lam * np.diag(diag), g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            delta = np.zeros(p.active.size)
            delta[act] = step
            trial = _retract(chain, delta)
            t_pose, t_frames, t_motions = forward(trial, p.revolute, p.theta)
            t_r, _, _ = _residuals(p, t_pose, t_weight)
            t_cost, t_irls, _ = _cost(p, t_r)
            if np.isfinite(t_cost) and t_cost <= cost:
                decrease = cost - t_cost
                chain, pose, frames, motions, r, irls = trial, t_pose, t_frames, t_motions, t_r, t_irls
                old, cost = cost, t_cost
                lam = max(lam / 3.0, 1e-9)
                improved = True
                if decrease <= tolerance * max(old, 1e-300):
                    converged = True
                break
            lam *= 8.0
        if not improved:
            converged = True  # no step decreases the cost: a minimum to the optimiser's precision
        if converged:
            break
    return chain, cost, hessian, it, converged


# --- starts --------------------------------------------------------------------------------------
def _solve_translations(rot_home: np.ndarray, axes: np.ndarray, revolute: np.ndarray, theta: np.ndarray,
                        trans: np.ndarray, weight: np.ndarray) -> _Chain:
    """Points of the revolute axes, directions of the prismatic joints and the home translation by
    linear least squares, given the axes ``(k, 3)`` (unit scales): ``t = sum_i L_i-1 (I - R_i) c_i +
    theta_i L_i-1 w_i + L_k t_home``, ``L_i = R_1 ... R_i``."""
    n, k = theta.shape
    blocks = np.zeros((n, 3, 3 * (k + 1)))
    left = np.tile(np.eye(3), (n, 1, 1))
    for i in range(k):
        if revolute[i]:
            rot = kin._rotation_about(axes[None, i], theta[None, :, i])[0]
            blocks[:, :, 3 * i:3 * i + 3] = left @ (np.eye(3) - rot)
            left = left @ rot
        else:
            blocks[:, :, 3 * i:3 * i + 3] = left * theta[:, i, None, None]
    blocks[:, :, 3 * k:] = left
    sw = np.sqrt(weight)[:, None, None]
    design = (blocks * sw).reshape(3 * n, -1)
    rhs = (trans * sw[..., 0]).reshape(-1)
    normal = design.T @ design
    level = max(float(np.trace(normal)) / normal.shape[0], 1e-300)
    for i in range(k):  # the along-axis part of a point is not observable: penalise it alone
        if revolute[i]:
            normal[3 * i:3 * i + 3, 3 * i:3 * i + 3] += 1e-6 * level * np.outer(axes[i], axes[i])
    normal += 1e-12 * level * np.eye(normal.shape[0])
    x = np.linalg.solve(normal, design.T @ rhs)
    points = x[:3 * k].reshape(k, 3)
    direction = axes.copy()
    origin = np.zeros((k, 3))
    scale = np.ones(k)
    for i in range(k):
        if revolute[i]:
            origin[i] = points[i]
        else:
            speed = float(np.linalg.norm(points[i]))
            direction[i] = points[i] / speed if speed > 0 else np.array([0.0, 0.0, 1.0])
            scale[i] = max(speed, 1e-6)
    frames = kin._homogeneous(kin._frame_from_axis(direction), origin)
    return _Chain(kin._homogeneous(rot_home, x[3 * k:]), frames, scale)


def _start(p: _Problem) -> _Chain:
    """A start from the data alone (module docstring)."""
    n, k = p.theta.shape
    th = p.theta.T[None]  # (1, k, n)
    weight = p.weight[None]
    trans = p.obs[:, :3, 3]
    if p.translation_only:
        axes = np.zeros((k, 3))
        cols = np.flatnonzero(p.revolute)
        if cols.size:
            axes[cols] = kin._harmonic_axes(trans.T[None], weight, th[:, cols])[0]
        return _solve_translations(np.eye(3), axes, p.revolute, p.theta, trans, p.weight)
    rot = np.ascontiguousarray(p.obs[:, :3, :3].reshape(n, 9).T)[None]  # (1, 9, n)
    axes = kin._harmonic_rotation_axes(th, rot, weight, p.revolute)[0]
    return _with_axes(p, axes)


def _surrogate_axes(p: _Problem, *, points: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """Joint axes at the reference ``(k, 3)`` and the order evidence ``(k, k)`` from a Gaussian
    process of the data, swept one joint at a time.

    Data of random configurations never hold the other joints still; a smooth surrogate of the
    pose (`pipeline.learn.gp`, interpolating inside the data) can: turning joint ``i`` alone about
    the reference turns the part about that joint's axis at the reference, which is the model's
    ``F_i`` z axis in a product of exponentials in any chain order. With orientations the axis is
    the mean of ``log(R(alpha) R(0)^T) / alpha``; from positions alone the normal of the circle the
    origin runs on (`pipeline.learn.kinematic._circle_axis`). ``evidence[i, j]``: how much joint
    ``i``'s axis turns when joint ``j`` is moved first (nearer ``a``, joint ``j`` carries ``i``'s
    axis; further down, it does not), for the chain order."""
    n, k = p.theta.shape
    y = vector_from_transform(p.obs)[None]
    fit = gp.fit_batch(p.theta, y, mask=(p.weight > 0)[None])
    from scipy.spatial.transform import Rotation  # here: scipy.spatial is 0.5 s of a command's start-up

    spread = np.maximum(p.theta.std(0), 1e-3)
    alpha = np.linspace(-1.0, 1.0, points)

    def axes_at(centre: np.ndarray) -> np.ndarray:
        grid = np.repeat(centre[None], k * points, axis=0)
        for i in range(k):
            grid[i * points:(i + 1) * points, i] += alpha * spread[i]
        pose = transform_from_vector(gp.predict_mean(fit, grid)[0]).reshape(k, points, 4, 4)
        out = np.zeros((k, 3))
        for i in range(k):
            if not p.revolute[i]:
                continue
            a = alpha * spread[i]
            if p.translation_only:
                axis, _ = kin._circle_axis(pose[i, :, :3, 3].T[None], np.ones((1, points)), a[None])
                out[i] = axis[0]
            else:
                rot = project_to_rotation(pose[i, :, :3, :3])
                mid = rot[points // 2]
                vec = Rotation.from_matrix(rot @ mid.T).as_rotvec()
                out[i] = (vec * np.sign(a)[:, None]).sum(0)
        norm = np.linalg.norm(out, axis=1, keepdims=True)
        return np.where(norm > 1e-12, out / np.maximum(norm, 1e-300), np.array([0.0, 0.0, 1.0]))

    centre = np.zeros(k)
    axes = axes_at(centre)
    evidence = np.zeros((k, k))
    for j in range(k):
        shift = np.zeros(k)
        shift[j] = spread[j]
        plus, minus = axes_at(centre + shift), axes_at(centre - shift)
        evidence[:, j] = np.linalg.norm(plus - minus, axis=1)
    np.fill_diagonal(evidence, 0.0)
    return axes, evidence


#: random rotation-only starts of `_rotation_multistart`
_ROTATION_STARTS = 20


def _rotation_residuals(angles: np.ndarray, p: _Problem) -> np.ndarray:
    """Whitened rotation residuals ``(3 n,)`` of the chain of revolute axes given by spherical angles
    ``(2 k,)``, with the home rotation that fits them best (the chordal mean of the rotations turned
    back): a function of the axes alone."""
    return _rotation_residuals_batch(np.asarray(angles, dtype=np.float64)[None], p)[0]


def _rotation_residuals_batch(angles: np.ndarray, p: _Problem) -> np.ndarray:
    """`_rotation_residuals` of ``B`` axis sets at once: ``(B, 2 k)`` -> ``(B, 3 n)``."""
    b = angles.shape[0]
    n, k = p.theta.shape
    a = angles.reshape(b, k, 2)
    axes = np.stack([np.sin(a[..., 0]) * np.cos(a[..., 1]), np.sin(a[..., 0]) * np.sin(a[..., 1]), np.cos(a[..., 0])],
                    axis=-1)
    turned = np.broadcast_to(np.eye(3), (b, n, 3, 3))
    for i in range(k):
        turned = turned @ kin._rotation_about(axes[:, i], np.broadcast_to(p.theta[:, i], (b, n)))
    home = project_to_rotation(np.einsum("bnji,njk,n->bik", turned, p.obs[:, :3, :3], p.weight) + 1e-300 * np.eye(3))
    w, _ = kin._log_relative(turned @ home[:, None], p.obs[None, :, :3, :3])
    return (w * np.sqrt(p.weight)[None, :, None]).reshape(b, -1) / p.obj.sigma_r


def _rotation_jacobian(angles: np.ndarray, p: _Problem) -> np.ndarray:
    """Forward-difference Jacobian ``(3 n, 2 k)`` of `_rotation_residuals` (scipy's '2-point' steps),
    every perturbed axis set in one batch: a fraction of the cost of one call per column."""
    x = np.asarray(angles, dtype=np.float64)
    h = np.sqrt(np.finfo(np.float64).eps) * np.where(x >= 0, 1.0, -1.0) * np.maximum(1.0, np.abs(x))
    h = (x + h) - x  # the step actually taken
    batch = np.vstack([x[None], x[None] + np.diag(h)])
    f = _rotation_residuals_batch(batch, p)
    return ((f[1:] - f[0]) / h[:, None]).T


def _rotation_multistart(p: _Problem, given: Sequence[np.ndarray], rng: np.random.Generator,
                         starts: int = _ROTATION_STARTS) -> np.ndarray | None:
    """The best revolute axes ``(k, 3)`` of the rotations alone from the `given` axes and `starts`
    random ones, each a short least-squares run (scipy, forward differences computed in one batch:
    a rotation-only chain costs microseconds per sample), the best three continued; None if none improves."""
    from scipy.optimize import least_squares

    k = p.theta.shape[1]

    def spherical(axes: np.ndarray) -> np.ndarray:
        u = axes / np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-300)
        return np.stack([np.arccos(np.clip(u[:, 2], -1, 1)), np.arctan2(u[:, 1], u[:, 0])], axis=1).reshape(-1)

    x0s = [spherical(a) for a in given]
    for _ in range(starts):
        x0s.append(spherical(rng.normal(size=(k, 3))))
    short = []
    for x0 in x0s:
        res = least_squares(_rotation_residuals, x0, jac=_rotation_jacobian, args=(p,), method="lm",
                            max_nfev=8 * (2 * k + 1))
        short.append((float(res.cost), res.x))
    short.sort(key=lambda r: r[0])
    best_cost, best = math.inf, None
    for _, x in short[:3]:
        res = least_squares(_rotation_residuals, x, jac=_rotation_jacobian, args=(p,), method="lm",
                            max_nfev=100 * (2 * k + 1))
        if res.cost < best_cost:
            best_cost, best = float(res.cost), res.x
    if best is None:
        return None
    a = best.reshape(k, 2)
    return np.stack([np.sin(a[:, 0]) * np.cos(a[:, 1]), np.sin(a[:, 0]) * np.sin(a[:, 1]), np.cos(a[:, 0])], axis=1)


def _order_from(evidence: np.ndarray) -> np.ndarray:
    """A chain order from `_surrogate_axes`' evidence: a joint whose axis more joints carry (by the
    summed evidence) is further from ``a``."""
    carried = evidence.sum(1)
    return np.argsort(carried, kind="stable")


def _with_axes(p: _Problem, axes: np.ndarray, scale: np.ndarray | None = None) -> _Chain:
    """The chain of given axes ``(k, 3)`` (and revolute scales, default 1): home rotation by the
    chordal mean, the rest linear."""
    n, k = p.theta.shape
    scale = np.ones(k) if scale is None else np.where(p.revolute, scale, 1.0)
    theta = p.theta * scale
    turned = np.tile(np.eye(3), (n, 1, 1))
    for i in range(k):
        if p.revolute[i]:
            turned = turned @ kin._rotation_about(axes[None, i], theta[None, :, i])[0]
    if p.translation_only:
        home_rot = np.eye(3)
    else:
        total = np.einsum("nji,njk,n->ik", turned, p.obs[:, :3, :3], p.weight)
        home_rot = project_to_rotation(total + 1e-300 * np.eye(3))
    chain = _solve_translations(home_rot, axes, p.revolute, theta, p.obs[:, :3, 3], p.weight)
    chain.scale = np.where(p.revolute, scale, chain.scale)
    return chain


def _axes_of(chain: _Chain) -> np.ndarray:
    return chain.frames[:, :3, 2].copy()


def _peeled_axis(p: _Problem, chain: _Chain, i: int) -> np.ndarray | None:
    """Joint ``i``'s axis re-estimated with the others' current motion peeled off: ``P_i-1^-1 Z
    (S_i)^-1`` is the joint's own motion (about an axis in frame ``a`` at the reference), whose
    axis is the top eigenvector of the summed skew parts weighted by the sine of the angle."""
    if not p.revolute[i]:
        return None
    pose, frames, motions = forward(chain, p.revolute, p.theta)
    inverse = _inverse(chain.frames)
    before = frames[:, i] @ inverse[i]  # P_i-1
    after = _inverse(before @ frames[:, i] @ motions[:, i] @ inverse[i]) @ pose  # S_i (with home)
    own = _inverse(before) @ p.obs @ _inverse(after)  # ~ F_i J F_i^-1 per sample
    r = own[:, :3, :3]
    vee = 0.5 * np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], axis=1)
    s = np.sin(chain.scale[i] * p.theta[:, i])
    axis = (p.weight[:, None] * s[:, None] * vee).sum(0)
    norm = float(np.linalg.norm(axis))
    return axis / norm if norm > 1e-9 else None


def _restarts(p: _Problem, best: _Chain, budget: int) -> list[_Chain]:
    """Starts that re-estimate one joint's axis at a time from the best chain so far (`_peeled_axis`)."""
    out: list[_Chain] = []
    axes = _axes_of(best)
    for i in range(p.theta.shape[1]):
        if len(out) >= budget:
            break
        peeled = _peeled_axis(p, best, i)
        if peeled is not None and abs(float(peeled @ axes[i])) < 0.99:
            trial = axes.copy()
            trial[i] = peeled
            out.append(_with_axes(p, trial))
    return out


# --- the fit -------------------------------------------------------------------------------------
def _active(revolute: np.ndarray, free_scales: bool, translation_only: bool) -> np.ndarray:
    k = revolute.size
    active = ~kin._inactive_slots(revolute[None], np.array([translation_only]))[0]
    for i in range(k):
        active[kin.HOME_SLOTS + kin.JOINT_SLOTS * i + 4] = free_scales or not revolute[i]
    if not free_scales:
        for i in range(k):
            active[kin.HOME_SLOTS + kin.JOINT_SLOTS * i + 4] = False
    return active


def _fit_one(theta_cols: np.ndarray, revolute_cols: np.ndarray, obs: np.ndarray, weight: np.ndarray,
             obj: kin._Objective, translation_only: bool, orders: Sequence[np.ndarray], *, free_scales: bool,
             max_iterations: int, tolerance: float, restarts: int, trusted: bool, search: bool = True
             ) -> tuple[_Chain, np.ndarray, float, np.ndarray, int, bool, bool]:
    """The best chain of one model over the chain orders (`orders`, and the one the surrogate's
    evidence gives) and starts: chain, order, cost, hessian, iterations, converged, scales free.

    The axes at the reference do not depend on the chain order, so every order starts from the
    same surrogate axes (`_surrogate_axes`); each is solved with unit scales. A model that no start
    explains to within three times the noise gets the harmonic-regression start and peeled restarts
    (`_restarts`). With `free_scales` the best chain is refitted with free revolute scales, kept
    where the BIC prefers them by `SCALE_BIC_MARGIN`."""
    used = weight > 0
    th_all, ob, w = theta_cols[used], obs[used], weight[used]
    k = theta_cols.shape[1]
    natural = _Problem(th_all, revolute_cols, ob, w, obj, translation_only,
                       _active(revolute_cols, False, translation_only))
    try:
        axes, evidence = _surrogate_axes(natural)
        candidates = [_order_from(evidence), *orders]
    except (gp.InsufficientDataError, np.linalg.LinAlgError, ValueError):
        axes, candidates = None, list(orders)
    seen: set[tuple[int, ...]] = set()
    unique = [o for o in candidates if not (tuple(o) in seen or seen.add(tuple(o)))]  # type: ignore[func-returns-value]
    iterations = 0

    def solve_from(p: _Problem, start: _Chain, limit: int) -> tuple[_Chain, float, np.ndarray, int, bool]:
        nonlocal iterations
        if not translation_only:  # rotations first: a wrong translation start must not steer the axes
            start, _, _, it, _ = _solve(p, start, max_iterations=limit, tolerance=tolerance,
                                        t_weight=_ROTATION_PASS_WEIGHT)
            iterations += it
            start = _with_axes(p, _axes_of(start), start.scale)
        out = _solve(p, start, max_iterations=limit, tolerance=tolerance)
        iterations += out[3]
        return out

    # every order a short race, the best one to convergence (a wrong order's start is far behind)
    race = min(max_iterations, _RACE_ITERATIONS)
    results = []
    for order in unique:
        rev = revolute_cols[order]
        p = _Problem(th_all[:, order], rev, ob, w, obj, translation_only, _active(rev, False, translation_only))
        start = _with_axes(p, axes[order]) if axes is not None else _start(p)
        results.append((p, order, *solve_from(p, start, race)))
        if trusted and _explained(p, results[-1][2]):  # another order can only tie with an explained one
            break
    results.sort(key=lambda r: r[3])
    p, order, chain, cost, hessian, _, converged = results[0]
    if not converged:
        chain, cost, hessian, it, converged = _solve(p, chain, max_iterations=max_iterations, tolerance=tolerance)
        iterations += it
    if not _explained(p, chain) and axes is not None:
        c2, cost2, h2, _, conv2 = solve_from(p, _start(p), max_iterations)
        if cost2 < cost:
            chain, cost, hessian, converged = c2, cost2, h2, conv2
    if search and not _explained(p, chain) and not translation_only and p.revolute.all():
        # the rotations alone have local minima (a UR5's flange behind six wide joints): many cheap
        # rotation-only starts, the best one through the full fit
        found = _rotation_multistart(p, [_axes_of(chain)] + ([axes[order]] if axes is not None else []),
                                     np.random.default_rng(0))
        if found is not None:
            c2, cost2, h2, _, conv2 = solve_from(p, _with_axes(p, found), max_iterations)
            if cost2 < cost:
                chain, cost, hessian, converged = c2, cost2, h2, conv2
    for _ in range(restarts if search else 0):
        if _explained(p, chain):
            break
        better = False
        for start in _restarts(p, chain, budget=k):
            c2, cost2, h2, it2, conv2 = _solve(p, start, max_iterations=max_iterations, tolerance=tolerance)
            iterations += it2
            if cost2 < cost * (1 - 1e-6):
                chain, cost, hessian, converged, better = c2, cost2, h2, conv2, True
        if not better:
            break
    if not (free_scales and p.revolute.any()):
        return chain, order, cost, hessian, iterations, converged, False
    pf = _Problem(p.theta, p.revolute, p.obs, p.weight, obj, translation_only,
                  _active(p.revolute, True, translation_only))
    cf, cost_f, hf, it_f, conv_f = _solve(pf, chain.copy(), max_iterations=max_iterations, tolerance=tolerance)
    iterations += it_f
    extra = int(p.revolute.sum())
    n_res = (3 if translation_only else 6) * p.theta.shape[0]
    if 2.0 * (cost - cost_f) > extra * math.log(max(n_res, 1)) + SCALE_BIC_MARGIN:
        return cf, order, cost_f, hf, iterations, conv_f, True
    return chain, order, cost, hessian, iterations, converged, False


def explains(fit: kin.KinematicFit, i: int = 0) -> bool:
    """Whether usable model ``i`` of a `fit_chain` result explains its rows to within three times
    the noise it was fitted at (its robust residual sigmas, as `_explained` judges a start)."""
    if not fit.usable[i]:
        return False
    return _within_noise(float(fit.residual_sigma_t[i]), float(fit.residual_sigma_r[i]), fit.sigma_t, fit.sigma_r,
                         bool(fit.position_only[i]))


def _explained(p: _Problem, chain: _Chain) -> bool:
    pose, _, _ = forward(chain, p.revolute, p.theta)
    _, dist, angle = _residuals(p, pose)
    return _within_noise(float(np.median(dist)) / kin._CHI3_MEDIAN, float(np.median(angle)) / kin._CHI3_MEDIAN,
                         p.obj.sigma_t, p.obj.sigma_r, p.translation_only)


def _within_noise(residual_t: float, residual_r: float, sigma_t: float, sigma_r: float, position_only: bool) -> bool:
    """The judgement of `explains` and `_explained`: robust residual sigmas within `_EXPLAINED` times
    the noise (the rotation's only where orientations were observed)."""
    return residual_t <= _EXPLAINED * sigma_t and (position_only or residual_r <= _EXPLAINED * sigma_r)


def fit_chain(X: Any, Z: Any, *, kinds: Sequence[kin.JointKind | str], sigma_t: float, sigma_r: float,
              mask: Any = None, weights: Any = None, loss: kin.RobustLoss | str = kin.RobustLoss.SOFT_L1,
              f_scale: float = 2.0, translation_only: Any = False, orders: Sequence[Sequence[int]] | None = None,
              free_scales: bool = False, min_rows: int | None = None, max_iterations: int = 100,
              tolerance: float = 1e-7, restarts: int = 2, noise_known: bool = False, search: bool = True) -> ChainFit:
    """Fit ``m`` serial chains of ``k`` joints (any ``k``) from scratch.

    Arguments as `pipeline.learn.kinematic.fit_kinematic` (``X (n, k)`` or ``(m, n, k)``, ``Z (m, n,
    4, 4)``, ``mask``/``weights (m, n)``, ``translation_only`` True or ``(m,)``). ``orders``: chain
    orders to try (action columns from ``a`` to ``b``; default the command order and its reverse).
    ``free_scales``: also fit the revolute scales and keep them where the BIC prefers them by
    `SCALE_BIC_MARGIN`. ``restarts``: rounds of peeled restarts for a model not explained to within
    three times the given noise. ``noise_known``: ``sigma_t``/``sigma_r`` are the sensor's (not an
    estimate from weaker models): the first order that explains the data to within three times them
    is kept without trying the others. ``search``: for a model no start explains, also the random
    rotation-only starts and the peeled restarts (False: the starts only; for chains of every
    excited joint on pairs that some of them may not move, where the search cannot succeed and
    costs seconds per pair). Never raises for degenerate data: a model with too few rows, a
    constant action or an undetermined axis is not usable, with a reason naming the action column."""
    kind_tuple = kin._parse_kinds(kinds)
    obj = kin._objective(sigma_t, sigma_r, loss, f_scale)
    z_in, tonly_in = kin._translation_targets(Z, translation_only)
    x, z, mask_arr, base_weight = kin._validate(X, z_in, mask, weights, len(kind_tuple))
    if max_iterations < 1 or not tolerance > 0 or restarts < 0:
        raise kin.KinematicInputError(f"max_iterations must be >= 1, tolerance > 0 and restarts >= 0; got "
                                      f"{max_iterations}, {tolerance}, {restarts}")
    import time

    t0 = time.perf_counter()
    k = len(kind_tuple)
    m, n = mask_arr.shape
    tonly = np.zeros(m, dtype=bool) if tonly_in is None else tonly_in
    revolute_cols = np.array([kd is kin.JointKind.REVOLUTE for kd in kind_tuple], dtype=bool)
    if orders is None:
        order_list = [np.arange(k), np.arange(k)[::-1]] if k > 1 else [np.arange(k)]
    else:
        order_list = [np.asarray(o, dtype=np.intp) for o in orders]
        for o in order_list:
            if sorted(o.tolist()) != list(range(k)):
                raise kin.KinematicInputError(f"order {o.tolist()} must be a permutation of 0..{k - 1}")
    p_full = kin.HOME_SLOTS + kin.JOINT_SLOTS * k
    n_par = kin.n_params(kind_tuple) - (0 if free_scales else int(revolute_cols.sum()))
    used = base_weight > 0
    n_rows = used.sum(1)
    total = np.maximum(base_weight.sum(1), 1e-300)
    reference = np.einsum("mn,mnk->mk", base_weight, x) / total[:, None]
    home = np.tile(np.eye(4), (m, 1, 1))
    frames = np.tile(np.eye(4), (m, k, 1, 1))
    scales = np.zeros((m, k))
    order_out = np.tile(np.arange(k), (m, 1))
    covariance = np.zeros((m, p_full, p_full))
    reasons = [""] * m
    converged = np.zeros(m, dtype=bool)
    iterations = np.zeros(m, dtype=np.int64)
    cost = np.full(m, np.nan)
    chi2 = np.zeros(m)
    sig_t = np.full(m, np.nan)
    sig_r = np.full(m, np.nan)
    free = np.zeros(m, dtype=bool)
    with single_blas_thread():
        for i in range(m):
            per_row = 3 if tonly[i] else 6
            need = int(min_rows) if min_rows is not None else math.ceil((n_par - 3 * tonly[i]) / per_row) + 1
            if n_rows[i] < need:
                reasons[i] = f"{n_rows[i]} rows, a {n_par - 3 * int(tonly[i])}-parameter chain needs at least {need}"
            else:
                rows = used[i]
                span = np.ptp(x[i][rows], axis=0) if k else np.zeros(0)
                still = np.flatnonzero(span <= 1e-9 * np.maximum(1.0, np.abs(x[i][rows]).max(0)))
                if still.size:
                    reasons[i] = f"action column {int(still[0])} is constant on the model's rows"
            theta_cols = x[i] - reference[i]
            if reasons[i]:
                home[i] = _rigid_mean(z[i], base_weight[i], bool(tonly[i]))
                continue
            chain, order, c, hessian, it, conv, sf = _fit_one(
                theta_cols, revolute_cols, z[i], base_weight[i], obj, bool(tonly[i]), order_list,
                free_scales=free_scales, max_iterations=max_iterations, tolerance=tolerance, restarts=restarts,
                trusted=noise_known, search=search)
            rev = revolute_cols[order]
            p = _Problem(theta_cols[used[i]][:, order], rev, z[i][used[i]], base_weight[i][used[i]], obj,
                         bool(tonly[i]), _active(rev, sf, bool(tonly[i])))
            pose, _, _ = forward(chain, rev, p.theta)
            r, dist, angle = _residuals(p, pose)
            z2 = (r * r).sum(1)
            chi2[i] = float((p.weight * z2).sum())
            dof = max(per_row * int(n_rows[i]) - int(p.active.sum()), 1)
            _, irls = obj.rho(z2)
            cov, rank_ok = kin._covariance(hessian[None], np.array([float((p.weight * irls * z2).sum()) / dof]),
                                           ~p.active[None])
            covariance[i] = cov[0]
            sig_t[i] = float(np.median(dist)) / kin._CHI3_MEDIAN
            sig_r[i] = np.nan if tonly[i] else float(np.median(angle)) / kin._CHI3_MEDIAN
            home[i], frames[i], scales[i], order_out[i] = chain.home, chain.frames, chain.scale, order
            cost[i], iterations[i], converged[i], free[i] = c, it, conv, sf
            if not (np.isfinite(c) and np.isfinite(chain.frames).all()):
                reasons[i] = "the fit diverged"
            elif not rank_ok[0]:
                reasons[i] = "degenerate: the rows do not determine every parameter (axis or motion unobservable)"
            else:
                reasons[i] = _undetermined_axis(cov[0], order)
            if reasons[i]:
                home[i] = _rigid_mean(z[i], base_weight[i], bool(tonly[i]))
                scales[i] = 0.0
    usable = np.array([not r for r in reasons], dtype=bool)
    log_lik = -np.nan_to_num(cost, nan=0.0) - 0.5 * n_rows * (
        3 * math.log(2 * math.pi * obj.sigma_t ** 2) + np.where(tonly, 0.0, 3 * math.log(2 * math.pi * obj.sigma_r ** 2)))
    fit = kin.KinematicFit(
        kinds=kind_tuple, order=order_out, reference=reference, home=home, joint_frames=frames, scales=scales,
        covariance=covariance, n_params=n_par, usable=usable, reasons=tuple(reasons), converged=converged,
        iterations=iterations, n_rows=n_rows, cost=np.nan_to_num(cost, nan=0.0), fitted_cost=cost, chi2=chi2,
        log_likelihood=log_lik, residual_sigma_t=sig_t, residual_sigma_r=sig_r, sigma_t=obj.sigma_t,
        sigma_r=obj.sigma_r, loss=obj.loss, f_scale=obj.f_scale, translation_only=tonly if tonly.any() else None)
    return ChainFit(fit, free, time.perf_counter() - t0)


def _undetermined_axis(cov: np.ndarray, order: np.ndarray) -> str:
    """Why a fitted chain's joints are not determined: an axis direction uncertain by more than 0.2 rad."""
    k = order.size
    base = kin.HOME_SLOTS + kin.JOINT_SLOTS * np.arange(k)
    diag = np.maximum(np.diagonal(cov), 0.0)
    sd_axis = np.sqrt(diag[base + 2] + diag[base + 3])
    loose = np.flatnonzero(sd_axis > 0.2)
    if loose.size:
        j = int(loose[0])
        return f"the axis of action column {int(order[j])} is undetermined (+- {math.degrees(sd_axis[j]):.0f} deg)"
    return ""


def _rigid_mean(z: np.ndarray, weight: np.ndarray, translation_only: bool) -> np.ndarray:
    """The robust rigid mean an unusable model predicts (chordal mean rotation, mean translation)."""
    w = np.maximum(weight, 0.0)
    total = max(float(w.sum()), 1e-300)
    out = np.eye(4)
    ok = w > 0
    if ok.any():
        out[:3, 3] = (z[ok, :3, 3] * w[ok, None]).sum(0) / total
        if not translation_only:
            out[:3, :3] = project_to_rotation((z[ok, :3, :3] * w[ok, None, None]).sum(0) + 1e-300 * np.eye(3))
    return out


def fit_chain_of(X: Any, Z: Any, *, owners: Any, kinds: Sequence[kin.JointKind | str], sigma_t: float,
                 sigma_r: float, mask: Any = None, weights: Any = None,
                 loss: kin.RobustLoss | str = kin.RobustLoss.SOFT_L1, translation_only: Any = False,
                 free_scales: bool = False, search: bool = True) -> kin.KinematicFit:
    """`fit_chain` of the models ``owners`` (indices into the ``m`` models of ``Z (m, n, 4, 4)``) as a
    fit of all ``m`` (a candidate set's layout: one model per pair); the others are not usable
    ("not a chain of these actions") and predict the identity."""
    z = np.asarray(Z, dtype=np.float64)
    m, n = z.shape[:2]
    own = np.asarray(owners, dtype=np.intp).reshape(-1)
    mask_arr = np.ones((m, n), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    w = None if weights is None else np.asarray(weights, dtype=np.float64)[own]
    tonly = np.broadcast_to(np.asarray(translation_only, dtype=bool), (m,))
    part = fit_chain(X, z[own], kinds=kinds, sigma_t=sigma_t, sigma_r=sigma_r, mask=mask_arr[own], weights=w,
                     loss=loss, translation_only=tonly[own], free_scales=free_scales, search=search).fit
    return expand(part, own, m, translation_only=tonly)


def expand(fit: kin.KinematicFit, owners: np.ndarray, m: int, *, translation_only: np.ndarray | None = None
           ) -> kin.KinematicFit:
    """The models of `fit` placed at indices ``owners`` of ``m`` models; the rest are not usable."""
    k = fit.n_actions
    p_full = kin.HOME_SLOTS + kin.JOINT_SLOTS * k

    def place(values: np.ndarray, fill: Any) -> np.ndarray:
        out = np.full((m, *values.shape[1:]), fill, dtype=values.dtype)
        out[owners] = values
        return out

    reasons = ["not a chain of these actions (another pair's)"] * m
    for i, r in zip(owners, fit.reasons):
        reasons[int(i)] = r
    tonly = np.zeros(m, dtype=bool) if translation_only is None else np.asarray(translation_only, dtype=bool).copy()
    tonly[owners] = fit.position_only
    return kin.KinematicFit(
        kinds=fit.kinds, order=place(fit.order, 0) if k else np.zeros((m, 0), dtype=np.intp),
        reference=place(fit.reference, 0.0), home=_placed_transforms(fit.home, owners, m),
        joint_frames=_placed_transforms(fit.joint_frames, owners, m), scales=place(fit.scales, 0.0),
        covariance=place(fit.covariance, 0.0).reshape(m, p_full, p_full), n_params=fit.n_params,
        usable=place(fit.usable, False), reasons=tuple(reasons), converged=place(fit.converged, False),
        iterations=place(fit.iterations, 0), n_rows=place(fit.n_rows, 0), cost=place(fit.cost, 0.0),
        fitted_cost=place(fit.fitted_cost, np.nan), chi2=place(fit.chi2, 0.0),
        log_likelihood=place(fit.log_likelihood, 0.0), residual_sigma_t=place(fit.residual_sigma_t, np.nan),
        residual_sigma_r=place(fit.residual_sigma_r, np.nan), sigma_t=fit.sigma_t, sigma_r=fit.sigma_r,
        loss=fit.loss, f_scale=fit.f_scale, translation_only=tonly if tonly.any() else None)


def _placed_transforms(values: np.ndarray, owners: np.ndarray, m: int) -> np.ndarray:
    """Transforms ``(len(owners), ..., 4, 4)`` at `owners` of ``m``, identities elsewhere."""
    out = np.broadcast_to(np.eye(4), (m, *values.shape[1:])).copy()
    out[owners] = values
    return out


class Grown(NamedTuple):
    """`grow_chain`'s result: the action columns in command order, and whether the chain of them
    explains the pair (`explains`)."""

    columns: tuple[int, ...]
    explained: bool


def grow_chain(actions: Any, Z: Any, *, start: Sequence[int], mask: Any = None, translation_only: bool = False,
               max_joints: int = 12, rounds: int = 4, relevance: float = 10.0,
               sigma: tuple[float, float] = (1e-3, math.radians(0.1)), search: bool = True) -> Grown:
    """The action columns that move one pair, by incremental joint addition from ``start``.

    The first-order motion test (`pipeline.learn.kinematic.moving_actions`) misses joints deep in
    a chain of wide motions: their effect is not linear in any one command's ``cos, sin`` (on 150
    Panda flange poses it finds joints 2, 4 and 6 of 7). So: fit the chain of the columns found so
    far, run the same test on what it leaves (the residual transforms ``pred^-1 Z``, where the
    found joints' motion no longer hides the others), add what it finds, and repeat until nothing
    is added (at most `rounds` times or `max_joints` columns). ``actions (n, J)``, ``Z (n, 4, 4)``,
    ``mask (n,)``; ``sigma``: the per-axis noise (m, rad) the chains are fitted at; ``search``: as
    `fit_chain`'s (False: the starts only, for a cheap screen)."""
    a = np.asarray(actions, dtype=np.float64)
    z = np.asarray(Z, dtype=np.float64)[None]
    mk = np.ones((1, a.shape[0]), dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(1, -1)
    cols = sorted(int(c) for c in start)

    def fit_of(columns: list[int]) -> kin.KinematicFit:
        return fit_chain(a[:, columns], z, kinds=["revolute"] * len(columns), sigma_t=sigma[0], sigma_r=sigma[1],
                         mask=mk, translation_only=translation_only, restarts=0, search=search).fit

    fitted: tuple[list[int], kin.KinematicFit] | None = None
    for _ in range(rounds):
        if len(cols) >= max_joints or len(cols) >= a.shape[1]:
            break
        fit = fit_of(cols)
        fitted = (list(cols), fit)
        rest = [c for c in range(a.shape[1]) if c not in cols]
        pred = kin.predict(fit, a[:, cols])
        left = np.where(mk[..., None, None], _inverse(pred) @ np.where(mk[..., None, None], z, np.eye(4)), np.eye(4))
        if translation_only:  # what is left of the origin, in frame a
            left = np.broadcast_to(np.eye(4), left.shape).copy()
            left[..., :3, 3] = np.where(mk[..., None], z[..., :3, 3] - pred[..., :3, 3], 0.0)
        moves, decided = kin.moving_actions(a[:, rest], left, mask=mk, translation_only=np.array([translation_only]),
                                            relevance=relevance)
        found = [c for c, moved in zip(rest, moves[:, 0]) if moved and decided[0]]
        if not found:
            break
        cols = sorted(cols + found[:max_joints - len(cols)])
    if fitted is None or fitted[0] != cols:
        fitted = (list(cols), fit_of(cols))
    return Grown(tuple(cols), explains(fitted[1]))
