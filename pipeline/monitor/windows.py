"""Verdicts on a held model's window of out-of-sample errors (the paper's time-windowed test).

A model is invalid when its window holds at least ``min_test`` errors and the mean translational
error is >= ``theta_t`` or the mean rotational error >= ``theta_r``; valid when both means are below.
With fewer errors it keeps its prior verdict. ``trim`` leaves a window's largest errors out of its
mean (heavy-tailed perception).
"""
from __future__ import annotations

import math

from pipeline.learn.dataset import CAMERA
from pipeline.monitor.held import HeldModel
from pipeline.monitor.params import MonitorParams


class WindowJudge:
    """Judges windows against the thresholds in force (`theta_t` m, `theta_r` rad)."""

    def __init__(self, params: MonitorParams, theta_t: float, theta_r: float) -> None:
        self.params = params
        self.theta_t = theta_t
        self.theta_r = theta_r

    def mean(self, values: list[float]) -> float:
        """Mean of a window's errors, leaving out its largest `trim` fraction."""
        keep = len(values) - int(self.params.trim * len(values))
        return sum(sorted(values)[:keep]) / keep

    def window_means(self, m: HeldModel) -> tuple[float, float, int]:
        n = len(m.window)
        if n == 0:
            return math.nan, math.nan, 0
        return self.mean([w[1] for w in m.window]), self.mean([w[2] for w in m.window]), n

    def limits(self, m: HeldModel) -> tuple[float, float]:
        """The thresholds for model `m`'s errors: with `theta_auto` (thresholds of one observation's
        noise), those of a pair of two observed parts are sqrt(2) wider (its relative pose carries both
        observations' noise; a pair with the camera carries one)."""
        if self.params.theta_auto and CAMERA not in (m.a, m.b):
            return self.theta_t * math.sqrt(2.0), self.theta_r * math.sqrt(2.0)
        return self.theta_t, self.theta_r

    def window_verdict(self, m: HeldModel) -> bool | None:
        """True/False from a window of at least min_test errors, None before."""
        et, er, n = self.window_means(m)
        if n < self.params.min_test:
            return None
        lt, lr = self.limits(m)
        return et < lt and er < lr

    def recent_verdict(self, m: HeldModel) -> bool:
        """Whether the mean of the latest `recall_window` errors (at least that many) is valid."""
        k = self.params.recall_window
        if len(m.window) < max(k, 1):
            return False
        recent = list(m.window)[-k:]
        lt, lr = self.limits(m)
        return self.mean([w[1] for w in recent]) < lt and self.mean([w[2] for w in recent]) < lr

    def valid(self, m: HeldModel) -> bool:
        verdict = self.window_verdict(m)
        return m.prior_valid if verdict is None else verdict

    def sample_valid(self, error: tuple[float, float]) -> bool:
        """Whether one step's error is below the thresholds."""
        return error[0] < self.theta_t and error[1] < self.theta_r
