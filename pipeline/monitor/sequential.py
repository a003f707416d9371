"""Sequential change detection per edge: a CUSUM of the whitened residuals (``--test cusum``).

The paper's window test waits for a whole window's mean to drift past a threshold. A CUSUM adds
each step's evidence as it arrives and, for a given false-alarm rate, has the least worst-case
detection delay (Lorden 1971). Per held model and step where both of its parts are seen:

- **Whitened residual.** The translation error ``e_t`` (m) and the geodesic rotation error ``e_r``
  (rad) of its prediction, divided by the per-axis noise the model's prediction should have at that
  step: ``sigma^2 = sigma_a^2 + sigma_b^2 + v_model(x)``, the two observations' per-axis variances
  (`extract`'s per-pose uncertainty where it has one, else the noise estimated while learning) and
  the model's own predictive variance at the step's actions (a kinematic model's from its parameter
  covariance, a GP's posterior variance; an analytic model has none). Without a change,
  ``q = e^2 / sigma^2`` is chi-square with 3 degrees of freedom.
- **Statistic.** ``S <- max(0, S + min(llr(q), cap))`` with ``llr`` the log-likelihood ratio of the
  residual's scale being ``shift`` times its noise against being the noise:
  ``llr(q) = q / 2 (1 - 1/shift^2) - 3 ln(shift)``. One for translation, one for rotation.
- **Threshold.** ``h = ln(2 N)`` for a mean of at least ``N`` steps between false alarms per edge
  (``false_alarm_steps``; both statistics together): a CUSUM of a log-likelihood ratio whose
  increments have ``E[exp(llr)] <= 1`` under no change crosses ``h`` no more often than once per
  ``e^h`` steps (Lorden's bound). Capping an increment at ``cap = h / min_alarm_steps`` keeps that
  bound and makes one wild observation (a flipped marker pose) unable to raise an alarm alone.
- **Alarm.** When either statistic reaches ``h`` the model is invalid, and stays so (the alarm is
  latched): the tree's edge is replaced, or a remembered model recalled.
- **Acceptance.** A replacement (new or recalled) is valid once its latest ``accept_samples``
  held-out errors are consistent with the noise: the sum of their ``q`` below the chi-square
  quantile of ``3 k`` degrees of freedom at ``1 - 1 / false_alarm_steps``.
- **Switch test** (`Monitor._switch`). A remembered model of a tree edge's pair keeps CUSUMs of the
  log-likelihood ratio of its whitened residuals against the edge's, ``0.5 (q_edge - q_model) +
  1.5 ln(s_edge / s_model)`` (``s`` the variance factors), less `SWITCH_MARGIN` per step: one for
  translation, one for rotation and (`SWITCH_JOINT`) one of the two summed, at the same threshold.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from scipy.special import gammainccinv

from pipeline.monitor.held import HeldModel
from pipeline.monitor.params import MonitorParams
from pipeline.monitor.windows import WindowJudge

#: nats per step the switch test's log-likelihood ratios must beat (the CUSUM's reference value): two
#: models that predict alike (a false alarm's replacement and the model it replaced, both rigid on a
#: static pair) make a ratio of zero mean, whose plain CUSUM reaches any threshold in time; a remembered
#: model of a real repair or fault differs by many noise sigmas and gains tens of nats per step. Two models
#: that predict alike also make a ratio of small variance: 0.5 nat already holds them apart (the slow
#: test's log, where no margin switched three times), and lets a repair's evidence reach the threshold
#: sooner than 1 nat did (sturm6 blocked joint, 20 seeds, with the joint CUSUM: repair 0.85 -> 0.75 steps)
SWITCH_MARGIN = 0.5
#: whether the switch test keeps its third CUSUM, of the translation and rotation ratios summed: the
#: joint likelihood ratio, which gains first where a remembered model explains both a little better
#: (sturm6 blocked joint, 20 seeds: repair 1.10 -> 0.85 steps; deformed limb, 5 seeds: 1.80 -> 1.20)
SWITCH_JOINT = True


@dataclass(frozen=True)
class CusumDesign:
    """Threshold and increments of the per-edge CUSUM, and of the switch test's (module docstring)."""

    false_alarm_steps: float  # mean steps between false alarms per edge
    shift: float  # residual scale (times the noise) the statistic is tuned to
    min_alarm_steps: int  # steps of evidence an alarm needs at least
    switch_margin: float = SWITCH_MARGIN  # nats per step the switch test's ratios must beat
    switch_joint: bool = SWITCH_JOINT  # the switch test's third CUSUM, of the two ratios summed

    @property
    def threshold(self) -> float:
        """``h = ln(2 N)`` (two statistics per edge share the false-alarm rate)."""
        return math.log(2.0 * self.false_alarm_steps)

    @property
    def cap(self) -> float:
        return self.threshold / self.min_alarm_steps

    def increment(self, q: float) -> float:
        """The capped log-likelihood ratio of one whitened squared residual ``q`` (chi-square 3 without a change)."""
        rho2 = self.shift * self.shift
        return min(0.5 * q * (1.0 - 1.0 / rho2) - 1.5 * math.log(rho2), self.cap)

    def step(self, statistic: float, q: float) -> float:
        """The statistic after one more residual."""
        return max(0.0, statistic + self.increment(q))

    def switch_ratio(self, q_edge: float, q_model: float, scale_edge: float, scale_model: float) -> float:
        """The log-likelihood ratio of one residual under a remembered model against the tree edge of its
        pair (whitened squared residuals ``q``, variance factors ``scale``; 0 where either is unseen)."""
        if not (math.isfinite(q_edge) and math.isfinite(q_model)):
            return 0.0
        return 0.5 * (q_edge - q_model) + 1.5 * math.log(scale_edge / scale_model)

    def switch_step(self, statistic: float, ratio: float) -> float:
        """A switch CUSUM after one more ratio, less the margin."""
        return max(0.0, statistic + ratio - self.switch_margin)

    def consistent(self, qs: list[float]) -> bool:
        """Whether residuals ``qs`` are consistent with the noise: the sum below the chi-square
        quantile of ``3 len(qs)`` degrees of freedom at ``1 - 1 / false_alarm_steps``."""
        if not qs:
            return False
        return sum(qs) < _chi2_quantile(1.0 / self.false_alarm_steps, 3 * len(qs))


@functools.lru_cache(maxsize=256)
def _chi2_quantile(tail: float, dof: int) -> float:
    """The chi-square quantile with upper tail `tail` (scipy.stats' ``chi2.isf``, without importing
    scipy.stats, which costs a second of every command's start-up)."""
    return 2.0 * float(gammainccinv(dof / 2.0, tail))


def whitened(error: float, variance: float) -> float:
    """``q = error^2 / variance`` (per-axis variance of a 3D residual)."""
    return error * error / variance


class SequentialJudge(WindowJudge):
    """Verdicts of the sequential test: a tree edge is invalid once its CUSUM alarmed; a replacement
    is valid once its latest ``recall_window`` held-out residuals are consistent with the noise. The
    window means are still kept (and reported), and judge nothing."""

    def __init__(self, params: MonitorParams, theta_t: float, theta_r: float) -> None:
        super().__init__(params, theta_t, theta_r)
        self.design = CusumDesign(params.false_alarm_steps, params.cusum_shift, params.min_alarm_steps)

    def window_verdict(self, m: HeldModel) -> bool | None:
        if m.alarm_step is not None:
            return False
        if len(m.whitened) < self.params.recall_window:
            return None
        return self.recent_verdict(m)

    def recent_verdict(self, m: HeldModel) -> bool:
        k = self.params.recall_window
        if len(m.whitened) < k:
            return False
        recent = list(m.whitened)[-k:]
        return self.design.consistent([q[0] for q in recent]) and self.design.consistent([q[1] for q in recent])

    def valid(self, m: HeldModel) -> bool:
        return m.alarm_step is None

    def statistics(self, m: HeldModel) -> tuple[float, float, float, float]:
        """What the test judges: the two CUSUM statistics and their threshold (twice)."""
        h = self.design.threshold
        return m.cusum[0], m.cusum[1], h, h


def window_statistics(judge: WindowJudge, m: HeldModel) -> tuple[float, float, float, float]:
    """What a test judges of model `m`: ``(statistic_t, statistic_r, threshold_t, threshold_r)`` (the
    window means in m / rad against the edge's limits, or the CUSUM statistics against their threshold)."""
    if isinstance(judge, SequentialJudge):
        return judge.statistics(m)
    et, er, _ = judge.window_means(m)
    lt, lr = judge.limits(m)
    return et, er, lt, lr


def make_judge(params: MonitorParams, theta_t: float, theta_r: float) -> WindowJudge:
    """The judge of the test `params.test`."""
    return SequentialJudge(params, theta_t, theta_r) if params.test == "cusum" else WindowJudge(params, theta_t,
                                                                                                   theta_r)
