"""A kinematic mean with a Gaussian-process correction of its residual."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.learn.gp import BatchFit, GPGrid, fit_batch, predict_mean
from pipeline.learn.kinematic.kinds import KinematicInputError
from pipeline.learn.kinematic.predict import predict
from pipeline.learn.kinematic.results import KinematicFit, _model_indices
from pipeline.transforms import (
    invert,
    transform_from_vector,
    vector_from_transform,
)


@dataclass(frozen=True)
class CorrectedFit:
    """Kinematic models with a Gaussian process on their residual transform.

    ``a_from_b(q) = kinematic(q) · C(q)``, ``C`` the GP mean of the correction ``kinematic(q_i)^-1
    Z_i`` (a transform in frame b; its 12-vector as in `pipeline.gp`). Near the training data the
    correction adds what the joints do not explain (encoder and gear errors, elasticity, a
    detector's pose bias); away from it the GP reverts to its training mean, about the identity,
    so the prediction extrapolates like the kinematic model."""

    kinematic: KinematicFit
    correction: BatchFit

    @property
    def n_models(self) -> int:
        return self.kinematic.n_models


def fit_correction(fit: KinematicFit, X: Any, Z: Any, *, mask: Any = None, grid: GPGrid | None = None
                   ) -> CorrectedFit:
    """The GP correction of ``fit`` from its training data: ``X (n, k)`` commands (shared by the
    models), ``Z (m, n, 4, 4)`` observed ``a_from_b``, ``mask (m, n)`` (`pipeline.gp.fit_batch`
    with ``grid``; a grid whose noise ratios reach 1e-8 lets a dense, precise data set be
    interpolated)."""
    x = np.asarray(X, dtype=np.float64)
    if x.ndim == 1 and fit.n_actions == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[1] != fit.n_actions:
        raise KinematicInputError(f"X must be (n, {fit.n_actions}) commands shared by the models; got shape {x.shape}")
    z = np.asarray(Z, dtype=np.float64)
    if z.shape != (fit.n_models, x.shape[0], 4, 4):
        raise KinematicInputError(f"Z must be ({fit.n_models}, {x.shape[0]}, 4, 4); got shape {z.shape}")
    mk = np.ones(z.shape[:2], dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if mk.shape != z.shape[:2]:
        raise KinematicInputError(f"mask must be {z.shape[:2]}; got shape {mk.shape}")
    observed = np.where(mk[..., None, None], z, np.eye(4))
    correction = invert(predict(fit, x)) @ observed
    try:
        gp_fit = fit_batch(x, vector_from_transform(correction), mask=mk, grid=grid)
    except ValueError as exc:
        raise KinematicInputError(f"cannot fit the correction: {exc}") from None
    return CorrectedFit(kinematic=fit, correction=gp_fit)


def predict_corrected(model: CorrectedFit, X_new: Any, *, models: int | Sequence[int] | np.ndarray | None = None
                      ) -> np.ndarray:
    """``(m', q, 4, 4)`` ``kinematic(X_new) · C(X_new)`` at commands ``X_new (q, k)``."""
    idx = _model_indices(model.kinematic, models)
    x = np.asarray(X_new, dtype=np.float64)
    if x.ndim == 1 and model.kinematic.n_actions <= 1:
        x = x.reshape(-1, model.kinematic.n_actions)
    base = predict(model.kinematic, x, models=idx)
    correction = transform_from_vector(predict_mean(model.correction, x, models=idx))
    return base @ correction
