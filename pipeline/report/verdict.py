"""Whether a detect run holds a body schema worth believing, judged from the run itself.

A monitor that never held a valid tree detects nothing, so "no change detected" alone says nothing
about the body. `judge_run` looks at what the run measured, never at ground truth, and calls the
schema unreliable when any of these rules is broken:

- the tree was valid on fewer than `VerdictRules.min_valid_fraction` (half) of the steps after the
  first schema was learned (or it never was): the monitor spent most of the log unable to explain
  the observations, so a fault in that time goes unnoticed;
- the end-effector's median prediction error is above `VerdictRules.max_error_per_noise` (3) times
  the observation noise the run's thresholds stand for. Thresholds are 3 sigma of one observation
  (the paper's sensor model, and what ``--theta auto`` estimates), so the noise is ``theta_t / 3``
  and the rule reads "median end-effector error above theta_t": the whole chain predicts the arm
  worse than a single local model is allowed to predict its part, a sign of a wrong structure;
- the end-effector's median prediction error is above `VerdictRules.max_error_per_spread` (half)
  of how far the end-effector moves (the median distance of its observed positions from their
  mean): the schema predicts it little better than its average position would. This rule does not
  lean on the thresholds, which a schema learned from too few steps can estimate wide enough to
  pass anything (``--theta auto`` on 20 steps of half-seen parts: 1.2 m);
- fewer steps were left after learning than the monitor's test window (``d_test``): the schema
  was never tested (learning takes longer than asked when no tree explains the first steps);
- the median body part was seen in fewer than `VerdictRules.min_median_visibility` (half) of the
  steps: most parts are seldom seen together, and a schema learned from them is guesswork (markers
  without their layout, each marker a part of its own, give this).

Measured on 120- to 240-step fast-mode sturm4 logs (10 mm noise): runs learned from 100 steps had
an end-effector error of 0.04-0.08 of its spread and 0.24-0.38 of ``theta_t``, and without a fault
a valid tree on every step after learning. Runs learned with ``--theta auto`` from 10-30 steps of
parts seen in half the steps learn the right tree (valid on 91-100 % of the later steps, an
end-effector error about the noise); thresholds given far too wide (1 m, 90 deg, 10 learning
steps) select too-simple models that the sequential test then rejects: a valid tree on 16 % of the
steps after learning.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pipeline.io import contracts as C


@dataclass(frozen=True)
class VerdictRules:
    """The limits of a reliable run (module docstring)."""

    min_valid_fraction: float = 0.5  # of the steps after learning
    max_error_per_noise: float = 3.0  # median end-effector error / (theta_t / 3)
    max_error_per_spread: float = 0.5  # median end-effector error / the end-effector's spread
    min_median_visibility: float = 0.5  # of the steps, for the median part


def judge_run(*, learning: np.ndarray, tree_valid: np.ndarray, end_effector_error_t: np.ndarray, theta_t: float,
              visibility: Mapping[str, float], start: str, learn_steps: int,
              end_effector_spread_m: float | None = None, test_window: int = 0,
              learning_obstacle: str | None = None, rules: VerdictRules = VerdictRules()) -> C.Verdict:
    """The verdict on one replay.

    ``learning``, ``tree_valid`` ``(n,)`` bool and ``end_effector_error_t`` ``(n,)`` m (NaN where not
    predicted) per step, as in ``timeline.parquet``; ``theta_t`` the translational threshold (m) the
    windows were judged by; ``visibility`` the fraction of the steps each body part was seen;
    ``start`` ("scratch", "initial" or "state") and ``learn_steps`` choose the advice;
    ``end_effector_spread_m`` how far the end-effector moves (`end_effector_spread`; None: unknown,
    the rule on it is not applied); ``test_window`` the monitor's window (``d_test``): fewer steps
    after learning than that never tested the schema; ``learning_obstacle`` why the last attempt to
    learn waited (quoted when the monitor never learned).
    """
    learning = np.asarray(learning, dtype=bool)
    valid = np.asarray(tree_valid, dtype=bool)
    error = np.asarray(end_effector_error_t, dtype=np.float64)
    n = len(valid)
    reasons: list[str] = []
    schema_advice = advice_longer = False
    after = ~learning
    valid_fraction = float(valid[after].mean()) if after.any() else None
    if valid_fraction is None:
        reasons.append(f"the monitor never learned a schema: it was still learning after all {n} steps"
                       + ("" if learning_obstacle is None else f" ({learning_obstacle})"))
        schema_advice = True
    elif int(after.sum()) < test_window:
        first = int(np.flatnonzero(after)[0])
        reasons.append(f"the first schema was learned only at step {first} (learning was to take {learn_steps}): "
                       f"{int(after.sum())} steps were left to test it, fewer than the {test_window}-step window")
        advice_longer = True
    elif valid_fraction < rules.min_valid_fraction:
        reasons.append(f"a valid tree held on only {valid_fraction:.0%} of the {int(after.sum())} steps after "
                       f"learning (fewer than {rules.min_valid_fraction:.0%}): a change during the others would go unnoticed")
        schema_advice = True
    finite = error[np.isfinite(error)]
    error_median = float(np.median(finite)) if finite.size else None
    noise = theta_t / 3 if math.isfinite(theta_t) and theta_t > 0 else None
    if error_median is not None and noise is not None and error_median > rules.max_error_per_noise * noise:
        reasons.append(f"the end-effector's median prediction error is {error_median * 1e3:.0f} mm, "
                       f"{error_median / noise:.0f} times the observation noise of {noise * 1e3:.1f} mm the "
                       f"thresholds stand for (more than {rules.max_error_per_noise:g} times)")
        schema_advice = True
    spread = end_effector_spread_m
    if (error_median is not None and spread is not None and spread > 0
            and error_median > rules.max_error_per_spread * spread):
        reasons.append(f"the end-effector's median prediction error is {error_median * 1e3:.0f} mm, "
                       f"{error_median / spread:.1f} times the {spread * 1e3:.0f} mm it moves about its mean position "
                       f"(more than {rules.max_error_per_spread:g} times): the schema predicts it little better than its "
                       "average position")
        schema_advice = True
    seen = sorted(float(v) for v in visibility.values())
    median_seen = float(np.median(seen)) if seen else None
    advice: list[str] = []
    if median_seen is not None and median_seen < rules.min_median_visibility:
        rare = sum(v < rules.min_median_visibility for v in seen)
        reasons.append(f"the median body part was seen in only {median_seen:.0%} of the steps ({rare} of {len(seen)} "
                       f"parts in fewer than {rules.min_median_visibility:.0%})")
        advice.append("Let every part be seen in most frames: if several markers sit on one part, give their layout "
                      "(`pipeline extract LOG --layout fiducials.json`) so that they pose the part together; "
                      "otherwise put on more or bigger markers.")
    if advice_longer:
        advice.append("Give the monitor steps to test its schema: a longer log (learning takes longer when no tree "
                      "explains the first steps: see the reasons above).")
    if schema_advice:
        if start == "scratch":
            advice.append(f"Learn the first schema from more steps: `pipeline detect --learn-steps N` (this run "
                          f"learned from {learn_steps}), or `pipeline fit --learn-steps N` and `pipeline select`, then "
                          "`pipeline detect --initial`.")
        elif start == "initial":
            advice.append("The given schema does not fit this log: learn it again from more steps of this arm "
                          "(`pipeline fit --learn-steps N`, `pipeline select`), or start from scratch without --initial.")
        else:
            advice.append("The restored monitor's schema does not fit this log: start from scratch (without --state) "
                          "with enough learning steps (`--learn-steps N`).")
    return C.Verdict(reliable=not reasons, reasons=reasons, advice=advice,
                     valid_tree_fraction_after_learning=valid_fraction, end_effector_error_median_m=error_median,
                     noise_m=noise, end_effector_spread_m=spread, median_visibility=median_seen)


def end_effector_spread(positions: np.ndarray) -> float | None:
    """How far the end-effector moves: the median distance (m) of its observed positions ``(n, 3)``
    (m, any one frame) from their mean; None without two of them."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    positions = positions[np.isfinite(positions).all(axis=1)]
    if len(positions) < 2:
        return None
    return float(np.median(np.linalg.norm(positions - positions.mean(axis=0), axis=1)))


def describe_verdict(verdict: C.Verdict) -> str:
    """One line for the terminal: empty for a reliable run."""
    if verdict.reliable:
        return ""
    return "no reliable body schema: " + "; ".join(verdict.reasons) + ". " + " ".join(verdict.advice)
