"""The robust loss and the batched Levenberg-Marquardt core in coefficient space."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.learn.kinematic.forward import _inactive_slots, _joint_basis, _joint_terms, _retract, _State
from pipeline.learn.kinematic.kinds import (
    _CHUNK_VALUES,
    _MAX_DAMPING,
    _MISFIT_FACTOR,
    _MISFIT_ITERATIONS,
    _MISFIT_ITERATIONS_LONG,
    HOME_SLOTS,
    JOINT_SLOTS,
    RobustLoss,
)
from pipeline.learn.kinematic.so3 import _cross, _homogeneous, _skew


@dataclass(frozen=True)
class _Objective:
    sigma_t: float
    sigma_r: float
    loss: RobustLoss
    f_scale: float

    @property
    def c2(self) -> float:
        """Squared-residual scale at which the loss bends: 6 components of RMS ``f_scale``."""
        return 6.0 * self.f_scale**2

    def rho(self, z2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-sample cost ``c2/2 rho(z2/c2)`` and IRLS weight ``rho'(z2/c2)``."""
        c2 = self.c2
        u = z2 / c2
        if self.loss is RobustLoss.LINEAR:
            return 0.5 * z2, np.ones_like(z2)
        if self.loss is RobustLoss.SOFT_L1:
            root = np.sqrt(1.0 + u)
            return c2 * (root - 1.0), 1.0 / root
        if self.loss is RobustLoss.HUBER:
            big = u > 1.0
            root = np.sqrt(np.where(big, u, 1.0))
            return 0.5 * c2 * np.where(big, 2.0 * root - 1.0, u), np.where(big, 1.0 / root, 1.0)
        return 0.5 * c2 * np.log1p(u), 1.0 / (1.0 + u)


@dataclass
class _Solution:
    state: _State
    cost: np.ndarray  # (m,)
    hessian: np.ndarray  # (m, P, P) whitened J^T W J at (or one negligible step before) the solution
    irls_chi2: np.ndarray  # (m,) sum w rho' z^2
    converged: np.ndarray
    iterations: np.ndarray
    z2: np.ndarray  # (m, n) whitened squared residual per sample at the solution
    angle: np.ndarray  # (m, n) rotation error (rad)
    distance: np.ndarray  # (m, n) translation error (m)


# the 12 outputs of a [R | t] 3x4 block, row-major: which are rotation entries
_ROTATION_ENTRIES = np.array([1.0, 1.0, 1.0, 0.0] * 3)
_TRANSLATION_ENTRIES = 1.0 - _ROTATION_ENTRIES
_ROTATION_ROWS = np.flatnonzero(_ROTATION_ENTRIES)
_TRANSLATION_ROWS = np.flatnonzero(_TRANSLATION_ENTRIES)


def _kron(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Products ``a_i b_j`` ``(m, I J, d, d)`` of term stacks ``(m, I, d, d)`` and ``(m, J, d, d)``,
    ordered like the tensor basis (earlier joints vary slowest)."""
    return (a[:, :, None] @ b[:, None]).reshape(a.shape[0], -1, *a.shape[-2:])


def _output_whitening(obj: _Objective) -> np.ndarray:
    """``(4,)`` column scales of ``[R | t]`` that whiten its 12 entries: ``1 / (sqrt(2) sigma_r)``
    for rotation entries (the chordal metric of a small rotation is twice its squared angle),
    ``1 / sigma_t`` for the translation."""
    return np.array([1.0 / (math.sqrt(2.0) * obj.sigma_r)] * 3 + [1.0 / obj.sigma_t])


@dataclass
class _Coefficients:
    """The chain as multilinear coefficients of the tensor basis (``B = 3^k`` products of the
    per-joint bases): whitened ``[R | t] diag(whitening)`` ``= beta(theta) @ value``."""

    value: np.ndarray  # (m, B, 12)
    slope: np.ndarray | None = None  # (m, B, 12, 6 + 4k): d value / d (home and frame slots)


def _term_slopes(state: _State, revolute: np.ndarray) -> np.ndarray:
    """``(m, k, 4, 3, 4, 4)`` derivatives of the joint terms ``E_a`` (`_joint_terms`) along the
    frame slots ``rho_x, rho_y, phi_x, phi_y``: ``F <- F exp(eps)`` moves the axis ``u = z_F`` by
    ``(-phi_x y_F + phi_y x_F)`` and the point by ``(rho_x x_F + rho_y y_F)``."""
    m, k = state.scale.shape
    x, y, u = state.frame_rot[..., 0], state.frame_rot[..., 1], state.frame_rot[..., 2]
    p = state.frame_origin
    out = np.zeros((m, k, 4, 3, 4, 4))
    # point slots (revolute only): E_0 t += d, E_1 t -= d, E_2 t -= u x d
    for slot, d, ud in ((0, x, y), (1, y, -x)):
        out[:, :, slot, 0, :3, 3] = d
        out[:, :, slot, 1, :3, 3] = -d
        out[:, :, slot, 2, :3, 3] = -ud
    for slot, du in ((2, -y), (3, x)):
        sym = du[..., :, None] * u[..., None, :] + u[..., :, None] * du[..., None, :]
        out[:, :, slot, 0, :3, :3] = sym
        out[:, :, slot, 0, :3, 3] = -np.einsum("mkij,mkj->mki", sym, p)
        out[:, :, slot, 1, :3, :] = -out[:, :, slot, 0, :3, :]
        out[:, :, slot, 2, :3, :3] = _skew(du)
        out[:, :, slot, 2, :3, 3] = -_cross(du, p)
    if not revolute.all():
        prismatic = np.zeros((m, k, 4, 3, 4, 4))
        prismatic[:, :, 2, 1, :3, 3] = -y
        prismatic[:, :, 3, 1, :3, 3] = x
        out = np.where(revolute[:, :, None, None, None, None], out, prismatic)
    return out


def _coefficients(state: _State, revolute: np.ndarray, whitening: np.ndarray, *, derivatives: bool
                  ) -> _Coefficients:
    m, k = state.scale.shape
    terms = _joint_terms(state, revolute)
    home = _homogeneous(state.home_rot, state.home_trans) * whitening
    suffix: list[np.ndarray] = [home[:, None]]
    for i in range(k - 1, -1, -1):
        suffix.insert(0, _kron(terms[:, i], suffix[0]))
    value = suffix[0][:, :, :3, :]
    n_basis = value.shape[1]
    if not derivatives:
        return _Coefficients(value.reshape(m, n_basis, 12))
    slope = np.zeros((m, n_basis, 3, 4, HOME_SLOTS + 4 * k))
    # home <- home exp(delta): value G_j (whitened): a rho_j moves the translation column by the
    # rotation's column j; a phi_j turns the rotation columns by [e_j]x
    rot = value[..., :3]
    ratio = whitening[3] / whitening[0]
    for j in range(3):
        slope[..., 3, j] = rot[..., j] * ratio
    slope[..., 1, 3], slope[..., 2, 3] = rot[..., 2], -rot[..., 1]
    slope[..., 0, 4], slope[..., 2, 4] = -rot[..., 2], rot[..., 0]
    slope[..., 0, 5], slope[..., 1, 5] = rot[..., 1], -rot[..., 0]
    if k:
        d_terms = _term_slopes(state, revolute)
        prefix = None
        for i in range(k):
            part = (d_terms[:, i, :, :, None] @ suffix[i + 1][:, None, None]).reshape(m, 4, -1, 4, 4)
            if prefix is None:
                prefix = terms[:, 0]
            else:
                part = (prefix[:, None, :, None] @ part[:, :, None]).reshape(m, 4, n_basis, 4, 4)
                prefix = _kron(prefix, terms[:, i])
            slope[..., HOME_SLOTS + 4 * i:HOME_SLOTS + 4 * i + 4] = np.moveaxis(part[:, :, :, :3, :], 1, -1)
    return _Coefficients(value.reshape(m, n_basis, 12), slope.reshape(m, n_basis, 12, -1))


def _scale_values(value: np.ndarray, revolute: np.ndarray) -> np.ndarray:
    """``(m, k, B, 12)`` coefficients of ``d [R | t] / d alpha_i``: the derivative of a joint's
    basis is a signed selection of it (revolute ``(1, c, s)' = (0, -s, c)``, prismatic
    ``(1, a, 0)' = (0, 1, 0)``), so ``d/d alpha_i (beta @ value) = beta @ V_i``."""
    m, n_basis, _ = value.shape
    k = revolute.shape[1]
    out = np.zeros((m, k, n_basis, 12))
    for i in range(k):
        v = value.reshape(m, 3**i, 3, 3 ** (k - 1 - i), 12)
        o = out[:, i].reshape(m, 3**i, 3, 3 ** (k - 1 - i), 12)
        rev = revolute[:, i, None, None, None]
        o[:, :, 0] = np.where(rev, 0.0, v[:, :, 1])
        o[:, :, 1] = np.where(rev, v[:, :, 2], 0.0)
        o[:, :, 2] = np.where(rev, -v[:, :, 1], 0.0)
    return out


def _tensor_basis(revolute: np.ndarray, scale: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``(m, 3^k, n)`` products of the per-joint bases (`_joint_basis`) at displacements ``theta
    (m, k, n)`` (earlier joints slowest). Samples are the last axis throughout the optimiser:
    numpy's inner loops then run over them."""
    m, k, n = theta.shape
    beta = np.ones((m, 1, n))
    for i in range(k):
        f = _joint_basis(revolute[:, i], scale[:, i, None] * theta[:, i])
        beta = f if i == 0 else (beta[:, :, None, :] * f[:, None, :, :]).reshape(m, -1, n)
    return beta


@dataclass
class _Data:
    """What an optimiser batch fits (samples last): chain displacements ``(m, k, n)``, kinds
    ``(m, k)``, whitened observed ``[R | t]`` ``(m, 12, n)`` and weights ``(m, n)``."""

    theta: np.ndarray
    revolute: np.ndarray
    target: np.ndarray
    weight: np.ndarray
    translation_only: np.ndarray = None  # type: ignore[assignment]  # (m,) bool: the rotation residual does not count

    def __post_init__(self) -> None:
        if self.translation_only is None:
            self.translation_only = np.zeros(self.weight.shape[0], dtype=bool)

    def take(self, idx: np.ndarray) -> _Data:
        return _Data(self.theta[idx], self.revolute[idx], self.target[idx], self.weight[idx],
                     self.translation_only[idx])

    @property
    def residuals_per_row(self) -> np.ndarray:
        """``(m,)`` residual components of a sample: 6, or 3 for a translation-only model."""
        return np.where(self.translation_only, 3, 6)


@dataclass
class _Evaluation:
    cost: np.ndarray  # (m,)
    beta: np.ndarray  # (m, B, n)
    residual: np.ndarray  # (m, 12, n) whitened predicted - observed [R | t]
    z2: np.ndarray  # (m, n)
    angle: np.ndarray  # (m, n) geodesic rotation error (rad)

    def take(self, idx: np.ndarray) -> _Evaluation:
        return _Evaluation(self.cost[idx], self.beta[idx], self.residual[idx], self.z2[idx], self.angle[idx])


def _evaluate(state: _State, data: _Data, obj: _Objective) -> _Evaluation:
    """Robust cost of each model; the rotation error is the exact geodesic angle, from the chordal
    distance ``|R_pred - R_obs|_F = sqrt(8) sin(angle / 2)``."""
    coef = _coefficients(state, data.revolute, _output_whitening(obj), derivatives=False)
    beta = _tensor_basis(data.revolute, state.scale, data.theta)
    residual = np.swapaxes(coef.value, 1, 2) @ beta - data.target
    sq = residual * residual
    chord2 = (_ROTATION_ENTRIES @ sq) * (2.0 * obj.sigma_r**2)
    angle = 2.0 * np.arcsin(np.minimum(np.sqrt(chord2 / 8.0), 1.0))
    if data.translation_only.any():
        angle = np.where(data.translation_only[:, None], 0.0, angle)
    z2 = _TRANSLATION_ENTRIES @ sq + angle**2 / obj.sigma_r**2
    rows, _ = obj.rho(z2)
    return _Evaluation((data.weight * rows).sum(1), beta, residual, z2, angle)


def _normal_equations(state: _State, data: _Data, obj: _Objective, ev: _Evaluation
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IRLS normal matrix ``(m, P, P)`` and gradient ``(m, P)`` in the slot layout, and
    ``sum w rho' z^2``, from moments of the tensor basis.

    The Jacobian of the whitened ``[R | t]`` entries is ``beta_n @ slope`` for the home and frame
    slots and ``theta_n,i beta_n @ V_i`` for scale ``i`` (`_scale_values`), so the normal matrix
    is a contraction of the per-model moments ``M_ij = sum_n w_n theta_i theta_j beta_n beta_n^T``
    (``theta_0 = 1``; one batched product): no per-sample Jacobian. On rotation entries the chordal
    metric of a tangent change equals the squared rotation vector, so this is the Gauss-Newton
    matrix of the (translation, rotation-vector) residual; the gradient of the geodesic cost is the
    chordal one weighted by ``angle / sin(angle)`` per sample."""
    m, k, n = data.theta.shape
    coef = _coefficients(state, data.revolute, _output_whitening(obj), derivatives=True)
    assert coef.slope is not None
    _, drho = obj.rho(ev.z2)
    w = data.weight * drho
    safe = np.clip(ev.angle, 1e-12, 3.0)
    kappa = np.where(ev.angle > 1e-6, np.minimum(safe / np.sin(safe), 10.0), 1.0)
    res = ev.residual.copy()
    res[:, _ROTATION_ROWS] *= kappa[:, None, :]
    tonly = data.translation_only
    if tonly.any():  # a translation-only model: its rotation entries carry no residual and no slope
        res[tonly[:, None] & (_ROTATION_ENTRIES > 0)[None, :]] = 0.0
    beta = ev.beta
    nb = beta.shape[1]
    if k:
        aug = (beta[:, None] * np.concatenate([np.ones((m, 1, n)), data.theta], axis=1)[:, :, None]
               ).reshape(m, (1 + k) * nb, n)  # [beta, theta_1 beta, ...]
    else:
        aug = beta
    left = aug * w[:, None, :]
    moments = left @ np.swapaxes(aug, 1, 2)  # (m, (1+k) B, (1+k) B): blocks M_ij
    grad_moments = left @ np.swapaxes(res, 1, 2)  # (m, (1+k) B, 12): blocks sum w theta_i beta^T res
    slope = coef.slope
    if tonly.any():
        slope = np.where(tonly[:, None, None, None] & (_ROTATION_ENTRIES > 0)[None, None, :, None], 0.0, slope)
    pg = slope.shape[-1]
    slope_t = np.swapaxes(slope.reshape(m, nb * 12, pg), 1, 2)
    spread = (moments[:, :nb, :nb] @ slope.reshape(m, nb, 12 * pg)).reshape(m, nb * 12, pg)
    p_full = pg + k
    hess = np.empty((m, p_full, p_full))
    grad = np.empty((m, p_full))
    hess[:, :pg, :pg] = slope_t @ spread
    grad[:, :pg] = (slope_t @ grad_moments[:, :nb].reshape(m, nb * 12, 1))[..., 0]
    if k:
        scale_values = _scale_values(coef.value, data.revolute)  # (m, k, B, 12)
        if tonly.any():
            scale_values = np.where(tonly[:, None, None, None] & (_ROTATION_ENTRIES > 0), 0.0, scale_values)
        blocks = moments.reshape(m, 1 + k, nb, 1 + k, nb)
        for i in range(k):
            # M_0i V_i -> cross terms with the geometric slots; V_j^T M_ji V_i -> scale block
            mv = blocks[:, :, :, 1 + i, :] @ scale_values[:, i, None]  # (m, 1+k, B, 12)
            hess[:, :pg, pg + i] = (slope_t @ mv[:, 0].reshape(m, nb * 12, 1))[..., 0]
            hess[:, pg:, pg + i] = np.einsum("mjbo,mjbo->mj", scale_values, mv[:, 1:])
            grad[:, pg + i] = np.einsum("mbo,mbo->m", scale_values[:, i], grad_moments[:, (1 + i) * nb:(2 + i) * nb])
        hess[:, pg:, :pg] = np.swapaxes(hess[:, :pg, pg:], 1, 2)
    perm = _slot_permutation(k)
    hess = hess[:, perm][:, :, perm]
    grad = grad[:, perm]
    inactive = _inactive_slots(data.revolute, tonly)
    if inactive.any():
        hess = np.where(inactive[:, :, None] | inactive[:, None, :], 0.0, hess)
        grad = np.where(inactive, 0.0, grad)
    return hess, grad, (w * ev.z2).sum(1)


def _slot_permutation(k: int) -> np.ndarray:
    """Slot layout from the moment layout (home 6, frame slots 4 per joint, then the k scales)."""
    pg = HOME_SLOTS + 4 * k
    perm = list(range(HOME_SLOTS))
    for i in range(k):
        perm += [HOME_SLOTS + 4 * i + j for j in range(4)] + [pg + i]
    return np.array(perm)


def _chunks(idx: np.ndarray, n: int, k: int) -> list[np.ndarray]:
    """Pieces of ``idx`` whose per-sample arrays (about ``(1 + k) 3^k n`` values per model) stay in
    cache: the optimiser is bound by memory traffic, not arithmetic, at large batches."""
    size = max(8, _CHUNK_VALUES // max(1, (1 + k) * 3**k * n))
    return [idx[i:i + size] for i in range(0, idx.size, size)]


def _levenberg_marquardt(state: _State, data: _Data, obj: _Objective, *, max_iterations: int, tolerance: float,
                         owner: np.ndarray | None = None) -> _Solution:
    """Robust (IRLS) Levenberg-Marquardt of ``m`` models at once, in cache-sized chunks.

    A model leaves the batch when the decrease its next step predicts (or, failing that, achieves)
    is below `_stop_limit`, or when no damping finds a lower cost. ``owner (m,)``:
    several starts of one model (chain orders) share an owner; a start whose cost exceeds its
    owner's best by more than ``max(25, best / 2)`` (whitened units) stops: it is not the order
    that will be kept."""
    state = state.copy()
    m, k = state.m, state.k
    n = data.theta.shape[2]
    p = HOME_SLOTS + JOINT_SLOTS * k
    cost = np.full(m, np.inf)
    hess = np.zeros((m, p, p))
    grad = np.zeros((m, p))
    chi2 = np.zeros(m)
    z2 = np.zeros((m, n))
    angle = np.zeros((m, n))
    distance = np.zeros((m, n))
    rows = (data.weight > 0).sum(1)
    misfit_steps = np.zeros(m, dtype=np.int64)

    def keep(ids: np.ndarray, ev: _Evaluation) -> None:
        cost[ids], z2[ids], angle[ids] = ev.cost, ev.z2, ev.angle
        distance[ids] = np.sqrt(_TRANSLATION_ENTRIES @ (ev.residual * ev.residual)) * obj.sigma_t

    evaluations = []
    for chunk in _chunks(np.arange(m), n, k):
        evaluations.append(_evaluate(state.take(chunk), data.take(chunk), obj))
        keep(chunk, evaluations[-1])
    active = _race(np.flatnonzero(np.isfinite(cost)), cost, owner, rows)
    reuse = active.size == m  # same chunks as above: keep their evaluations
    for j, chunk in enumerate(_chunks(active, n, k)):
        ev = evaluations[j] if reuse else _evaluate(state.take(chunk), data.take(chunk), obj)
        hess[chunk], grad[chunk], chi2[chunk] = _normal_equations(state.take(chunk), data.take(chunk), obj, ev)
    del evaluations
    inactive = _inactive_slots(data.revolute, data.translation_only)
    per_row = data.residuals_per_row
    n_slots = p - inactive.sum(1)
    damping = np.full(m, 1e-3)
    converged = np.zeros(m, dtype=bool)
    iterations = np.zeros(m, dtype=np.int64)
    eye = np.eye(p)
    for _ in range(max_iterations):
        active = _race(active, cost, owner, rows)
        if active.size == 0:
            break
        done = np.zeros(m, dtype=bool)
        for chunk in _chunks(active, n, k):
            h, g = hess[chunk], grad[chunk]
            diag = np.diagonal(h, axis1=1, axis2=2)
            scale = np.where(inactive[chunk], 1.0,
                             np.maximum(diag, 1e-12 * diag.max(axis=1, keepdims=True) + 1e-300))
            system = h + eye * (damping[chunk, None] * scale + np.where(inactive[chunk], 1.0, 0.0))[:, :, None]
            try:
                step = np.linalg.solve(system, -g[..., None])[..., 0]
            except np.linalg.LinAlgError:
                step = np.stack([np.linalg.lstsq(a, -b, rcond=None)[0] for a, b in zip(system, g)])
            # decrease the quadratic model predicts: -(g.step + step.H.step / 2)
            predicted = -np.einsum("mp,mp->m", g, step) - 0.5 * np.einsum("mp,mpq,mq->m", step, h, step)
            factor = _variance_factor(chi2[chunk], rows[chunk] * per_row[chunk], n_slots[chunk])
            misfit_steps[chunk] += factor > _MISFIT_FACTOR
            finished = ((predicted <= _stop_limit(cost[chunk], factor, tolerance)) & (damping[chunk] <= 1e-2)) | \
                (misfit_steps[chunk] > (_MISFIT_ITERATIONS if k <= 2 else _MISFIT_ITERATIONS_LONG))
            done[chunk[finished]] = True
            go = np.flatnonzero(~finished)
            if not go.size:
                continue
            ids = chunk[go]
            sub = data.take(ids)
            trial = _retract(state.take(ids), step[go])
            trial_ev = _evaluate(trial, sub, obj)
            iterations[ids] += 1
            better = np.isfinite(trial_ev.cost) & (trial_ev.cost <= cost[ids])
            accepted, rejected = ids[better], ids[~better]
            damping[accepted] = np.maximum(damping[accepted] / 3.0, 1e-9)
            damping[rejected] *= 4.0
            done[rejected[damping[rejected] > _MAX_DAMPING]] = True
            if accepted.size:
                pick = np.flatnonzero(better)
                decrease = cost[accepted] - trial_ev.cost[pick]
                state.assign(accepted, trial.take(pick))
                keep(accepted, trial_ev.take(pick))
                # after a negligible step the normal equations are those of the previous point
                # (they serve the covariance only): do not recompute them
                small = decrease <= _stop_limit(cost[accepted], _variance_factor(
                    chi2[accepted], rows[accepted] * per_row[accepted], n_slots[accepted]), tolerance)
                done[accepted[small]] = True
                more = np.flatnonzero(~small)
                if more.size:
                    hess[accepted[more]], grad[accepted[more]], chi2[accepted[more]] = _normal_equations(
                        state.take(accepted[more]), sub.take(pick[more]), obj, trial_ev.take(pick[more]))
        converged |= done
        active = active[~done[active]]
    return _Solution(state, cost, hess, chi2, converged, iterations, z2, angle, distance)


def _variance_factor(chi2: np.ndarray, residuals: np.ndarray, n_slots: np.ndarray | int) -> np.ndarray:
    """IRLS ``chi^2`` per degree of freedom (``residuals`` components less the active slots): 1 for
    residuals at the given noise."""
    return chi2 / np.maximum(residuals - n_slots, 1)


def _stop_limit(cost: np.ndarray, factor: np.ndarray, tolerance: float) -> np.ndarray:
    """Cost decrease below which a model has converged.

    In whitened units the decrease of a Gauss-Newton step is half its squared length in standard
    errors (for a residual variance factor ``s^2`` of 1), so ``tolerance = 1e-4`` stops at steps of
    about 1.4 % of a standard error: the limit is ``tolerance max(1, s^2)``. A misfit (``s^2 > 9``,
    residuals over three times the given noise: a pair moved by actions outside the subset) stops
    at ``1e-3`` of its cost, or after `_MISFIT_ITERATIONS`: its exact minimum does not matter,
    and in the L1-like regime of a robust loss it would creep for dozens of iterations."""
    return np.where(factor > _MISFIT_FACTOR, 1e-3 * cost, tolerance * np.maximum(1.0, factor))


def _race(active: np.ndarray, cost: np.ndarray, owner: np.ndarray | None, rows: np.ndarray) -> np.ndarray:
    """The active starts still in the race: within ``max(25, best / 2)`` of their owner's best cost;
    if even the best is a misfit (a cost over `_MISFIT_FACTOR` times that of residuals at the noise,
    about 3 per row) only the best: the pair is not this subset's, its order does not matter."""
    if owner is None or not active.size:
        return active
    best = np.full(int(owner.max()) + 1, np.inf)
    finite = np.where(np.isfinite(cost), cost, np.inf)
    np.minimum.at(best, owner, finite)
    lead = best[owner[active]]
    keep = cost[active] <= lead + np.maximum(25.0, 0.5 * lead)
    misfit = lead > _MISFIT_FACTOR * 3.0 * rows[active]
    first = np.zeros(active.size, dtype=bool)
    is_best = np.flatnonzero(finite[active] <= lead)
    _, pos = np.unique(owner[active][is_best], return_index=True)
    first[is_best[pos]] = True
    return active[np.where(misfit, first, keep)]
