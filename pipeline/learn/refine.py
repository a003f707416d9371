"""Whole-tree refinement: every parametric edge of a body-schema tree fitted against every observation.

A pairwise local model learns ``a_from_b`` from ``Y_a^-1 Y_b``, the difference of two noisy poses,
so it carries the noise of both parts, and each edge of a tree is learned on its own. Refinement
takes the tree (edges in breadth-first order from the root, part 0 = the camera) and adjusts the
parameters of all parametric edges jointly so that each observed pose ``cam_from_part`` is
predicted from the root along the tree: an edge is then learned from the absolute observations of
its child and of everything below it. Edges that stay Gaussian processes enter as fixed predictors.

Residuals, loss and parameter slots are those of `pipeline.learn.kinematic`: per observation the
translation difference (m, camera frame) and ``log(R_pred R_obs^T)`` (rad), whitened by the part's
``sigma_t``/``sigma_r``, through a robust loss per observation. The normal equations are dense
(about a hundred parameters) and assembled from each edge's analytic Jacobian: the derivative of
an observed part's pose with respect to an edge is the edge's own geometric Jacobian, taken about
the part's position in the edge model's frame ``a`` and rotated into the camera frame (negated
for an edge used inverted). Levenberg-Marquardt with IRLS, as in the batched fit.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.learn.gp import single_blas_thread
from pipeline.learn.kinematic import (
    HOME_SLOTS,
    JOINT_SLOTS,
    JointKind,
    KinematicFit,
    KinematicInputError,
    RobustLoss,
    _forward,
    _homogeneous,
    _inactive_slots,
    _jacobian,
    _log_relative,
    _Objective,
    _objective,
    _retract,
    _State,
    _state_of,
    select,
)
from pipeline.transforms import geodesic_angle, invert

Predictor = Callable[[np.ndarray], np.ndarray]
"""A fixed edge model: commands ``(q, k)`` of its actions to ``parent_from_child`` ``(q, 4, 4)``."""


#: a revolute joint's scale within this many standard errors of 1 is taken as 1 (unit scales by default)
UNIT_SCALE_SIGMAS = 3.0

@dataclass(frozen=True)
class ParametricEdge:
    """An edge modelled by model ``index`` of a `KinematicFit`; ``inverted``: the fit predicts
    ``child_from_parent`` (it was fitted with the child as part ``a``) and the tree uses its inverse."""

    fit: KinematicFit
    index: int = 0
    inverted: bool = False


@dataclass(frozen=True)
class FixedEdge:
    """An edge that is not refined (e.g. a Gaussian process): ``predict`` maps commands ``(q, k)``
    of the edge's actions to ``parent_from_child`` ``(q, 4, 4)``."""

    predict: Predictor


@dataclass(frozen=True)
class TreeEdge:
    """``parent -> child`` (part indices, part 0 the camera) driven by ``actions``, columns of the
    actions array in the order of the model's action columns."""

    parent: int
    child: int
    actions: tuple[int, ...]
    model: ParametricEdge | FixedEdge


@dataclass(frozen=True)
class TreeErrors:
    """Prediction errors of every part's ``cam_from_part`` against its observations.

    Per part ``(P,)`` (NaN for the camera and for parts never seen) and over all observations:
    translation norm (m) and geodesic rotation (rad), median and mean."""

    translation_median: np.ndarray
    translation_mean: np.ndarray
    rotation_median: np.ndarray
    rotation_mean: np.ndarray
    n_observations: np.ndarray
    overall_translation_median: float
    overall_translation_mean: float
    overall_rotation_median: float
    overall_rotation_mean: float


@dataclass(frozen=True)
class RefineReport:
    before: TreeErrors
    after: TreeErrors
    cost_before: float
    """Robust cost (whitened units) of the tree before and after refinement."""
    cost_after: float
    iterations: int
    converged: bool
    n_parameters: int
    """Refined parameters: the active tangent slots of all parametric edges."""


@dataclass(frozen=True)
class RefineResult:
    edges: tuple[TreeEdge, ...]
    """The tree with every parametric edge replaced by its refined model (a single-model fit,
    ``index`` 0, with the covariance of its block of the joint problem; its residual statistics
    are those of the pairwise fit)."""
    report: RefineReport


@dataclass
class _EdgeModel:
    """A parametric edge's working state: one model, its chain inputs, its slots in the problem."""

    state: _State
    revolute: np.ndarray  # (1, k)
    theta: np.ndarray  # (1, n, k) chain displacements at the training commands
    active: np.ndarray  # (6 + 5k,) bool: slots that are parameters
    offset: int  # first index of its active slots in the problem's parameter vector
    inverted: bool


def refine_tree(edges: Sequence[TreeEdge], actions: Any, cam_from_part: Any, *, seen: Any, sigma_t: Any,
                sigma_r: Any, weights: Any = None, loss: RobustLoss | str = RobustLoss.SOFT_L1,
                f_scale: float = 2.0, max_iterations: int = 50, tolerance: float = 1e-6) -> RefineResult:
    """Refine all parametric edges of a tree jointly against every observation of every part.

    ``edges``: breadth-first from the root (part 0, the camera, whose pose is the identity): each
    parent is the root or the child of an earlier edge. ``actions (n, J)``: commands at the steps.
    ``cam_from_part (P, n, 4, 4)`` observed poses with ``seen (P, n)`` (entries off ``seen`` are
    ignored and may be NaN). ``sigma_t`` (m) and ``sigma_r`` (rad): per-axis noise of one
    observation, a number or one per part ``(P,)``. ``weights (P, n)``: optional per-observation
    weights. Parts that no edge reaches are ignored. ``tolerance``: relative cost decrease at which
    the iteration stops.
    """
    obj = _objective(1.0, 1.0, loss, f_scale)
    poses, seen_arr, act, w = _validate(actions, cam_from_part, seen, weights)
    n_parts, n = seen_arr.shape
    sig_t = _per_part(sigma_t, n_parts, "sigma_t")
    sig_r = _per_part(sigma_r, n_parts, "sigma_r")
    order = _check_tree(edges, n_parts, act.shape[1])
    models: dict[int, _EdgeModel] = {}
    fixed: dict[int, np.ndarray] = {}
    n_params = 0
    for e, edge in enumerate(edges):
        x = act[:, list(edge.actions)]
        if isinstance(edge.model, FixedEdge):
            fixed[e] = _fixed_prediction(edge, x, n)
            continue
        models[e] = _edge_model(edge, x, n_params)
        n_params += int(models[e].active.sum())
    below = _subtrees(edges, order)
    observed = [p for p in range(1, n_parts) if p in {edge.child for edge in edges} and seen_arr[p].any()]
    data = _Observations(poses, seen_arr & (w > 0), w, sig_t, sig_r, observed)

    with single_blas_thread():
        before_pred = _predict_tree(edges, models, fixed, n_parts, n)
        before = _tree_errors(before_pred, data)
        cost, hess, grad = _normal_equations(edges, models, fixed, below, data, obj, n_params, n)
        cost_before = cost
        damping = 1e-3
        iterations = 0
        converged = n_params == 0
        eye = np.eye(n_params)
        while not converged and iterations < max_iterations:
            iterations += 1
            diag = np.maximum(np.diagonal(hess), 1e-12 * max(float(np.max(np.diagonal(hess))), 1e-300))
            try:
                step = np.linalg.solve(hess + damping * diag * eye, -grad)
            except np.linalg.LinAlgError:
                step = np.linalg.lstsq(hess + damping * diag * eye, -grad, rcond=None)[0]
            trial = {e: dataclasses.replace(mdl, state=_retract(mdl.state, _slots(step, mdl))) for e, mdl in
                     models.items()}
            trial_cost = _cost(_predict_tree(edges, trial, fixed, n_parts, n), data, obj)
            if np.isfinite(trial_cost) and trial_cost <= cost:
                decrease = cost - trial_cost
                models = trial
                cost, hess, grad = _normal_equations(edges, models, fixed, below, data, obj, n_params, n)
                damping = max(damping / 3.0, 1e-9)
                converged = decrease <= tolerance * (1.0 + cost)
            else:
                damping *= 4.0
                converged = damping > 1e10
        after = _tree_errors(_predict_tree(edges, models, fixed, n_parts, n), data)
        covariance = _parameter_covariance(hess, cost, data, n_params)
    refined = []
    for e, edge in enumerate(edges):
        if e not in models:
            refined.append(edge)
            continue
        assert isinstance(edge.model, ParametricEdge)
        mdl = models[e]
        refined.append(dataclasses.replace(edge, model=ParametricEdge(_refined_fit(edge.model, mdl, covariance), 0,
                                                                       mdl.inverted)))
    report = RefineReport(before=before, after=after, cost_before=float(cost_before), cost_after=float(cost),
                          iterations=iterations, converged=bool(converged), n_parameters=n_params)
    return RefineResult(edges=tuple(refined), report=report)


def predict_tree(edges: Sequence[TreeEdge], actions: Any, n_parts: int) -> np.ndarray:
    """``cam_from_part (P, q, 4, 4)`` of every part the tree reaches at commands ``actions (q, J)``
    (NaN for parts it does not reach; identity for the camera)."""
    act = np.asarray(actions, dtype=np.float64)
    if act.ndim != 2:
        raise KinematicInputError(f"actions must be (q, J) commands; got shape {act.shape}")
    _check_tree(edges, n_parts, act.shape[1])
    q = act.shape[0]
    models, fixed = {}, {}
    for e, edge in enumerate(edges):
        x = act[:, list(edge.actions)]
        if isinstance(edge.model, FixedEdge):
            fixed[e] = _fixed_prediction(edge, x, q)
        else:
            models[e] = _edge_model(edge, x, 0)
    with single_blas_thread():
        return _predict_tree(edges, models, fixed, n_parts, q)


# ---------------------------------------------------------------------------------------------
# the problem


@dataclass(frozen=True)
class _Observations:
    poses: np.ndarray  # (P, n, 4, 4), identity where unseen
    seen: np.ndarray  # (P, n) bool (and positive weight)
    weight: np.ndarray  # (P, n)
    sigma_t: np.ndarray  # (P,)
    sigma_r: np.ndarray  # (P,)
    parts: list[int]  # observed parts the tree reaches


def _edge_model(edge: TreeEdge, x: np.ndarray, offset: int) -> _EdgeModel:
    model = edge.model
    assert isinstance(model, ParametricEdge)
    fit = model.fit
    if len(edge.actions) != fit.n_actions:
        raise KinematicInputError(f"edge {edge.parent} -> {edge.child} has {len(edge.actions)} actions, its model "
                                  f"{fit.n_actions}")
    if not 0 <= model.index < fit.n_models:
        raise KinematicInputError(f"edge {edge.parent} -> {edge.child}: model index {model.index} is not one of the "
                                  f"fit's {fit.n_models} models")
    one = select(fit, model.index)
    order = one.order
    revolute = np.array([fit.kinds[int(c)] is JointKind.REVOLUTE for c in order[0]], dtype=bool)[None]
    theta = np.take_along_axis(x[None] - one.reference[:, None, :], order[:, None, :], axis=2)
    active = ~_inactive_slots(revolute)[0]
    # unit scales by default: a revolute scale within `UNIT_SCALE_SIGMAS` standard errors of 1 (a
    # command in radians, as chains from scratch are fitted) is set to 1 and stays there; refining it
    # would trade the URDF's exactness for noise. A scale the data put clearly elsewhere stays free.
    state = _state_of(one)
    scale = one.scales[0]
    slot = HOME_SLOTS + JOINT_SLOTS * np.arange(scale.size) + 4
    sd = np.sqrt(np.maximum(np.diagonal(one.covariance[0])[slot], 0.0))
    unit = revolute[0] & (np.abs(np.abs(scale) - 1.0) <= np.maximum(UNIT_SCALE_SIGMAS * sd, 1e-12))
    state.scale[0, unit] = np.sign(scale[unit])
    active[slot[unit]] = False
    if not one.usable[0]:
        active[HOME_SLOTS:] = False  # it predicts its rigid mean: only the home transform is refined
    return _EdgeModel(state, revolute, theta, active, offset, model.inverted)


def _fixed_prediction(edge: TreeEdge, x: np.ndarray, n: int) -> np.ndarray:
    assert isinstance(edge.model, FixedEdge)
    out = np.asarray(edge.model.predict(x), dtype=np.float64)
    if out.shape != (n, 4, 4) or not np.all(np.isfinite(out)):
        raise KinematicInputError(f"the fixed model of edge {edge.parent} -> {edge.child} returned shape {out.shape}"
                                  f" (or non-finite values); expected ({n}, 4, 4) finite transforms")
    return out


def _slots(step: np.ndarray, mdl: _EdgeModel) -> np.ndarray:
    """The edge's tangent step ``(1, 6 + 5k)`` from the problem's parameter step."""
    out = np.zeros(mdl.active.size)
    out[mdl.active] = step[mdl.offset:mdl.offset + int(mdl.active.sum())]
    return out[None]


def _edge_transform(mdl: _EdgeModel) -> tuple[np.ndarray, Any]:
    """``parent_from_child (n, 4, 4)`` of a parametric edge and its forward pass."""
    fwd = _forward(mdl.state, mdl.revolute, mdl.theta)
    z = _homogeneous(fwd.pose[0, :, :, :3], fwd.pose[0, :, :, 3])
    return (invert(z) if mdl.inverted else z), fwd


def _predict_tree(edges: Sequence[TreeEdge], models: dict[int, _EdgeModel], fixed: dict[int, np.ndarray],
                  n_parts: int, n: int) -> np.ndarray:
    out = np.full((n_parts, n, 4, 4), np.nan)
    out[0] = np.eye(4)
    for e, edge in enumerate(edges):
        step = fixed[e] if e in fixed else _edge_transform(models[e])[0]
        out[edge.child] = out[edge.parent] @ step
    return out


def _residuals(pred: np.ndarray, data: _Observations, p: int) -> tuple[np.ndarray, np.ndarray]:
    """Whitened residuals ``(n, 6)`` of part ``p`` and their squared norms ``(n,)`` (0 where unseen)."""
    dt = (pred[p, :, :3, 3] - data.poses[p, :, :3, 3]) / data.sigma_t[p]
    dr, _ = _log_relative(pred[p, :, :3, :3], data.poses[p, :, :3, :3])
    res = np.concatenate([dt, dr / data.sigma_r[p]], axis=1)
    res[~data.seen[p]] = 0.0
    return res, (res**2).sum(1)


def _cost(pred: np.ndarray, data: _Observations, obj: _Objective) -> float:
    total = 0.0
    for p in data.parts:
        _, z2 = _residuals(pred, data, p)
        rows, _ = obj.rho(z2)
        total += float((data.weight[p] * data.seen[p] * rows).sum())
    return total


def _normal_equations(edges: Sequence[TreeEdge], models: dict[int, _EdgeModel], fixed: dict[int, np.ndarray],
                      below: dict[int, list[int]], data: _Observations, obj: _Objective, n_params: int, n: int
                      ) -> tuple[float, np.ndarray, np.ndarray]:
    """Robust cost, IRLS normal matrix ``(N, N)`` and gradient ``(N,)`` of the whole tree."""
    n_parts = data.poses.shape[0]
    pred = np.full((n_parts, n, 4, 4), np.nan)
    pred[0] = np.eye(4)
    forward: dict[int, Any] = {}
    for e, edge in enumerate(edges):
        if e in fixed:
            step = fixed[e]
        else:
            step, forward[e] = _edge_transform(models[e])
        pred[edge.child] = pred[edge.parent] @ step
    hess = np.zeros((n_params, n_params))
    grad = np.zeros(n_params)
    cost = 0.0
    for p in data.parts:
        res, z2 = _residuals(pred, data, p)
        rows, drho = obj.rho(z2)
        use = data.seen[p]
        cost += float((data.weight[p] * use * rows).sum())
        w = data.weight[p] * use * drho
        jac = np.zeros((n, 6, n_params))
        t_part = pred[p, :, :3, 3]
        for e, mdl in models.items():
            edge = edges[e]
            if p not in below[edge.child]:
                continue
            # the model's frame a: the parent, or the child for an edge used inverted
            frame = pred[edge.child] if mdl.inverted else pred[edge.parent]
            rot = frame[:, :3, :3]
            point = np.einsum("nji,nj->ni", rot, t_part - frame[:, :3, 3])  # the part in frame a
            local = _jacobian(forward[e], mdl.revolute, mdl.theta, point[None])[0][..., mdl.active]
            block = np.concatenate([rot @ local[:, :3], rot @ local[:, 3:]], axis=1)
            jac[:, :, mdl.offset:mdl.offset + block.shape[-1]] = -block if mdl.inverted else block
        jac[:, :3] /= data.sigma_t[p]
        jac[:, 3:] /= data.sigma_r[p]
        root = np.sqrt(w)[:, None, None]
        jw = (jac * root).reshape(6 * n, n_params)
        hess += jw.T @ jw
        grad += jw.T @ (res * root[:, :, 0]).reshape(6 * n)
    return cost, hess, grad


def _parameter_covariance(hess: np.ndarray, cost: float, data: _Observations, n_params: int) -> np.ndarray:
    """Pseudo-inverse of the normal matrix times the variance factor ``2 cost / dof``."""
    if not n_params:
        return np.zeros((0, 0))
    n_obs = int(sum(data.seen[p].sum() for p in data.parts))
    factor = 2.0 * cost / max(6 * n_obs - n_params, 1)
    return np.linalg.pinv(0.5 * (hess + hess.T), rcond=1e-12, hermitian=True) * factor


def _refined_fit(edge: ParametricEdge, mdl: _EdgeModel, covariance: np.ndarray) -> KinematicFit:
    one = select(edge.fit, edge.index)
    k = one.n_actions
    full = np.zeros((HOME_SLOTS + JOINT_SLOTS * k,) * 2)
    idx = np.flatnonzero(mdl.active)
    block = covariance[mdl.offset:mdl.offset + idx.size, mdl.offset:mdl.offset + idx.size]
    full[np.ix_(idx, idx)] = block
    st = mdl.state
    return dataclasses.replace(one, home=_homogeneous(st.home_rot, st.home_trans),
                               joint_frames=_homogeneous(st.frame_rot, st.frame_origin), scales=st.scale.copy(),
                               covariance=full[None])


# ---------------------------------------------------------------------------------------------
# errors, validation


def _tree_errors(pred: np.ndarray, data: _Observations) -> TreeErrors:
    n_parts = pred.shape[0]
    stats = np.full((4, n_parts), np.nan)
    counts = np.zeros(n_parts, dtype=np.int64)
    all_t, all_r = [], []
    for p in data.parts:
        use = data.seen[p]
        if not use.any():
            continue
        dt = np.linalg.norm(pred[p, use, :3, 3] - data.poses[p, use, :3, 3], axis=1)
        dr = geodesic_angle(pred[p, use, :3, :3], data.poses[p, use, :3, :3])
        stats[:, p] = [np.median(dt), dt.mean(), np.median(dr), dr.mean()]
        counts[p] = int(use.sum())
        all_t.append(dt)
        all_r.append(dr)
    t = np.concatenate(all_t) if all_t else np.full(1, np.nan)
    r = np.concatenate(all_r) if all_r else np.full(1, np.nan)
    return TreeErrors(translation_median=stats[0], translation_mean=stats[1], rotation_median=stats[2],
                      rotation_mean=stats[3], n_observations=counts, overall_translation_median=float(np.median(t)),
                      overall_translation_mean=float(np.mean(t)), overall_rotation_median=float(np.median(r)),
                      overall_rotation_mean=float(np.mean(r)))


def _validate(actions: Any, cam_from_part: Any, seen: Any, weights: Any
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    try:
        act = np.asarray(actions, dtype=np.float64)
        poses = np.asarray(cam_from_part, dtype=np.float64)
        seen_arr = np.asarray(seen, dtype=bool)
    except (TypeError, ValueError) as exc:
        raise KinematicInputError(f"actions, cam_from_part and seen must be numeric arrays ({exc})") from None
    if poses.ndim != 4 or poses.shape[2:] != (4, 4):
        raise KinematicInputError(f"cam_from_part must be (P, n, 4, 4) poses; got shape {poses.shape}")
    n_parts, n = poses.shape[:2]
    if act.ndim != 2 or act.shape[0] != n:
        raise KinematicInputError(f"actions must be ({n}, J) commands for {n} steps; got shape {act.shape}")
    if not np.all(np.isfinite(act)):
        raise KinematicInputError("actions has non-finite entries; drop those steps")
    if seen_arr.shape != (n_parts, n):
        raise KinematicInputError(f"seen must be ({n_parts}, {n}); got shape {seen_arr.shape}")
    bad = seen_arr & ~np.isfinite(poses).all(axis=(2, 3))
    if bad.any():
        raise KinematicInputError(f"cam_from_part has non-finite entries where seen (part {int(np.nonzero(bad)[0][0])})"
                                  "; mark those observations unseen")
    poses = np.where(seen_arr[..., None, None], poses, np.eye(4))
    if weights is None:
        w = np.ones((n_parts, n))
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (n_parts, n) or not np.all(np.isfinite(w[seen_arr])) or np.any(w[seen_arr] < 0):
            raise KinematicInputError(f"weights must be ({n_parts}, {n}), finite and >= 0 where seen")
        w = np.where(seen_arr, w, 0.0)
    return poses, seen_arr, act, w


def _per_part(value: Any, n_parts: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n_parts, float(arr))
    if arr.shape != (n_parts,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise KinematicInputError(f"{name} must be a positive number or {n_parts} positive numbers (one per part); "
                                  f"got {value!r}")
    return arr


def _check_tree(edges: Sequence[TreeEdge], n_parts: int, n_actions: int) -> list[int]:
    """Validates the breadth-first tree; returns the parts in tree order (root first)."""
    reached = [0]
    for e, edge in enumerate(edges):
        where = f"edge {e} ({edge.parent} -> {edge.child})"
        if not (0 <= edge.child < n_parts and 0 <= edge.parent < n_parts):
            raise KinematicInputError(f"{where}: parts must be in 0..{n_parts - 1}")
        if edge.parent not in reached:
            raise KinematicInputError(f"{where}: its parent is not the root or the child of an earlier edge; "
                                      "give the edges in breadth-first order from part 0")
        if edge.child in reached:
            raise KinematicInputError(f"{where}: part {edge.child} already has a parent (a tree has one per part)")
        if any(not 0 <= a < n_actions for a in edge.actions) or len(set(edge.actions)) != len(edge.actions):
            raise KinematicInputError(f"{where}: actions {edge.actions} must be distinct columns in 0..{n_actions - 1}")
        if not isinstance(edge.model, (ParametricEdge, FixedEdge)):
            raise KinematicInputError(f"{where}: model must be a ParametricEdge or a FixedEdge")
        reached.append(edge.child)
    return reached


def _subtrees(edges: Sequence[TreeEdge], order: list[int]) -> dict[int, list[int]]:
    """Each part and the parts below it."""
    children: dict[int, list[int]] = {p: [] for p in order}
    for edge in edges:
        children[edge.parent].append(edge.child)
    out: dict[int, list[int]] = {}
    for p in reversed(order):
        out[p] = [p] + [q for c in children[p] for q in out[c]]
    return out


__all__ = ["FixedEdge", "ParametricEdge", "Predictor", "RefineReport", "RefineResult", "TreeEdge", "TreeErrors",
           "predict_tree", "refine_tree"]
