"""The local models a monitor holds: the tree's edges, the history and the candidates in training.

A held model predicts ``Z_a->b`` (a_from_b) from its actions and keeps a sliding window of its latest
out-of-sample errors; while it trains it refits on every new sample.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline.learn import gp
from pipeline.learn import kinematic as kin
from pipeline.learn.schema import AnalyticModel, ModelKind
from pipeline.transforms import transform_from_vector, vector_from_transform


@dataclass(eq=False)
class HeldModel:
    """A held local model predicting ``Z_a->b`` (a_from_b) from the actions `actions`."""

    id: int
    a: str
    b: str
    actions: tuple[str, ...]
    origin: str  # "initial" or "new"
    created_step: int
    cols: np.ndarray  # columns of the actions in the monitor's joint order
    window: deque[tuple[int, float, float]]
    fit: gp.BatchFit | None = None  # a single model (m = 1)
    analytic: AnalyticModel | None = None
    kinematic: kin.KinematicFit | None = None  # a single model (m = 1)
    corrected: kin.CorrectedFit | None = None  # a single model (m = 1)
    learns: ModelKind = ModelKind.GP  # what `refit` fits: a GP or a kinematic model
    joint_kinds: tuple[str, ...] = ()  # kinematic: "revolute"/"prismatic" per action
    noise: tuple[float, float] = (0.01, 0.02)  # kinematic: per-axis noise (m, rad) of a relative pose
    training: bool = False
    prior_valid: bool = False
    in_history: bool = False
    interval: tuple[int, int] | None = None
    train_steps: list[int] = field(default_factory=list)
    train_x: list[np.ndarray] = field(default_factory=list)
    train_y: list[np.ndarray] = field(default_factory=list)
    #: a candidate replacing a kinematic edge whose frame ``anchor`` ("a" or "b") moved (a bumped
    #: camera): the failing model, re-anchored by a rigid transform at that end until the candidate has
    #: rows enough for its own fit, and then its start (`kin.reanchor`)
    prior: kin.KinematicFit | None = None
    anchor: str | None = None
    #: the sequential test (`pipeline.monitor.sequential`): its statistics (translation, rotation), the
    #: step of its latched alarm, and the latest whitened squared residuals ``(q_t, q_r)`` against the
    #: observations' noise alone (what a replacement is accepted on)
    cusum: tuple[float, float] = (0.0, 0.0)
    alarm_step: int | None = None
    whitened: deque[tuple[float, float]] = field(default_factory=deque)
    #: the factors (translation, rotation) by which the model's residual variance exceeds the noise
    #: model's, from its held-out errors when it was learned (>= 1; 1 for a model accepted on the noise)
    noise_scale: tuple[float, float] = (1.0, 1.0)
    #: the switch test of a remembered model against the tree edge of its pair (`Monitor._switch`): the
    #: CUSUMs (translation, rotation) of the log-likelihood ratio of this model against the edge, and the
    #: edge's model id they are kept against (None: none yet)
    switch: tuple[float, float] = (0.0, 0.0)
    #: the switch test's third CUSUM, of the two ratios summed (the joint likelihood ratio of a residual's
    #: translation and rotation: a remembered model that explains both a little better gains in it first)
    switch_joint: float = 0.0
    switch_against: int | None = None
    #: the sequential test's change-point estimate: per statistic the first step of its current run above
    #: zero (None: at zero), and at the alarm the step the change is estimated to have happened at
    cusum_since: tuple[int | None, int | None] = (None, None)
    change_step: int | None = None
    #: the kinematic model prepared for one command at a time (`kin.SingleModel`), for the fit it was made of
    single: kin.SingleModel | None = field(default=None, repr=False)

    def _single(self, fit: kin.KinematicFit) -> kin.SingleModel:
        if self.single is None or self.single.fit is not fit:
            self.single = kin.SingleModel(fit)
        return self.single

    @property
    def kind(self) -> ModelKind:
        if self.analytic is not None:
            return ModelKind.ANALYTIC
        if self.corrected is not None:
            return ModelKind.CORRECTED
        if self.kinematic is not None:
            return ModelKind.KINEMATIC
        return ModelKind.GP if self.fit is not None else self.learns

    @property
    def can_predict(self) -> bool:
        return any(m is not None for m in (self.analytic, self.fit, self.kinematic, self.corrected))

    def predict(self, x: np.ndarray) -> np.ndarray:
        """a_from_b ``(4, 4)`` at the full action vector ``x (J,)``."""
        inputs = x[self.cols][None, :]
        if self.analytic is not None:
            return self.analytic.predict(inputs)[0]
        if self.corrected is not None:
            return kin.predict_corrected(self.corrected, inputs)[0, 0]
        if self.kinematic is not None:
            return self._single(self.kinematic).predict(inputs[0])
        assert self.fit is not None
        return transform_from_vector(gp.predict_mean(self.fit, inputs)[0, 0])

    def predictive_variance(self, x: np.ndarray) -> tuple[float, float]:
        """Per-axis variance of this model's own prediction at the full action vector ``x (J,)``:
        translation (m^2) and rotation (rad^2). A kinematic model's translation variance comes from its
        parameter covariance (its rotation's is not modelled: 0); a GP's posterior variance is shared by
        its outputs; an analytic model has none."""
        if self.analytic is not None or not self.can_predict:
            return 0.0, 0.0
        inputs = x[self.cols][None, :]
        var_t = var_r = 0.0
        kinematic = self.corrected.kinematic if self.corrected is not None else self.kinematic
        if kinematic is not None:
            var_t += self._single(kinematic).translation_variance(inputs[0]) if self.corrected is None else \
                float(kin.translation_variance(kinematic, inputs)[0, 0])
        g = self.corrected.correction if self.corrected is not None else (self.fit if kinematic is None else None)
        if g is not None:
            v = float(gp.predict(g, inputs)[1][0, 0])
            var_t, var_r = var_t + v, var_r + v
        return (var_t if np.isfinite(var_t) else 0.0), (var_r if np.isfinite(var_r) else 0.0)

    def tokens(self) -> frozenset[str]:
        return tokens(self.a, self.b, self.actions)

    def add_sample(self, step: int, x: np.ndarray, a_from_b: np.ndarray) -> None:
        """One training sample: the step, this model's inputs from the full action vector ``x (J,)``."""
        self.train_steps.append(step)
        self.train_x.append(x[self.cols])
        self.train_y.append(vector_from_transform(a_from_b))
        self.interval = (self.train_steps[0], step)

    @property
    def min_rows(self) -> int:
        """Training rows before `refit` fits: one for a re-anchored prior (six parameters), else two."""
        return 1 if self.prior is not None else 2

    def refit(self) -> None:
        """Fit the model again on every training sample (a GP, or a kinematic model warm-started from
        its last fit). A candidate with a `prior` is that model re-anchored while its rows are fewer than
        twice what its own fit needs (`kin.rows_needed`); its own fit then starts from it."""
        inputs = np.array(self.train_x).reshape(len(self.train_x), len(self.actions))
        if self.learns is ModelKind.KINEMATIC:
            z = transform_from_vector(np.array(self.train_y))[None]
            if self.prior is not None and self.anchor is not None and \
                    len(self.train_x) < 2 * kin.rows_needed(self.joint_kinds):
                self.kinematic = kin.reanchor(self.prior, inputs, z[0], side=self.anchor)
                return
            warm = self.kinematic if self.kinematic is not None and bool(self.kinematic.usable[0]) else None
            fit = kin.fit_kinematic(inputs, z, kinds=self.joint_kinds, sigma_t=self.noise[0], sigma_r=self.noise[1],
                                    init=warm)
            if warm is not None and not kin.explains(fit, 3.0)[0]:
                # the last fit is a start, not a verdict: from its first few rows it may have settled in a
                # wrong basin; a warm fit that does not explain its rows to within the noise is fitted again
                # from scratch, and the lower robust cost kept
                cold = kin.fit_kinematic(inputs, z, kinds=self.joint_kinds, sigma_t=self.noise[0],
                                         sigma_r=self.noise[1])
                if bool(cold.usable[0]) and not (bool(fit.usable[0]) and fit.cost[0] <= cold.cost[0]):
                    fit = cold
            self.kinematic = fit
            return
        self.fit = gp.fit_batch(inputs, np.array(self.train_y)[None])


def tokens(a: str, b: str, actions: Sequence[str]) -> frozenset[str]:
    return frozenset([f"part:{a}", f"part:{b}", *(f"action:{x}" for x in actions)])


def jaccard(x: frozenset[str], y: frozenset[str]) -> float:
    return len(x & y) / len(x | y) if x | y else 1.0


def single_fit(fit: gp.BatchFit, index: int) -> gp.BatchFit:
    """Model `index` of a batch as a batch of one, on its own rows (its weights are 0 elsewhere)."""
    rows = fit.mask[index]
    k = slice(index, index + 1)
    lml = fit.lml_grid[k] if fit.lml_grid.shape[0] == fit.n_models else np.zeros((1, 0, 0))
    return gp.BatchFit(inputs=fit.inputs[rows], mask=np.ones((1, int(rows.sum())), dtype=bool),
                       target_mean=fit.target_mean[k], weights=fit.weights[k][:, rows],
                       length_scale=fit.length_scale[k], noise_ratio=fit.noise_ratio[k], amplitude=fit.amplitude[k],
                       noise_variance=fit.noise_variance[k], log_marginal_likelihood=fit.log_marginal_likelihood[k],
                       lml_grid=lml, grid=fit.grid)


def single_model(fit: gp.BatchFit | kin.KinematicFit | kin.CorrectedFit, index: int
                 ) -> tuple[gp.BatchFit | None, kin.KinematicFit | None, kin.CorrectedFit | None]:
    """Model `index` of a learned fit as a fit of one, in the slot of its kind (gp, kinematic, corrected)."""
    if isinstance(fit, gp.BatchFit):
        return single_fit(fit, index), None, None
    if isinstance(fit, kin.KinematicFit):
        return None, kin.select(fit, index), None
    return None, None, kin.CorrectedFit(kin.select(fit.kinematic, index), single_fit(fit.correction, index))
