"""The fitted kinematic models (`KinematicFit`) and picking or joining some of them."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.learn.gp import HeldOutErrors
from pipeline.learn.kinematic.kinds import JointKind, KinematicInputError, RobustLoss


@dataclass(frozen=True)
class KinematicFit:
    """``m`` kinematic local models of one kind tuple (``k`` actions), fitted together.

    Arrays over chain positions (``order``, ``joint_frames``, ``scales``) run from part ``a``
    towards part ``b``; ``reference`` is per action column. Covariance slots are described in the
    module docstring. Costs are in whitened units (residuals divided by ``sigma_t``/``sigma_r``).
    """

    kinds: tuple[JointKind, ...]
    """Kind of the joint driven by each action column."""
    order: np.ndarray
    """``(m, k)`` int: the action column driving each chain position, from ``a`` to ``b``."""
    reference: np.ndarray
    """``(m, k)`` command of each action column at which the chain is at ``home``."""
    home: np.ndarray
    """``(m, 4, 4)`` ``a_from_b`` at the reference command."""
    joint_frames: np.ndarray
    """``(m, k, 4, 4)`` joint frames ``F_i`` at the reference command, in frame ``a`` (z = axis)."""
    scales: np.ndarray
    """``(m, k)`` joint scales (rad or m per unit of command); 0 for a model that is not usable."""
    covariance: np.ndarray
    """``(m, 6 + 5k, 6 + 5k)`` parameter covariance in the tangent slots (scaled by the residual
    variance factor; zero outside the home block for a model that is not usable)."""
    n_params: int
    """Parameters of the kind: 6 + 5 per revolute + 3 per prismatic joint."""
    usable: np.ndarray
    """``(m,)`` bool: the model is identifiable from its rows (else it predicts its rigid mean)."""
    reasons: tuple[str, ...]
    """Why each model is not usable ("" if it is)."""
    converged: np.ndarray
    """``(m,)`` bool: the optimiser met its tolerance (or could not decrease the cost further)."""
    iterations: np.ndarray
    """``(m,)`` int: Levenberg-Marquardt iterations."""
    n_rows: np.ndarray
    """``(m,)`` int: training samples used (mask and positive weight)."""
    cost: np.ndarray
    """``(m,)`` final robust cost ``1/2 sum_rows w 6 f^2 rho(z^2 / (6 f^2))`` (whitened units) of
    what the model predicts (its rigid mean if it is not usable)."""
    fitted_cost: np.ndarray
    """``(m,)`` robust cost of the kind's own fit, before a model that is not usable fell back to
    its rigid mean (NaN if it was never fitted): evidence that an action moves a pair at all."""
    chi2: np.ndarray
    """``(m,)`` ``sum_rows w z^2``: the unrobust whitened residual sum at the solution."""
    log_likelihood: np.ndarray
    """``(m,)`` ``-cost - n_rows (3 log(2 pi sigma_t^2) + 3 log(2 pi sigma_r^2)) / 2``: the Gaussian
    log-likelihood with the given sigmas for the linear loss, its robust analogue otherwise;
    comparable between kinds fitted on the same rows (`bic`)."""
    residual_sigma_t: np.ndarray
    """``(m,)`` robust per-axis translation residual sigma (m): the median residual distance / 1.5382."""
    residual_sigma_r: np.ndarray
    """``(m,)`` robust per-axis rotation residual sigma (rad): the median geodesic residual / 1.5382."""
    sigma_t: float
    """Given per-axis translation noise (m)."""
    sigma_r: float
    """Given per-axis rotation noise (rad)."""
    loss: RobustLoss
    f_scale: float
    translation_only: np.ndarray | None = None
    """``(m,)`` bool: the model predicts ``b``'s origin only (``b``'s orientation was not observed;
    its predicted rotation is the identity); None: no model is."""

    @property
    def n_models(self) -> int:
        return int(self.home.shape[0])

    @property
    def position_only(self) -> np.ndarray:
        """``(m,)`` bool `translation_only`, all False where it is None."""
        return np.zeros(self.n_models, dtype=bool) if self.translation_only is None else self.translation_only

    @property
    def n_actions(self) -> int:
        return len(self.kinds)

    @property
    def is_rigid(self) -> bool:
        return not self.kinds

    def chain_kinds(self, index: int) -> tuple[JointKind, ...]:
        """Kinds of model ``index``'s joints in chain order (from ``a`` to ``b``)."""
        return tuple(self.kinds[int(c)] for c in self.order[index])


@dataclass(frozen=True)
class KinematicHeldOutErrors(HeldOutErrors):
    """`pipeline.gp.HeldOutErrors` plus medians over each model's test samples (robust to the few
    gross errors of a real detector): ``median_translation`` (m), ``median_rotation`` (rad)."""

    median_translation: np.ndarray
    median_rotation: np.ndarray




def _model_indices(fit: KinematicFit, models: int | Sequence[int] | np.ndarray | None) -> np.ndarray:
    if models is None:
        return np.arange(fit.n_models)
    idx = np.atleast_1d(np.asarray(models))
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer) or np.any((idx < -fit.n_models)
                                                                           | (idx >= fit.n_models)):
        raise KinematicInputError(f"models must be indices into {fit.n_models} models; got {models!r}")
    return idx.astype(np.intp) % fit.n_models




def select(fit: KinematicFit, index: int | Sequence[int] | np.ndarray) -> KinematicFit:
    """The models ``index`` of ``fit`` as a fit of their own (an int gives ``m = 1``)."""
    idx = _model_indices(fit, index)
    arrays = {name: getattr(fit, name)[idx] for name in _PER_MODEL}
    tonly = None if fit.translation_only is None else fit.translation_only[idx]
    return KinematicFit(kinds=fit.kinds, reasons=tuple(fit.reasons[i] for i in idx), n_params=fit.n_params,
                        sigma_t=fit.sigma_t, sigma_r=fit.sigma_r, loss=fit.loss, f_scale=fit.f_scale,
                        translation_only=tonly if tonly is not None and tonly.any() else None, **arrays)


def concatenate(fits: Sequence[KinematicFit]) -> KinematicFit:
    """The models of several fits of one kind tuple, in order, as one fit (the first one's sigmas)."""
    first = fits[0]
    if any(f.kinds != first.kinds for f in fits):
        raise KinematicInputError("only fits of the same kinds can be joined")
    arrays = {name: np.concatenate([getattr(f, name) for f in fits]) for name in _PER_MODEL}
    tonly = np.concatenate([f.position_only for f in fits])
    return KinematicFit(kinds=first.kinds, reasons=tuple(r for f in fits for r in f.reasons), n_params=first.n_params,
                        sigma_t=first.sigma_t, sigma_r=first.sigma_r, loss=first.loss, f_scale=first.f_scale,
                        translation_only=tonly if tonly.any() else None, **arrays)


_PER_MODEL = ("order", "reference", "home", "joint_frames", "scales", "covariance", "usable", "converged",
              "iterations", "n_rows", "cost", "fitted_cost", "chi2", "log_likelihood", "residual_sigma_t",
              "residual_sigma_r")
