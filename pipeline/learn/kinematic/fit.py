"""The fits: `fit_kinematic` (one kind tuple, every start in one batch), `fit_subsets` (every
action subset of a candidate set), the motion tests and the parameter covariance."""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.learn.gp import single_blas_thread
from pipeline.learn.kinematic.forward import _inactive_slots, _State
from pipeline.learn.kinematic.kinds import (
    _NOT_MOVED,
    _RANK_RTOL,
    HOME_SLOTS,
    JOINT_SLOTS,
    MAX_CHAIN_JOINTS,
    JointKind,
    KinematicInputError,
    RobustLoss,
    n_params,
    rows_needed,
)
from pipeline.learn.kinematic.predict import decide_joint_kind, explains, predict
from pipeline.learn.kinematic.results import KinematicFit, select
from pipeline.learn.kinematic.so3 import _homogeneous
from pipeline.learn.kinematic.solver import (
    _ROTATION_ENTRIES,
    _ROTATION_ROWS,
    _TRANSLATION_ROWS,
    _Data,
    _levenberg_marquardt,
    _Objective,
    _output_whitening,
)
from pipeline.learn.kinematic.starts import _init_rigid, _initial_states, _merge_states, _translation_start
from pipeline.learn.kinematic.validation import (
    _objective,
    _parse_kinds,
    _robust_sigma,
    _validate,
    _warm_order,
    _warm_reference,
    _warm_state,
)


def fit_kinematic(X: Any, Z: Any, *, kinds: Sequence[JointKind | str], sigma_t: float, sigma_r: float,
                  mask: Any = None, weights: Any = None, loss: RobustLoss | str = RobustLoss.SOFT_L1,
                  f_scale: float = 2.0, min_rows: int | None = None, init: KinematicFit | None = None,
                  max_iterations: int = 50, tolerance: float = 1e-4, translation_only: Any = False) -> KinematicFit:
    """Fit ``m`` kinematic local models of one kind tuple by robust Levenberg-Marquardt.

    ``X``: ``(n, k)`` commands of the action subset at the training steps, shared by all models,
    or ``(m, n, k)`` per model (to fit many subsets of one kind tuple in one batch). ``Z``:
    ``(m, n, 4, 4)`` observed ``a_from_b`` of each model (pair of parts); entries off ``mask``
    ``(m, n)`` are ignored and may be NaN. ``kinds``: the joint kind of each action column (``()``
    is the rigid model). ``sigma_t`` (m) and ``sigma_r`` (rad): per-axis noise of a relative pose,
    the residuals' scale. ``weights``: optional ``(m, n)`` non-negative per-sample weights (e.g. the
    inverse variance ratio of an observation). ``loss``/``f_scale``: the robust loss and where it
    bends (`RobustLoss`). ``min_rows``: rows a model needs
    (default: ``ceil(n_params / 6) + 1``, i.e. more residuals than parameters plus one sample).
    ``init``: a previous fit of the same kinds (``m`` or 1 models) to start from; its chain
    order and reference are kept (the online monitor's refit after one more sample).
    ``translation_only``: True, or ``(m,)`` flags, for models of a part whose orientation was not
    observed: only ``b``'s origin counts (3 residuals per sample), the home rotation is not a
    parameter, the rotations of ``Z`` are ignored (may be NaN) and the model predicts the identity
    rotation. Their starts come from the positions: one revolute joint from the circle its origin
    runs on, several from a harmonic regression that assumes commands in radians.

    Initialisation: rigid, the chordal mean rotation and the mean translation; revolute, the axis
    from the relative rotations to their chordal mean, the scale by regressing their unwrapped
    angles on the command, the centre by the linear circle fit ``t_i = (I - R_i) c + R_i t_home``;
    prismatic, the direction and scale by regressing the translations on the command; two joints,
    both orders: a revolute+prismatic chain takes the revolute joint's rotation fit and solves the
    translations linearly for each order; two revolute joints, both axes from the invariant
    ``u^T R_i e = const`` (a 10x10 eigenproblem, no scale assumed) and the scales from the angles
    it then exposes (`_init_revolute_pair`); two prismatic joints commute (one order). Both orders are refined in one batch and the lower robust
    cost is kept. Two revolute joints get two more starts that do not need both to move the pair
    (`_init_revolute_peeled`); a start far behind its model's best stops early.
    """
    kind_tuple = _parse_kinds(kinds)
    obj = _objective(sigma_t, sigma_r, loss, f_scale)
    z_in, tonly = _translation_targets(Z, translation_only)
    x, z, mask_arr, base_weight = _validate(X, z_in, mask, weights, len(kind_tuple))
    if max_iterations < 0 or not (tolerance > 0):
        raise KinematicInputError(f"max_iterations must be >= 0 and tolerance > 0; got {max_iterations}, {tolerance}")
    return _fit(x, z, mask_arr, base_weight, kind_tuple, obj, min_rows=min_rows, init=init,
                max_iterations=max_iterations, tolerance=tolerance, translation_only=tonly)


def _translation_targets(Z: Any, translation_only: Any) -> tuple[Any, np.ndarray | None]:
    """``Z`` with the rotations of translation-only models set to the identity (they may be NaN: not
    observed), and the per-model flags ``(m,)`` (None: no model is translation-only)."""
    flags = np.asarray(translation_only, dtype=bool)
    if not flags.any():
        return Z, None
    try:
        z = np.array(Z, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise KinematicInputError(f"Z must be a numeric array ({exc})") from None
    if z.ndim != 4 or z.shape[2:] != (4, 4):
        raise KinematicInputError(f"Z must be (m, n, 4, 4) transforms a_from_b; got shape {z.shape}")
    tonly = np.broadcast_to(flags, (z.shape[0],)).copy() if flags.ndim <= 1 and flags.size in (1, z.shape[0]) \
        else None
    if tonly is None:
        raise KinematicInputError(f"translation_only must be a bool or ({z.shape[0]},) flags; got shape {flags.shape}")
    z[tonly, :, :3, :3] = np.eye(3)
    return z, tonly


def _fit(x: np.ndarray, z: np.ndarray, mask_arr: np.ndarray, base_weight: np.ndarray, kind_tuple: tuple[JointKind, ...],
         obj: _Objective, *, min_rows: int | None, init: KinematicFit | None, max_iterations: int, tolerance: float,
         preset: Sequence[str] | None = None, rigid_fit: KinematicFit | None = None,
         translation_only: np.ndarray | None = None) -> KinematicFit:
    """`fit_kinematic` on validated arrays (``x (m, n, k)``); ``preset``: reasons that mark models
    not usable before fitting (they get their rigid mean only); ``rigid_fit``: the rigid models of
    the same ``m`` pairs and rows, to take a fallback from instead of fitting it again;
    ``translation_only (m,)``: models fitted to ``b``'s origin alone (`fit_kinematic`)."""
    k = len(kind_tuple)
    m, n = mask_arr.shape
    p = n_params(kind_tuple)
    tonly = np.zeros(m, dtype=bool) if translation_only is None else np.asarray(translation_only, dtype=bool)
    per_row = np.where(tonly, 3, 6)
    p_model = p - 3 * tonly  # a translation-only model has no home rotation
    if min_rows is None:
        need = np.where(tonly, rows_needed(kind_tuple, translation_only=True), rows_needed(kind_tuple))
    else:
        need = np.full(m, int(min_rows))
    # [R | t] entries row-major with samples last (m, 12, n); unseen rows (and a translation-only
    # model's rotations) become the identity
    z = np.where(tonly[:, None, None, None] & (np.arange(4) < 3)[:, None] & (np.arange(4) < 3)[None, :],
                 np.eye(4), z) if tonly.any() else z
    observed = np.ascontiguousarray(np.swapaxes(np.where(mask_arr[..., None, None], z, np.eye(4))[..., :3, :]
                                                .reshape(m, n, 12), 1, 2))
    rot_obs = np.ascontiguousarray(observed[:, _ROTATION_ROWS])
    trans_obs = np.ascontiguousarray(observed[:, _TRANSLATION_ROWS])
    target = observed * np.tile(_output_whitening(obj), 3)[:, None]
    used = base_weight > 0
    n_rows = used.sum(1)
    reasons = [""] * m if preset is None else list(preset)
    for i in np.flatnonzero(n_rows < need):
        reasons[i] = f"{n_rows[i]} rows, a {p_model[i]}-parameter model needs at least {need[i]}"
    if k:
        lo = np.where(used[..., None], x, np.inf).min(1)
        hi = np.where(used[..., None], x, -np.inf).max(1)
        span = hi - lo
        for i, c in zip(*np.nonzero(span <= 1e-9 * np.maximum(1.0, np.abs(np.where(np.isfinite(lo), lo, 0.0))))):
            if not reasons[i] and n_rows[i]:
                reasons[i] = f"action column {c} is constant on the model's rows"
    if init is not None:
        reference = _warm_reference(init, kind_tuple, m)
    else:
        total = np.maximum(base_weight.sum(1), 1e-300)
        reference = np.einsum("mn,mnk->mk", base_weight, x) / total[:, None] if k else np.zeros((m, 0))
    theta_cols = x - reference[:, None, :]
    fit_models = np.array([not r for r in reasons], dtype=bool)
    idx = np.flatnonzero(fit_models)
    revolute_cols = np.array([kd is JointKind.REVOLUTE for kd in kind_tuple], dtype=bool)

    state = _State(np.tile(np.eye(3), (m, 1, 1)), np.zeros((m, 3)), np.tile(np.eye(3), (m, k, 1, 1)),
                   np.zeros((m, k, 3)), np.zeros((m, k)))
    order = np.tile(np.arange(k), (m, 1))
    hessian = np.zeros((m, HOME_SLOTS + JOINT_SLOTS * k, HOME_SLOTS + JOINT_SLOTS * k))
    cost = np.full(m, np.nan)
    irls_chi2 = np.zeros(m)
    converged = np.zeros(m, dtype=bool)
    iterations = np.zeros(m, dtype=np.int64)
    z2, angle, distance = np.zeros((m, n)), np.zeros((m, n)), np.zeros((m, n))  # per-sample errors at the end
    with single_blas_thread():
        if idx.size:
            starts: list[tuple[_State, np.ndarray | None]]
            if init is not None:
                starts = [(_warm_state(init, m).take(idx), None)]
            else:
                th_idx = np.ascontiguousarray(np.swapaxes(theta_cols[idx], 1, 2))
                starts = list(_initial_states(kind_tuple, th_idx, rot_obs[idx], trans_obs[idx], base_weight[idx]))
                if tonly[idx].any():  # rotations say nothing there: start those from the translations
                    merged: list[tuple[_State, np.ndarray | None]] = []
                    for state0, order0 in starts:
                        assert order0 is not None
                        merged.append((_merge_states(state0, _translation_start(
                            kind_tuple, th_idx, trans_obs[idx], base_weight[idx], order0), tonly[idx]), order0))
                    starts = merged
            states, orders, owners = [], [], []
            for start, start_order in starts:
                states.append(start)
                if start_order is None:
                    orders.append(_warm_order(init, m)[idx])
                else:
                    orders.append(np.tile(start_order, (idx.size, 1)))
                owners.append(idx)
            batch = _State.concatenate(states)
            batch_order = np.concatenate(orders)
            owner = np.concatenate(owners)
            theta = np.take_along_axis(theta_cols[owner], batch_order[:, None, :], axis=2)
            data = _Data(np.ascontiguousarray(np.swapaxes(theta, 1, 2)), revolute_cols[batch_order], target[owner],
                         base_weight[owner], tonly[owner])
            sol = _levenberg_marquardt(batch, data, obj, max_iterations=max_iterations, tolerance=tolerance,
                                       owner=owner if len(starts) > 1 else None)
            best = _best_per_owner(owner, sol.cost, m)
            keep = best[idx]
            state.assign(idx, sol.state.take(keep))
            order[idx] = batch_order[keep]
            hessian[idx], cost[idx], irls_chi2[idx] = sol.hessian[keep], sol.cost[keep], sol.irls_chi2[keep]
            converged[idx], iterations[idx] = sol.converged[keep], sol.iterations[keep]
            z2[idx], angle[idx], distance[idx] = sol.z2[keep], sol.angle[keep], sol.distance[keep]
        fitted_cost = cost.copy()
        revolute = revolute_cols[order] if k else np.zeros((m, 0), dtype=bool)
        dof = np.maximum(per_row * n_rows - p_model, 1)
        factor = irls_chi2 / dof
        covariance, rank_ok = _covariance(hessian, factor, _inactive_slots(revolute, tonly))
        joint_reasons = _joint_degeneracy(covariance, state.scale, order) if k else [""] * m
        diverged = ~np.isfinite(cost) | ~np.isfinite(state.scale).all(1)
        for i in idx:
            if diverged[i]:
                reasons[i] = "the fit diverged"
            elif not rank_ok[i]:
                reasons[i] = "degenerate: the rows do not determine every parameter (axis or motion unobservable)"
            else:
                reasons[i] = joint_reasons[i]
        unusable = np.array([bool(r) for r in reasons], dtype=bool)
        fallback = np.flatnonzero(unusable & (n_rows > 0))
        if fallback.size and rigid_fit is not None:
            state.home_rot[fallback] = rigid_fit.home[fallback, :3, :3]
            state.home_trans[fallback] = rigid_fit.home[fallback, :3, 3]
            covariance[fallback] = 0.0
            covariance[fallback, :HOME_SLOTS, :HOME_SLOTS] = rigid_fit.covariance[fallback]
            cost[fallback], converged[fallback] = rigid_fit.cost[fallback], rigid_fit.converged[fallback]
            iterations[fallback] = rigid_fit.iterations[fallback]
        elif fallback.size:
            rigid = _levenberg_marquardt(
                _init_rigid(rot_obs[fallback], trans_obs[fallback], base_weight[fallback]),
                _Data(np.zeros((fallback.size, 0, n)), np.zeros((fallback.size, 0), dtype=bool), target[fallback],
                      base_weight[fallback], tonly[fallback]), obj, max_iterations=max_iterations, tolerance=tolerance)
            state.home_rot[fallback] = rigid.state.home_rot
            state.home_trans[fallback] = rigid.state.home_trans
            rigid_cov, _ = _covariance(rigid.hessian, rigid.irls_chi2 / np.maximum(
                per_row[fallback] * n_rows[fallback] - p_model[fallback] + (p - HOME_SLOTS), 1),
                _inactive_slots(np.zeros((fallback.size, 0), dtype=bool), tonly[fallback]))
            covariance[fallback] = 0.0
            covariance[fallback, :HOME_SLOTS, :HOME_SLOTS] = rigid_cov
            cost[fallback], converged[fallback], iterations[fallback] = rigid.cost, rigid.converged, rigid.iterations
            z2[fallback], angle[fallback], distance[fallback] = rigid.z2, rigid.angle, rigid.distance
        state.scale[unusable] = 0.0
        empty = unusable & (n_rows == 0)
        cost[empty] = 0.0
    chi2 = (base_weight * z2).sum(1)
    sig_t = _robust_sigma(distance, used)
    sig_r = _robust_sigma(angle, used)
    if rigid_fit is not None and fallback.size:
        chi2[fallback] = rigid_fit.chi2[fallback]
        sig_t[fallback] = rigid_fit.residual_sigma_t[fallback]
        sig_r[fallback] = rigid_fit.residual_sigma_r[fallback]
    log_lik = -cost - 0.5 * n_rows * (3 * math.log(2 * math.pi * obj.sigma_t**2)
                                      + np.where(tonly, 0.0, 3 * math.log(2 * math.pi * obj.sigma_r**2)))
    frames = _homogeneous(state.frame_rot, state.frame_origin)
    return KinematicFit(kinds=kind_tuple, order=order, reference=reference, home=_homogeneous(state.home_rot,
                                                                                             state.home_trans),
                        joint_frames=frames, scales=state.scale, covariance=covariance, n_params=p,
                        usable=~unusable, reasons=tuple(reasons), converged=converged, iterations=iterations,
                        n_rows=n_rows, cost=cost, fitted_cost=fitted_cost, chi2=chi2, log_likelihood=log_lik, residual_sigma_t=sig_t,
                        residual_sigma_r=sig_r, sigma_t=obj.sigma_t, sigma_r=obj.sigma_r, loss=obj.loss,
                        f_scale=obj.f_scale, translation_only=tonly if tonly.any() else None)


@dataclass(frozen=True)
class SubsetFits:
    """Kinematic local models of every requested action subset of one candidate set (`fit_subsets`)."""

    fits: dict[tuple[int, ...], KinematicFit]
    """Per action subset (action columns, ascending), the ``m`` models of the candidate pairs."""
    kinds: dict[int, JointKind]
    """The joint kind decided (or given) for each action column that occurs in a subset."""
    moves: np.ndarray
    """``(J, m)`` bool: action column ``j`` moves pair ``i`` (`fit_subsets` says how this is decided)."""


def fit_subsets(actions: Any, Z: Any, *, subsets: Sequence[Sequence[int]], sigma_t: float, sigma_r: float,
                mask: Any = None, weights: Any = None, loss: RobustLoss | str = RobustLoss.SOFT_L1,
                f_scale: float = 2.0, kinds: Mapping[int, JointKind | str] | None = None, relevance: float = 10.0,
                max_iterations: int = 50, tolerance: float = 1e-4, translation_only: Any = False) -> SubsetFits:
    """Fit the models of every action subset (sizes 0 to `MAX_CHAIN_JOINTS`) of ``m`` candidate pairs, batched.

    ``actions (n, J)``: all commands; ``Z (m, n, 4, 4)``, ``mask``, ``weights``, ``loss``, ``sigma_*``
    as in `fit_kinematic`; ``subsets``: tuples of action columns. The work is cut by two decisions:

    - each joint has one kind for every pair: its single-action models are fitted as revolute and
      as prismatic (all pairs and joints in one batch per kind) and `decide_joint_kind` picks the
      lower summed BIC over the pairs that joint moves alone by the first-order test below, unless
      ``kinds`` gives it;
    - a model of two or more actions is fitted only for pairs that all its joints move (``moves``). A pair
      that a single-joint model explains to within the noise (robust residual sigmas below three
      times the given ones) is moved by that joint alone, unless another joint's first-order effect
      on what that joint's model leaves (the residual transforms) exceeds ``relevance``: at a high
      noise three sigmas hide a joint (an xArm6's forearm behind its elbow at the paper's noise);
      otherwise a joint moves it if the F
      statistic of its first-order effect (`_motion_statistics`: a linear regression of the pair's
      whitened 12-vector on ``(cos q, sin q, q)`` of every command, tested per command and entry)
      exceeds ``relevance``. The
      other two-action models are not usable ("action j does not move the pair") and predict their
      rigid mean: such a pair is explained by a smaller subset, a candidate of its own. Erring
      towards "moves" costs time, not models.

    The chains of all subsets of one kind tuple are fitted in one batch (commands per
    model). ``translation_only``: as in `fit_kinematic` (per pair). Raises `KinematicInputError` for a
    subset of more than two actions."""
    obj = _objective(sigma_t, sigma_r, loss, f_scale)
    try:
        a = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise KinematicInputError(f"actions must be a numeric array ({exc})") from None
    if a.ndim != 2:
        raise KinematicInputError(f"actions must be (n, J) commands; got shape {a.shape}")
    n_joints = a.shape[1]
    wanted = []
    for subset in subsets:
        cols = tuple(sorted(int(c) for c in subset))
        if len(set(cols)) != len(cols) or any(not 0 <= c < n_joints for c in cols):
            raise KinematicInputError(f"subset {tuple(subset)} must hold distinct action columns in 0..{n_joints - 1}")
        if len(cols) > MAX_CHAIN_JOINTS:
            raise KinematicInputError(f"subset {cols} has {len(cols)} actions; fit_subsets fits subsets of at most "
                                      f"{MAX_CHAIN_JOINTS}")
        wanted.append(cols)
    z_in, tonly_in = _translation_targets(Z, translation_only)
    _, z, mask_arr, base_weight = _validate(a[:, :0], z_in, mask, weights, 0)
    m, n = mask_arr.shape
    tonly = np.zeros(m, dtype=bool) if tonly_in is None else tonly_in
    settings = {"min_rows": None, "init": None, "max_iterations": max_iterations, "tolerance": tolerance}

    rigid: KinematicFit | None = None

    def batch(cols_per_model: Sequence[tuple[int, ...]], model_of: np.ndarray, kind_tuple: tuple[JointKind, ...],
              preset: list[str] | None = None) -> KinematicFit:
        x = np.stack([a[:, list(c)] for c in cols_per_model]) if kind_tuple else np.zeros((len(model_of), n, 0))
        fallback = None if rigid is None else select(rigid, model_of)
        return _fit(x, z[model_of], mask_arr[model_of], base_weight[model_of], kind_tuple, obj, preset=preset,
                    rigid_fit=fallback, translation_only=tonly[model_of], **settings)  # type: ignore[arg-type]

    everyone = np.arange(m)
    rigid = batch([()] * m, everyone, ())
    joints = sorted({c for cols in wanted for c in cols})
    given = {int(j): JointKind(kd) for j, kd in (kinds or {}).items()}
    singles: dict[int, KinematicFit] = {}
    decided: dict[int, JointKind] = {}
    moves = np.zeros((n_joints, m), dtype=bool)
    explained = np.zeros((n_joints, m), dtype=bool)
    if joints:
        # which commands move each pair, from a linear test that needs no fit: a joint's kind is decided
        # on the pairs it moves alone (a pair moved by two joints can be fitted as well by the wrong kind)
        moves = _motion_statistics(a, z, base_weight, obj, tonly) > relevance
        model_of = np.tile(everyone, len(joints))
        single_cols = [(j,) for j in joints for _ in range(m)]
        per_kind = {}
        for kind in JointKind:
            if any(given.get(j, kind) is kind for j in joints):
                per_kind[kind] = batch(single_cols, model_of, (kind,))
        for pos, j in enumerate(joints):
            part = np.arange(pos * m, (pos + 1) * m)
            options = {kind: select(fit, part) for kind, fit in per_kind.items()}
            if j in given:
                decided[j] = given[j]
            else:
                only_j = moves[j] & ~np.delete(moves, j, axis=0).any(axis=0)
                decided[j] = decide_joint_kind(options[JointKind.REVOLUTE], options[JointKind.PRISMATIC],
                                               pairs=only_j)
            singles[j] = options[decided[j]]
            explained[j] = explains(singles[j], 3.0)
        moves[[j for j in range(n_joints) if j not in decided]] = False
    # a pair that one joint explains to within the noise is moved by that joint alone, unless another
    # joint explains what that joint's model leaves (at a high noise "within the noise" is loose)
    alone = explained.any(0)
    if alone.any():
        first = np.argmax(explained, axis=0)  # (m,) the first joint that explains each pair
        strong = moves.copy()
        for j in np.unique(first[alone]):
            who = np.flatnonzero(alone & (first == j))
            left = np.linalg.inv(predict(singles[j], a[:, [j]], models=who)) @ z[who]  # what j leaves
            rest = _motion_statistics(a, left, base_weight[who], obj, tonly[who]) > relevance
            strong[:, who] = (strong[:, who] & rest) | explained[:, who]
        moves[:, alone] = strong[:, alone]
    out: dict[tuple[int, ...], KinematicFit] = {}
    pairs = [cols for cols in dict.fromkeys(wanted) if len(cols) >= 2]
    for kind_tuple in dict.fromkeys(tuple(decided[c] for c in cols) for cols in pairs):
        group = [cols for cols in pairs if tuple(decided[c] for c in cols) == kind_tuple]
        preset = []
        for cols in group:
            for i in range(m):
                still = [c for c in cols if not moves[c, i]]
                preset.append(f"action column {still[0]} does not move the pair (not fitted: {_NOT_MOVED})"
                              if still else "")
        fit = batch([cols for cols in group for _ in range(m)], np.tile(everyone, len(group)), kind_tuple, preset)
        for g, cols in enumerate(group):
            out[cols] = select(fit, np.arange(g * m, (g + 1) * m))
    for cols in wanted:
        if not cols:
            out[cols] = rigid
        elif len(cols) == 1:
            out[cols] = singles[cols[0]]
    return SubsetFits(fits={cols: out[cols] for cols in dict.fromkeys(wanted)}, kinds=decided, moves=moves)


def _weighted_least_squares(features: np.ndarray, weight: np.ndarray, y: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per pair, the weighted least-squares fit of ``y`` (m, 12, n) on ``features`` (F, n) with a
    tiny ridge: the inverse Gram matrix (m, F, F), the coefficients (m, F, 12), the residual sums of
    squares (m, 12) and the residual degrees of freedom (m,)."""
    width = features.shape[0]
    fw = features[None] * weight[:, None, :]
    gram = fw @ features.T
    gram = gram + 1e-10 * np.trace(gram, axis1=1, axis2=2)[:, None, None] / width * np.eye(width)
    rhs = fw @ np.swapaxes(y, 1, 2)  # (m, F, 12)
    inverse = np.linalg.inv(gram)
    coef = inverse @ rhs
    rss = np.maximum(np.einsum("mn,mon->mo", weight, y * y) - np.einsum("mfo,mfo->mo", rhs, coef), 1e-300)
    dof = np.maximum((weight > 0).sum(1) - width, 1)
    return inverse, coef, rss, dof


def _motion_statistics(actions: np.ndarray, z: np.ndarray, weight: np.ndarray, obj: _Objective,
                       translation_only: np.ndarray | None = None) -> np.ndarray:
    """``(J, m)`` evidence that command ``j`` moves pair ``i``: the largest over the 12 whitened
    entries of ``Z (m, n, 4, 4)`` of the partial F statistic of ``j``'s first-order features
    ``(cos q_j, sin q_j, q_j)`` in a weighted linear regression on those of all commands (3 and
    ``rows - 1 - 3 J`` degrees of freedom). Linear, so it does not depend on a nonlinear fit
    converging; the other commands' first-order motion is regressed out, so a joint shows even
    when another one moves the pair far more."""
    m, n = weight.shape
    n_cmd = actions.shape[1]
    y = np.swapaxes(np.where(weight[..., None, None] > 0, z, np.eye(4))[..., :3, :].reshape(m, n, 12), 1, 2)
    y = y * np.tile(_output_whitening(obj), 3)[:, None]  # (m, 12, n)
    features = np.concatenate([np.ones((1, n)), np.cos(actions.T), np.sin(actions.T), actions.T])  # (1 + 3J, n)
    inverse, coef, rss, dof = _weighted_least_squares(features, weight, y)
    out = np.zeros((n_cmd, m))
    for j in range(n_cmd):
        block = np.array([1 + j, 1 + n_cmd + j, 1 + 2 * n_cmd + j])
        c = coef[:, block]  # (m, 3, 12)
        wald = np.einsum("mfo,mfg,mgo->mo", c, np.linalg.inv(inverse[:, block][:, :, block]), c)
        f_stat = (wald / 3.0) / (rss / dof[:, None])
        if translation_only is not None and translation_only.any():  # constant rotation entries: round-off
            f_stat = np.where(translation_only[:, None] & (_ROTATION_ENTRIES > 0), 0.0, f_stat)
        out[j] = np.max(f_stat, axis=1)
    return np.where((weight > 0).sum(1) > features.shape[0], out, np.inf)  # too few rows to tell: assume it moves


def moving_actions(actions: Any, Z: Any, *, mask: Any = None, translation_only: Any = False,
                   relevance: float = 10.0, floor: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """``(J, m)`` bool: command ``j`` moves pair ``i``, and ``(m,)`` bool: the data decide it (a pair
    with fewer rows than twice the first-order features is undecided), from the data alone (no fit,
    no noise level):
    the partial F statistic of every feature of ``j`` in a linear regression of the pair's ``[R | t]``
    entries on ``(cos q, sin q, q)`` of every command and the products of the cosines and sines of
    every two (`_interaction_statistics`; first order only, `_motion_statistics`, where the rows are
    fewer than twice the features) exceeds ``relevance``, and the pair moves by more than ``floor``
    (m, or rad-like rotation entries; round-off of noise-free data is not motion). The products
    matter: the first-order features of a joint deep in a chain of wide motions explain little of
    it (a hand behind four joints: F 14 to 16 for its inner joints, 140 to 220 with the products).
    ``actions (n, J)``, ``Z (m, n, 4, 4)``, ``mask (m, n)``, ``translation_only (m,)`` as in
    `fit_subsets`."""
    a = np.asarray(actions, dtype=np.float64)
    z_in, tonly = _translation_targets(Z, translation_only)
    _, z, mask_arr, weight = _validate(a[:, :0], z_in, mask, None, 0)
    m, n = mask_arr.shape
    if m == 0:
        return np.zeros((a.shape[1], 0), dtype=bool), np.zeros(0, dtype=bool)
    unit = _Objective(1.0 / math.sqrt(2.0), 1.0, RobustLoss.LINEAR, 1.0)  # whitening 1 for every entry
    n_cmd = a.shape[1]
    rows = (weight > 0).sum(1)
    rich = rows >= 2 * (1 + 3 * n_cmd + 2 * n_cmd * (n_cmd - 1))
    decided = rows >= 2 * (1 + 3 * n_cmd)
    f_stat = np.zeros((n_cmd, m))
    for use, statistic in ((rich, _interaction_statistics), (decided & ~rich, None)):
        if use.any():
            t = None if tonly is None else tonly[use]
            f_stat[:, use] = statistic(a, z[use], weight[use], t) if statistic is not None else \
                _motion_statistics(a, z[use], weight[use], unit, t)
    y = np.swapaxes(np.where(weight[..., None, None] > 0, z, np.eye(4))[..., :3, :].reshape(m, n, 12), 1, 2)
    spread = np.sqrt(np.maximum(np.einsum("mn,mon->mo", weight, (y - (y @ weight[..., None]) /
                                                                 np.maximum(weight.sum(1), 1)[:, None, None]) ** 2)
                                / np.maximum(weight.sum(1), 1)[:, None], 0.0)).max(axis=1)  # (m,)
    return (f_stat > relevance) & (spread > floor)[None, :] & decided[None, :], decided


def _interaction_statistics(actions: np.ndarray, z: np.ndarray, weight: np.ndarray,
                            translation_only: np.ndarray | None) -> np.ndarray:
    """``(J, m)`` largest over the 12 entries of ``Z (m, n, 4, 4)`` of the partial F statistic of
    all features that involve command ``j`` (its ``cos, sin, q`` and its products ``cos cos, cos sin,
    sin cos, sin sin`` with every other command) in a weighted linear regression on all of them."""
    m, n = weight.shape
    n_cmd = actions.shape[1]
    y = np.swapaxes(np.where(weight[..., None, None] > 0, z, np.eye(4))[..., :3, :].reshape(m, n, 12), 1, 2)
    cos, sin = np.cos(actions.T), np.sin(actions.T)
    features: list[np.ndarray] = [np.ones(n)]
    owners: list[tuple[int, ...]] = [()]
    for j in range(n_cmd):
        features += [cos[j], sin[j], actions[:, j]]
        owners += [(j,)] * 3
    for i in range(n_cmd):
        for j in range(i + 1, n_cmd):
            features += [cos[i] * cos[j], cos[i] * sin[j], sin[i] * cos[j], sin[i] * sin[j]]
            owners += [(i, j)] * 4
    f = np.array(features)
    inverse, coef, rss, dof = _weighted_least_squares(f, weight, y)
    out = np.zeros((n_cmd, m))
    for j in range(n_cmd):
        block = np.array([k for k, o in enumerate(owners) if j in o])
        c = coef[:, block]
        wald = np.einsum("mfo,mfg,mgo->mo", c, np.linalg.inv(inverse[:, block][:, :, block]), c)
        f_stat = (wald / block.size) / (rss / dof[:, None])
        if translation_only is not None and translation_only.any():  # constant rotation entries: round-off
            f_stat = np.where(translation_only[:, None] & (_ROTATION_ENTRIES > 0), 0.0, f_stat)
        out[j] = np.max(f_stat, axis=1)
    return out


def _best_per_owner(owner: np.ndarray, cost: np.ndarray, m: int) -> np.ndarray:
    """``(m,)`` index into the batch of the lowest-cost start of each model (-1 if none)."""
    key = np.where(np.isfinite(cost), cost, np.inf)
    ranked = np.lexsort((np.arange(owner.size), key, owner))  # by owner, then cost, then start
    first = np.ones(ranked.size, dtype=bool)
    first[1:] = owner[ranked][1:] != owner[ranked][:-1]
    best = np.full(m, -1)
    best[owner[ranked[first]]] = ranked[first]
    return best


def _covariance(hessian: np.ndarray, factor: np.ndarray, inactive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pseudo-inverse covariance ``(m, P, P)`` (times the variance factor) and whether the active
    block had full rank, from whitened normal matrices.

    On the matrix scaled to unit diagonal (so the test does not depend on the slots' units): a
    Cholesky factorisation for the well-conditioned ones, and an eigendecomposition (dropping
    eigenvalues below ``1e-10`` of the largest) for those with a small pivot."""
    m, p, _ = hessian.shape
    active = ~inactive
    h = np.where(active[:, :, None] & active[:, None, :], hessian, 0.0)
    h = 0.5 * (h + np.swapaxes(h, 1, 2))
    d = np.sqrt(np.maximum(np.diagonal(h, axis1=1, axis2=2), 0.0))
    ok_d = d > 0
    inv_d = np.where(ok_d, 1.0 / np.where(ok_d, d, 1.0), 0.0)
    hn = h * inv_d[:, :, None] * inv_d[:, None, :]
    unused = ~(ok_d & active)
    padded = hn + np.eye(p) * (unused[:, :, None] + 1e-13)
    cov_n = np.zeros((m, p, p))
    rank_ok = np.zeros(m, dtype=bool)
    try:
        lower = np.linalg.cholesky(padded)
        pivots = np.diagonal(lower, axis1=1, axis2=2) ** 2
        good = (np.where(unused, 1.0, pivots).min(axis=1) > 1e-8) & (ok_d | inactive).all(1)
    except np.linalg.LinAlgError:
        good = np.zeros(m, dtype=bool)
    if good.any():
        cov_n[good] = np.where(unused[good, :, None] | unused[good, None, :], 0.0, np.linalg.inv(padded[good]))
        rank_ok[good] = True
    bad = np.flatnonzero(~good)
    if bad.size:
        vals, vecs = np.linalg.eigh(hn[bad])
        top = np.maximum(vals[:, -1:], 1e-300)
        keep = vals > _RANK_RTOL * top
        inv_vals = np.where(keep, 1.0 / np.where(keep, vals, 1.0), 0.0)
        cov_n[bad] = (vecs * inv_vals[:, None, :]) @ np.swapaxes(vecs, 1, 2)
        rank_ok[bad] = (keep.sum(1) >= active[bad].sum(1)) & (ok_d[bad] | inactive[bad]).all(1)
    return cov_n * inv_d[:, :, None] * inv_d[:, None, :] * factor[:, None, None], rank_ok


def _joint_degeneracy(cov: np.ndarray, scale: np.ndarray, order: np.ndarray) -> list[str]:
    """Why each fitted model's joints are not determined ("" if they are): a scale within three
    standard deviations of zero, or an axis direction uncertain by more than 0.2 rad."""
    m, k = scale.shape
    base = HOME_SLOTS + JOINT_SLOTS * np.arange(k)
    diag = np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0)
    sd_scale = np.sqrt(diag[:, base + 4])
    sd_axis = np.sqrt(diag[:, base + 2] + diag[:, base + 3])
    still = np.abs(scale) <= 3.0 * sd_scale
    loose = sd_axis > 0.2
    out = [""] * m
    for i in np.flatnonzero((still | loose).any(1)):
        j = int(np.flatnonzero(still[i] | loose[i])[0])
        c = int(order[i, j])
        if still[i, j]:
            out[i] = (f"action column {c} does not move the pair measurably "
                      f"(scale {scale[i, j]:.3g} +- {sd_scale[i, j]:.2g})")
        else:
            out[i] = f"the axis of action column {c} is undetermined (+- {math.degrees(sd_axis[i, j]):.0f} deg)"
    return out
