"""Every candidate local model (paper section 3.1) of a dataset, fitted and judged on held-out steps.

Candidates are the unordered pairs {a, b} of body parts (fitted as Z_a->b with a before b in part
order) times the action subsets of the excited joints up to a maximum complexity. All pairs of one
action subset are fitted together by `pipeline.learn.gp.fit_batch`. Steps are split into training
and held-out steps; validity and quality come from the held-out errors.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.checks import check_fields
from pipeline.errors import BodySchemaError, ConfigError
from pipeline.learn import gp
from pipeline.learn.dataset import Dataset, pair_vectors, split_steps

#: `--theta auto` below these (0.1 mm, 0.01 deg) means observations without noise (the models' own
#: interpolation error is all that is left): no threshold can be estimated from them
MIN_AUTO_THETA_T = 1e-4
MIN_AUTO_THETA_R = math.radians(0.01)


@dataclass(frozen=True)
class FitParams:
    max_complexity: int = 2
    theta_t: float = 0.150  # metres
    theta_r_deg: float = 45.0
    theta_auto: bool = False  # estimate the thresholds as 3 sigma from the data
    test_every: int = 5  # every k-th step is held out
    first_steps: int | None = None  # learn from the first N steps only (e.g. the healthy block of a log)
    min_samples: int = 4  # training samples a candidate needs to be valid
    excite_threshold: float = 1e-6  # a joint whose command spans less (rad) was never excited

    def __post_init__(self) -> None:
        check_fields(self, "fit parameter")
        if self.max_complexity < 0:
            raise ConfigError(f"max_complexity must be >= 0, got {self.max_complexity}")
        if self.theta_t <= 0 or self.theta_r_deg <= 0:
            raise ConfigError("thresholds theta_t and theta_r_deg must be positive")
        if self.test_every < 2:
            raise ConfigError(f"test_every must be >= 2, got {self.test_every}")

    @property
    def theta_r(self) -> float:
        return math.radians(self.theta_r_deg)


@dataclass
class CandidateSet:
    """The fitted candidates of one dataset: a table row per candidate and the models per subset."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    fits: dict[tuple[str, ...], tuple[gp.BatchFit, list[tuple[str, str]]]] = field(default_factory=dict)
    excited: tuple[str, ...] = ()
    not_excited: tuple[str, ...] = ()
    rare_parts: dict[str, int] = field(default_factory=dict)
    theta_t: float = 0.0
    theta_r: float = 0.0
    sigma_estimate: dict[str, float] | None = None
    n_train: int = 0
    n_test: int = 0


def fit_candidates(ds: Dataset, params: FitParams, *, grid: gp.GPGrid | None = None,
                   rows: tuple[np.ndarray, np.ndarray] | None = None) -> CandidateSet:
    """Fit and evaluate every candidate; `rows` gives explicit (train, test) step indices
    (default: every `params.test_every`-th step is held out)."""
    n = len(ds.steps)
    if rows is None:
        test = split_steps(n, params.test_every)
        train_rows, test_rows = np.flatnonzero(~test), np.flatnonzero(test)
    else:
        train_rows, test_rows = (np.asarray(r, dtype=np.intp) for r in rows)
    span = np.ptp(ds.actions, axis=0) if n else np.zeros(len(ds.joints))
    excited = tuple(j for j, s in zip(ds.joints, span) if s > params.excite_threshold)
    out = CandidateSet(excited=excited, not_excited=tuple(j for j in ds.joints if j not in excited),
                       n_train=len(train_rows), n_test=len(test_rows))
    counts = ds.seen[:, train_rows].sum(axis=1)
    out.rare_parts = {p: int(c) for p, c in zip(ds.parts, counts) if c < params.min_samples}
    all_pairs = [(i, j) for i in range(len(ds.parts)) for j in range(i + 1, len(ds.parts))]
    y_train, m_train = pair_vectors(ds, all_pairs, train_rows)
    y_test, m_test = pair_vectors(ds, all_pairs, test_rows)
    usable = m_train.sum(axis=1) >= 2
    pairs = [p for p, u in zip(all_pairs, usable) if u]
    y_train, m_train, y_test, m_test = y_train[usable], m_train[usable], y_test[usable], m_test[usable]
    joint_col = {j: k for k, j in enumerate(ds.joints)}
    subsets = [s for c in range(min(params.max_complexity, len(excited)) + 1) for s in itertools.combinations(excited, c)]
    raw: list[tuple[tuple[str, ...], int, gp.HeldOutErrors, np.ndarray]] = []
    for subset in subsets:
        cols = [joint_col[j] for j in subset]
        x_train = ds.actions[train_rows][:, cols]
        x_test = ds.actions[test_rows][:, cols]
        fit = gp.fit_batch(x_train, y_train, mask=m_train, grid=grid)
        errors = gp.evaluate(fit, x_test, y_test, mask=m_test)
        out.fits[subset] = (fit, [(ds.parts[a], ds.parts[b]) for a, b in pairs])
        raw.append((subset, len(cols), errors, fit.n_rows))
    theta_t, theta_r = params.theta_t, params.theta_r
    auto_t, auto_r, out.sigma_estimate = _auto_thresholds(raw, pairs, ds.parts)
    if params.theta_auto:
        if not (auto_t >= MIN_AUTO_THETA_T and auto_r >= MIN_AUTO_THETA_R):
            raise ConfigError(
                f"--theta auto cannot set thresholds: 3 sigma of the estimated noise is {auto_t * 1e3:.2g} mm / "
                f"{math.degrees(auto_r):.2g} deg, below {MIN_AUTO_THETA_T * 1e3:.1f} mm / "
                f"{math.degrees(MIN_AUTO_THETA_R):.2f} deg: the observations carry no noise (a synthetic log recorded "
                "without --noise?); give the thresholds (--theta params --theta-t M --theta-r-deg D) or record with "
                "noise")
        theta_t, theta_r = auto_t, auto_r
    out.theta_t, out.theta_r = theta_t, theta_r
    for subset, complexity, errors, n_rows in raw:
        valid = errors.is_valid(max_translation=theta_t, max_rotation=theta_r) & (n_rows >= params.min_samples)
        for k, (a, b) in enumerate(pairs):
            eq6 = float(errors.eq6[k])
            log_q = math.log(1.0 / eq6) - complexity * math.log(1.0 / theta_t) if eq6 > 0 else math.inf
            out.rows.append({
                "part_a": ds.parts[a], "part_b": ds.parts[b], "actions": list(subset), "complexity": complexity,
                "n_train": int(n_rows[k]), "n_test": int(errors.n_samples[k]),
                "error_t": float(errors.translation[k]), "error_r": float(errors.rotation[k]), "error_eq6": eq6,
                "valid": bool(valid[k]), "log_q": log_q, "model_subset": ",".join(subset), "model_index": k,
            })
    return out


def _auto_thresholds(raw: list[tuple[tuple[str, ...], int, gp.HeldOutErrors, np.ndarray]], pairs: list[tuple[int, int]],
                     parts: tuple[str, ...]) -> tuple[float, float, dict[str, float]]:
    """theta = 3 sigma, with sigma from the best model of every part.

    Whatever else is true, the best candidate of each part explains its motion, so its held-out
    error is the observation noise of the relative pose; sigma is taken from the noisiest part.
    The held-out translational error is the mean norm of a 3D Gaussian error: 1.596 sigma per axis,
    i.e. 0.921 of the 3D RMS. A relative pose of two observed parts carries sqrt(2) times the noise
    of one; theta is 3 sigma of one observation (the paper's sensor model), sigma as a 3D RMS.
    """
    best_t = np.full(len(parts), np.inf)
    best_r = np.full(len(parts), np.inf)
    for _, _, errors, _ in raw:
        for k, (a, b) in enumerate(pairs):
            for p in (a, b):
                if np.isfinite(errors.translation[k]):
                    best_t[p] = min(best_t[p], errors.translation[k])
                    best_r[p] = min(best_r[p], errors.rotation[k])
    finite = np.isfinite(best_t[1:])
    if not finite.any():
        raise BodySchemaError("cannot estimate the observation noise: no candidate has held-out samples")
    # the worst part's best model: noise differs between parts (marker size, distance, how a single
    # marker is seen), and one global threshold must admit every part's true model
    mean_t = float(np.max(best_t[1:][finite]))
    mean_r = float(np.max(best_r[1:][finite]))
    # relative poses carry the noise of two observations: the sensor's own sigma is sqrt(2) smaller
    sigma_t = mean_t / 0.921 / math.sqrt(2)
    sigma_r = mean_r / 0.921 / math.sqrt(2)
    return 3 * sigma_t, 3 * sigma_r, {"translation_rms_3d_m": sigma_t, "rotation_rms_3d_rad": sigma_r,
                                      "mean_best_error_t_m": mean_t, "mean_best_error_r_rad": mean_r}


