"""Prediction, predictive uncertainty, held-out errors, BIC and the joint-kind decision."""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from pipeline.learn.gp import single_blas_thread
from pipeline.learn.kinematic.forward import _forward, _forward_direct, _forward_prepared, _jacobian, _prepare
from pipeline.learn.kinematic.kinds import HOME_SLOTS, JointKind, KinematicInputError
from pipeline.learn.kinematic.results import KinematicFit, KinematicHeldOutErrors, _model_indices, select
from pipeline.learn.kinematic.so3 import _homogeneous
from pipeline.learn.kinematic.validation import _masked_median, _objective, _robust_sigma, _state_of
from pipeline.transforms import (
    geodesic_angle,
    project_to_rotation,
    vector_from_transform,
)


def _chain_inputs(fit: KinematicFit, X_new: Any, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chain displacements ``(m', q, k)`` and revolute flags ``(m', k)`` at commands ``X_new``."""
    k = fit.n_actions
    try:
        x = np.asarray(X_new, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise KinematicInputError(f"X_new must be a numeric array ({exc})") from None
    if x.ndim == 1 and k <= 1:
        x = x.reshape(-1, k)
    if x.ndim == 2 and x.shape[1] == k:
        x = np.broadcast_to(x, (idx.size, *x.shape))
    elif not (x.ndim == 3 and x.shape[0] == idx.size and x.shape[2] == k):
        raise KinematicInputError(f"X_new must be (q, {k}) commands (or ({idx.size}, q, {k})); got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise KinematicInputError("X_new has non-finite entries")
    order = fit.order[idx]
    theta = np.take_along_axis(x - fit.reference[idx][:, None, :], order[:, None, :], axis=2)
    revolute = np.array([kd is JointKind.REVOLUTE for kd in fit.kinds], dtype=bool)[order] if k else \
        np.zeros((idx.size, 0), dtype=bool)
    return theta, revolute


def predict(fit: KinematicFit, X_new: Any, *, models: int | Sequence[int] | np.ndarray | None = None) -> np.ndarray:
    """Predicted ``a_from_b`` ``(m', q, 4, 4)`` at commands ``X_new (q, k)`` (or ``(m', q, k)``).

    ``models``: indices of the models to predict with (default all; an int gives ``m' = 1``). A
    model that is not usable predicts its rigid mean."""
    idx = _model_indices(fit, models)
    theta, revolute = _chain_inputs(fit, X_new, idx)
    with single_blas_thread():
        pose = _forward(_state_of(fit).take(idx), revolute, theta).pose
    out = np.zeros((*pose.shape[:2], 4, 4))
    out[..., :3, :] = pose
    out[..., 3, 3] = 1.0
    tonly = fit.position_only[idx]
    if tonly.any():
        out[tonly, :, :3, :3] = np.eye(3)
    return out


def translation_variance(fit: KinematicFit, X_new: Any, *, models: int | Sequence[int] | np.ndarray | None = None,
                         include_noise: bool = False) -> np.ndarray:
    """Predictive variance ``(m', q)`` (m^2 per axis) of ``b``'s origin in frame ``a`` at
    ``X_new``, by the delta method from the parameter covariance: ``trace(J C J^T) / 3``; with
    ``include_noise`` plus the robust residual variance ``residual_sigma_t^2`` (a new observation)."""
    idx = _model_indices(fit, models)
    theta, revolute = _chain_inputs(fit, X_new, idx)
    with single_blas_thread():
        fwd = _forward(_state_of(fit).take(idx), revolute, theta)
        jac_t = _jacobian(fwd, revolute, theta)[..., 0:3, :]  # (m', q, 3, P)
        cov = fit.covariance[idx]
        var = np.einsum("mqip,mpr,mqir->mq", jac_t, cov, jac_t) / 3.0
    if include_noise:
        var = var + np.nan_to_num(fit.residual_sigma_t[idx])[:, None] ** 2
    return np.maximum(var, 0.0)


class SingleModel:
    """Model ``index`` of a fit at one command at a time, as `predict` and `translation_variance` give
    it, with the part that does not depend on the command computed once (for a monitor that asks a
    model every step: a fraction of the cost of the general calls, the same numbers)."""

    def __init__(self, fit: KinematicFit, index: int = 0) -> None:
        self.fit = fit
        idx = _model_indices(fit, index)
        self._state = _state_of(fit).take(idx)
        k = fit.n_actions
        order = fit.order[idx]
        self._order = order[0]
        self._reference = fit.reference[idx][0]
        self._revolute = np.array([kd is JointKind.REVOLUTE for kd in fit.kinds], dtype=bool)[order] if k else \
            np.zeros((1, 0), dtype=bool)
        self._prepared = _prepare(self._state, self._revolute)
        self._covariance = fit.covariance[idx]
        self._position_only = bool(fit.position_only[idx][0])
        self._k = k
        self._last: tuple[bytes, Any, np.ndarray] | None = None  # the last command's forward pass

    def _forward(self, x: np.ndarray):  # type: ignore[no-untyped-def]
        command = np.asarray(x, dtype=np.float64).reshape(self._k)
        key = command.tobytes()
        if self._last is not None and self._last[0] == key:
            return self._last[1], self._last[2]
        if not np.all(np.isfinite(command)):
            raise KinematicInputError("X_new has non-finite entries")
        theta = (command[self._order] - self._reference[self._order]).reshape(1, 1, self._k)
        fwd = _forward_direct(self._state, self._revolute, theta) if self._prepared is None else \
            _forward_prepared(self._prepared, self._revolute, theta)
        self._last = (key, fwd, theta)
        return fwd, theta

    def predict(self, x: np.ndarray) -> np.ndarray:
        """``a_from_b (4, 4)`` at the model's commands ``x (k,)``."""
        pose = self._forward(x)[0].pose[0, 0]
        out = np.zeros((4, 4))
        out[:3, :] = pose
        out[3, 3] = 1.0
        if self._position_only:
            out[:3, :3] = np.eye(3)
        return out

    def translation_variance(self, x: np.ndarray) -> float:
        """`translation_variance` at the model's commands ``x (k,)``."""
        fwd, theta = self._forward(x)
        jac_t = _jacobian(fwd, self._revolute, theta)[..., 0:3, :]
        var = np.einsum("mqip,mpr,mqir->mq", jac_t, self._covariance, jac_t) / 3.0
        return max(float(var[0, 0]), 0.0)


def heldout_errors(fit: KinematicFit, X_test: Any, Z_test: Any, *, mask: Any = None,
                   models: int | Sequence[int] | np.ndarray | None = None) -> KinematicHeldOutErrors:
    """Errors of the models at test commands ``X_test (q, k)`` against observed ``Z_test (m', q, 4, 4)``.

    ``mask (m', q)``: test samples at which each model's parts were both seen (default all).
    Means as `pipeline.gp.HeldOutErrors` (translation norm, geodesic rotation, Eq. 6 of the
    12-vectors), plus the medians over each model's samples (NaN without samples)."""
    idx = _model_indices(fit, models)
    pred = predict(fit, X_test, models=idx)
    try:
        obs = np.asarray(Z_test, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise KinematicInputError(f"Z_test must be a numeric array ({exc})") from None
    if obs.shape != pred.shape:
        raise KinematicInputError(f"Z_test must be {pred.shape} (models, test steps, 4, 4); got shape {obs.shape}")
    mk = np.ones(pred.shape[:2], dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if mk.shape != pred.shape[:2]:
        raise KinematicInputError(f"mask must be {pred.shape[:2]}; got shape {mk.shape}")
    if not np.isfinite(obs[mk]).all():
        raise KinematicInputError("Z_test has non-finite entries on masked-in samples; mask those samples out")
    obs = np.where(mk[..., None, None], obs, pred)
    trans = np.linalg.norm(pred[..., :3, 3] - obs[..., :3, 3], axis=-1)
    rot = geodesic_angle(pred[..., :3, :3], obs[..., :3, :3])
    eq6 = np.linalg.norm(vector_from_transform(pred) - vector_from_transform(obs), axis=-1) / 12.0
    count = mk.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        def mean(v: np.ndarray) -> np.ndarray:
            return np.where(count > 0, np.where(mk, v, 0.0).sum(1) / np.maximum(count, 1), np.nan)

        def median(v: np.ndarray) -> np.ndarray:
            return _masked_median(v, mk)

        return KinematicHeldOutErrors(translation=mean(trans), rotation=mean(rot), eq6=mean(eq6), n_samples=count,
                                      median_translation=median(trans), median_rotation=median(rot))


def bic(fit: KinematicFit) -> np.ndarray:
    """``(m,)`` Bayesian information criterion ``n_params log(6 n_rows) - 2 log_likelihood`` (lower
    is better; a model that is not usable counts the rigid model's 6 parameters)."""
    count = np.where(fit.usable, fit.n_params, HOME_SLOTS)
    return count * np.log(np.maximum(6 * fit.n_rows, 1)) - 2.0 * fit.log_likelihood


def reanchor(fit: KinematicFit, X: Any, Z: Any, *, side: str, index: int = 0, iterations: int = 4) -> KinematicFit:
    """Model ``index`` of ``fit`` moved rigidly at one end to explain new rows: ``side="a"`` gives
    ``C · model(q)`` (frame ``a`` moved, e.g. a bumped camera), ``side="b"`` gives ``model(q) · C``.

    The joints' geometry is kept; only the six parameters of ``C`` are fitted, so one row already
    determines it (the full model needs ``ceil(n_params / 6) + 1``). ``C`` minimises the fit's
    whitened residuals (translations over ``sigma_t``, rotation angles over ``sigma_r``, chordal
    for small angles) in closed form: for ``side="a"`` a weighted absolute orientation (the SVD of
    ``sum (t_p - mean)(t_o - mean)^T / sigma_t^2 + sum R_p R_o^T / (2 sigma_r^2)``), for ``side="b"``
    the mean of ``R_p^T (t_o - t_p)`` and the chordal mean of ``R_p^T R_o``; reweighted
    ``iterations`` times by the fit's robust loss. ``X (n, k)``, ``Z (n, 4, 4)`` observed
    ``a_from_b``. Returns a one-model fit (its covariance, costs and counts are those of the model
    it came from, its residual sigmas those on the new rows)."""
    if side not in ("a", "b"):
        raise KinematicInputError(f"side must be 'a' or 'b'; got {side!r}")
    obs = np.asarray(Z, dtype=np.float64)
    if obs.ndim != 3 or obs.shape[1:] != (4, 4) or obs.shape[0] < 1 or not np.all(np.isfinite(obs)):
        raise KinematicInputError(f"Z must be (n >= 1, 4, 4) finite transforms a_from_b; got shape {obs.shape}")
    one = _model_indices(fit, index)
    if fit.position_only[one].any():
        raise KinematicInputError("a model of positions only has no frame to re-anchor")
    pred = predict(fit, X, models=one)[0]
    if pred.shape[0] != obs.shape[0]:
        raise KinematicInputError(f"X has {pred.shape[0]} rows and Z {obs.shape[0]}")
    obj = _objective(fit.sigma_t, fit.sigma_r, fit.loss, fit.f_scale)
    w = np.ones(obs.shape[0])
    c = np.eye(4)
    for _ in range(max(1, iterations)):
        wn = w / w.sum()
        if side == "a":
            t_p, t_o = pred[:, :3, 3], obs[:, :3, 3]
            mp, mo = wn @ t_p, wn @ t_o
            m = np.einsum("n,ni,nj->ij", w, t_p - mp, t_o - mo) / obj.sigma_t**2
            m += np.einsum("n,nij,nkj->ik", w, pred[:, :3, :3], obs[:, :3, :3]) / (2.0 * obj.sigma_r**2)
            u, _, vt = np.linalg.svd(m)
            rot = vt.T @ np.diag([1.0, 1.0, np.linalg.det(vt.T @ u.T)]) @ u.T
            c = _homogeneous(rot, mo - rot @ mp)
            moved = c @ pred
        else:
            rel = np.swapaxes(pred[:, :3, :3], 1, 2)
            t_c = wn @ np.einsum("nij,nj->ni", rel, obs[:, :3, 3] - pred[:, :3, 3])
            c = _homogeneous(project_to_rotation(np.einsum("n,nij->ij", wn, rel @ obs[:, :3, :3])), t_c)
            moved = pred @ c
        dist = np.linalg.norm(moved[:, :3, 3] - obs[:, :3, 3], axis=1)
        angle = geodesic_angle(moved[:, :3, :3], obs[:, :3, :3])
        _, w = obj.rho((dist / obj.sigma_t) ** 2 + (angle / obj.sigma_r) ** 2)
        w = np.maximum(w, 1e-12)
    home, frames = fit.home[one].copy(), fit.joint_frames[one].copy()
    if side == "a":
        home, frames = c @ home, c @ frames
    else:
        home = home @ c
    used = np.ones((1, obs.shape[0]), dtype=bool)
    return dataclasses.replace(
        select(fit, one), home=home, joint_frames=frames,
        residual_sigma_t=_robust_sigma(dist[None], used), residual_sigma_r=_robust_sigma(angle[None], used))


def explains(fit: KinematicFit, within: float) -> np.ndarray:
    """``(m,)``: usable models whose robust residual sigmas are below ``within`` times the given ones."""
    with np.errstate(invalid="ignore"):
        return fit.usable & (fit.residual_sigma_t < within * fit.sigma_t) & (fit.residual_sigma_r < within * fit.sigma_r)


def decide_joint_kind(revolute: KinematicFit, prismatic: KinematicFit, *, within: float = 3.0,
                      pairs: Any = None) -> JointKind:
    """The kind of one action's joint for every pair, from its single-action fits of the same
    models as revolute and as prismatic: revolute iff its summed `bic` is the lower one over the
    pairs that one of the kinds explains to within the noise (robust residual sigmas below
    ``within`` times the given ones: pairs moved by this joint alone). Pairs moved by other joints
    too say little about the kind (both fit badly). Without such a pair the joint is revolute: most
    joints are, and a joint always seen together with others (a positioner's first axis behind a
    full turn of its second) fits a single revolute and a single prismatic model equally badly, so
    their costs do not decide (a prismatic joint shows itself on a pair that it moves alone).
    ``pairs``: optional ``(m,)`` bool, the pairs that may decide (`fit_subsets` passes those that a
    first-order test says this joint moves and no other does: at a high noise a pair moved by two
    joints can fall within three sigmas of the wrong single kind, and swing the sum)."""
    if revolute.kinds != (JointKind.REVOLUTE,) or prismatic.kinds != (JointKind.PRISMATIC,):
        raise KinematicInputError("decide_joint_kind needs a single-revolute and a single-prismatic fit")
    if revolute.n_models != prismatic.n_models:
        raise KinematicInputError(f"the fits hold {revolute.n_models} and {prismatic.n_models} models; "
                                  "fit the same pairs with both kinds")

    alone = explains(revolute, within) | explains(prismatic, within)
    if pairs is not None:
        alone = alone & np.broadcast_to(np.asarray(pairs, dtype=bool), alone.shape)
    if not alone.any():
        return JointKind.REVOLUTE
    diff = float(np.sum((bic(revolute) - bic(prismatic))[alone]))
    return JointKind.REVOLUTE if diff <= 0.0 else JointKind.PRISMATIC
