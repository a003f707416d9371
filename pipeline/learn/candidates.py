"""Every candidate local model (paper section 3.1) of a dataset, fitted and judged on held-out steps.

Candidates are the unordered pairs {a, b} of body parts (fitted as Z_a->b with a before b in part
order) times the action subsets of the excited joints up to a maximum complexity. Each candidate is
fitted as every kind of local model (`CandidateKind`), and one kind is chosen for it:

- ``gp``: Gaussian-process regression (the paper's; `pipeline.learn.gp.fit_batch`, all pairs of
  one subset together);
- ``kinematic``: a rigid link (no actions), a revolute or prismatic joint (one action) or a chain of
  up to `pipeline.learn.kinematic.MAX_CHAIN_JOINTS` (`pipeline.learn.kinematic.fit_subsets`: one
  kind per joint for every pair, robust Gauss-Newton; larger subsets have Gaussian processes only);
- ``corrected``: the kinematic model with a GP on its residual (interpolates like a GP near the
  data, extrapolates like the joints away from it); fitted only where the GP beats the joints.

The choice within a candidate is by held-out error with a preference for the simpler kind (the
order above, kinematic < corrected < gp): a kind wins unless a more complex one's held-out score
``e_t / theta_t + e_r / theta_r`` is lower by more than ``prefer_simpler`` (10 %). This is
cross-validation with a complexity penalty; a GP has no parameter count to put in a BIC.

Held-out errors: every ``test_every``-th step is held out, or with ``folds`` >= 2 every step is
held out once (k-fold) and the chosen models are then refitted on every row. With ``robust`` the
held-out statistic is a robust estimate of the mean from the 10 %-trimmed mean (the largest tenth of
a candidate's errors left out, rounded: one of 5-14 samples, so that a part seen on few held-out steps
is not failed by one of the detector's rare gross errors either), the joint fits use a soft-L1 loss with the
noise estimate as its scale, and samples weigh by their observations' uncertainty.
"""
from __future__ import annotations

import dataclasses
import enum
import itertools
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.errors import BodySchemaError, ConfigError, NoiseEstimateError
from pipeline.learn import gp
from pipeline.learn import kinematic as kin
from pipeline.learn.dataset import Dataset, pair_transforms, split_steps, translation_only_pairs
from pipeline.learn.kinematic import chain
from pipeline.params import (  # noqa: F401 (re-exported: the parameters of fit)
    KIND_CHOICES,
    MIN_AUTO_THETA_R,
    MIN_AUTO_THETA_T,
    RARE_PART_FRACTION,
    FitParams,
)
from pipeline.transforms import pose_errors, transform_from_vector, vector_from_transform

#: held-out statistic of a 3D Gaussian error's norm, in units of its 3D RMS: the mean (paper) and
#: the 10 %-trimmed mean (robust)
MEAN_NORM_PER_RMS = 0.921
TRIMMED_NORM_PER_RMS = 0.838
TRIM = 0.1


class CandidateKind(str, enum.Enum):
    """The kind of a candidate local model, in the order of preference (simplest first)."""

    KINEMATIC = "kinematic"
    CORRECTED = "corrected"
    GP = "gp"


@dataclass(frozen=True)
class Errors:
    """Held-out errors of ``m`` models: per model the statistic of its test samples (NaN if none)."""

    translation: np.ndarray  # (m,) m
    rotation: np.ndarray  # (m,) rad
    eq6: np.ndarray  # (m,) the paper's Eq. 6 on the 12-vectors
    n_samples: np.ndarray  # (m,) int

    def score(self, theta_t: float, theta_r: float) -> np.ndarray:
        """``e_t / theta_t + e_r / theta_r``; a translation-only model (rotation NaN, translation
        finite) scores its translation alone."""
        rotation = np.where(np.isnan(self.rotation) & np.isfinite(self.translation), 0.0, self.rotation)
        return self.translation / theta_t + rotation / theta_r


@dataclass
class CandidateSet:
    """The fitted candidates of one dataset: a table row per candidate and the models it chose among.

    Every kind's models of one action subset are aligned with `pairs` (model ``k`` is pair ``k``)."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    fits: dict[tuple[str, ...], tuple[gp.BatchFit, list[tuple[str, str]]]] = field(default_factory=dict)
    kinematic: dict[tuple[str, ...], kin.KinematicFit] = field(default_factory=dict)
    corrected: dict[tuple[str, ...], kin.CorrectedFit] = field(default_factory=dict)
    joint_kinds: dict[str, str] = field(default_factory=dict)  # joint -> "revolute" / "prismatic"
    pairs: list[tuple[str, str]] = field(default_factory=list)
    excited: tuple[str, ...] = ()
    not_excited: tuple[str, ...] = ()
    rare_parts: dict[str, int] = field(default_factory=dict)
    position_only: tuple[str, ...] = ()  # parts whose orientation is not observed: translation-only candidates
    #: parts that every pair they form shows moved by more actions than max_complexity: part -> the
    #: fewest actions that move one of its pairs (`needs_more_actions`)
    needs_more_actions: dict[str, tuple[str, ...]] = field(default_factory=dict)
    theta_t: float = 0.0
    theta_r: float = 0.0
    sigma_estimate: dict[str, Any] | None = None
    n_train: int = 0
    n_test: int = 0
    folds: int = 0


# --- held-out errors -----------------------------------------------------------------------------
def sample_errors(predicted: np.ndarray, observed: np.ndarray, mask: np.ndarray,
                  translation_only: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-sample translation (m), rotation (rad) and Eq. 6 errors ``(m, q)`` of predicted transforms
    ``(m, q, 4, 4)`` against observed ones, NaN off `mask`; ``translation_only (m,)``: models whose
    rotation error is NaN (not observed) and whose Eq. 6 error counts the translation alone."""
    obs = np.where(mask[..., None, None], observed, predicted)
    dt, dr = pose_errors(predicted, obs)
    eq6 = np.sqrt(((vector_from_transform(predicted) - vector_from_transform(obs)) ** 2).sum(-1)) / 12
    if translation_only is not None and translation_only.any():
        dr = np.where(translation_only[:, None], np.nan, dr)
    return tuple(np.where(mask, v, np.nan) for v in (dt, dr, eq6))  # type: ignore[return-value]


def summarise(dt: np.ndarray, dr: np.ndarray, eq6: np.ndarray, *, robust: bool) -> Errors:
    """The held-out statistic per model of per-sample errors ``(m, q)`` (NaN: no sample): the mean,
    or with `robust` a robust estimate of it: the mean of all but the largest `TRIM` fraction, scaled
    by the ratio of mean to trimmed mean of a 3D Gaussian error's norm (so that thresholds meant for
    a mean error, the paper's, keep their meaning; a detector's rare gross error does not count)."""
    scale = MEAN_NORM_PER_RMS / TRIMMED_NORM_PER_RMS if robust else 1.0

    def stat(values: np.ndarray) -> np.ndarray:
        out = np.full(values.shape[0], np.nan)
        for i, row in enumerate(values):
            v = np.sort(row[np.isfinite(row)])
            if v.size:
                keep = v.size - int(TRIM * v.size + 0.5) if robust else v.size
                out[i] = v[:keep].mean() * scale
        return out

    return Errors(stat(dt), stat(dr), stat(eq6), np.isfinite(dt).sum(axis=1))


def _combine(parts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return tuple(np.concatenate([p[i] for p in parts], axis=1) for i in range(3))  # type: ignore[return-value]


# --- fitting one split ---------------------------------------------------------------------------
@dataclass
class _Split:
    """The models of one training split and their per-sample errors on its held-out rows."""

    gp: dict[tuple[str, ...], gp.BatchFit]
    gp_errors: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray, np.ndarray]]
    kinematic: dict[tuple[str, ...], kin.KinematicFit]
    kin_errors: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray, np.ndarray]]
    joint_kinds: dict[str, str]
    corrected: dict[tuple[str, ...], kin.CorrectedFit] = field(default_factory=dict)
    cor_errors: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)


def _weights(ds: Dataset, pairs: np.ndarray, rows: np.ndarray) -> np.ndarray | None:
    """``(m, len(rows))`` sample weights of the pairs from their observations' position uncertainty:
    the median variance over the variance of the pair's two observations (unknown: the median)."""
    if ds.sigma is None:
        return None
    var = ds.sigma[pairs[:, 0]][:, rows, 0] ** 2 + ds.sigma[pairs[:, 1]][:, rows, 0] ** 2
    finite = np.isfinite(var) & (var > 0)
    if not finite.any():
        return None
    ref = float(np.median(var[finite]))
    w = np.where(finite, ref / np.where(finite, var, ref), 1.0)
    return np.clip(w, 0.05, 20.0)


def _fit_split(ds: Dataset, params: FitParams, subsets: list[tuple[str, ...]], pairs: np.ndarray,
               train: np.ndarray, test: np.ndarray, grid: gp.GPGrid | None,
               sigma: tuple[float, float] | None, *, correct: bool = False,
               long_chains: dict[tuple[str, ...], np.ndarray] | None = None,
               joint_kinds: dict[str, str] | None = None, chain_search: bool = True
               ) -> tuple[_Split, tuple[np.ndarray, np.ndarray]]:
    """Fit every kind on `train` rows and measure it on `test` rows (the corrections of every subset
    with actions only with `correct`). `sigma`: per-axis relative-pose noise (m, rad) for the joint
    fits (None: estimate it first)."""
    z_train, m_train = pair_transforms(ds, pairs, train)
    z_test, m_test = pair_transforms(ds, pairs, test)
    tonly = translation_only_pairs(ds, pairs)
    y_train = vector_from_transform(z_train)
    col = {j: k for k, j in enumerate(ds.joints)}
    split = _Split({}, {}, {}, {}, {})
    long_chains = long_chains or {}
    if params.kinds in ("auto", "gp"):
        for subset in subsets:
            cols = [col[j] for j in subset]
            fit = gp.fit_batch(ds.actions[train][:, cols], y_train, mask=m_train, grid=grid)
            split.gp[subset] = fit
            if len(test):
                pred = transform_from_vector(gp.predict_mean(fit, ds.actions[test][:, cols]))
                split.gp_errors[subset] = sample_errors(pred, z_test, m_test, tonly)
    if params.kinds in ("auto", "kinematic"):
        if sigma is None:
            sigma = _noise_from(split.gp_errors, subsets, pairs, len(ds.parts), params.robust)
        weights = _weights(ds, pairs, train) if params.robust else None
        chains = [s for s in subsets if len(s) <= kin.MAX_CHAIN_JOINTS and s not in long_chains]
        result = kin.fit_subsets(ds.actions[train], z_train, subsets=[tuple(col[j] for j in s) for s in chains],
                                 sigma_t=sigma[0], sigma_r=sigma[1], mask=m_train, weights=weights,
                                 loss=kin.RobustLoss.SOFT_L1 if params.robust else kin.RobustLoss.LINEAR,
                                 translation_only=tonly)
        split.joint_kinds = {ds.joints[c]: k.value for c, k in result.kinds.items()}
        for subset in chains:
            kfit = result.fits[tuple(sorted(col[j] for j in subset))]
            split.kinematic[subset] = kfit
            cols = sorted(col[j] for j in subset)
            if len(test):
                pred = kin.predict(kfit, ds.actions[test][:, cols])
                split.kin_errors[subset] = sample_errors(pred, z_test, m_test, tonly)
            if correct and subset and params.kinds == "auto":
                cor = kin.fit_correction(kfit, ds.actions[train][:, cols], z_train, mask=m_train, grid=grid)
                split.corrected[subset] = cor
                if len(test):
                    pred = kin.predict_corrected(cor, ds.actions[test][:, cols])
                    split.cor_errors[subset] = sample_errors(pred, z_test, m_test, tonly)
        for subset, owners in long_chains.items():
            cols = sorted(col[j] for j in subset)
            kinds = [{**(joint_kinds or {}), **split.joint_kinds}.get(ds.joints[c], "revolute") for c in cols]
            kfit = chain.fit_chain_of(ds.actions[train][:, cols], z_train, owners=owners, kinds=kinds,
                                      sigma_t=sigma[0], sigma_r=sigma[1], mask=m_train, weights=weights,
                                      loss=kin.RobustLoss.SOFT_L1 if params.robust else kin.RobustLoss.LINEAR,
                                      translation_only=tonly, search=chain_search)
            split.kinematic[subset] = kfit
            if len(test):
                pred = kin.predict(kfit, ds.actions[test][:, cols])
                split.kin_errors[subset] = sample_errors(pred, z_test, m_test, tonly)
    return split, (m_train, m_test)


def _noise_from(errors: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray, np.ndarray]],
                subsets: list[tuple[str, ...]], pairs: np.ndarray, n_parts: int,
                robust: bool) -> tuple[float, float]:
    """Per-axis noise (m, rad) of a relative pose from the best candidate of every part (the noisiest
    part's), for the joint fits' loss scale; a generous default without held-out errors."""
    if not errors:
        return 0.01, math.radians(1.0)
    stats = {s: {CandidateKind.GP: summarise(*errors[s], robust=robust)} for s in subsets if s in errors}
    best_t, best_r = _best_per_part(stats, pairs, n_parts)
    finite_t, finite_r = np.isfinite(best_t[1:]), np.isfinite(best_r[1:])
    # one observation's per-axis sigma, times sqrt 2 for a relative pose of two observations
    to_axis = math.sqrt(2) / MEAN_NORM_PER_RMS / math.sqrt(3)
    return (max(float(np.max(best_t[1:][finite_t])) * to_axis, 1e-6) if finite_t.any() else 0.01,
            max(float(np.max(best_r[1:][finite_r])) * to_axis, 1e-6) if finite_r.any() else math.radians(1.0))


def _one_observation(pairs: np.ndarray) -> np.ndarray:
    """``(m,)`` factors that make a pair's error one observation's: a pair of two observed parts carries
    the noise of two observations (1 / sqrt 2), a pair with the camera (part 0, exact) that of one."""
    return np.where((pairs == 0).any(axis=1), 1.0, 1.0 / math.sqrt(2))


def _best_per_part(stats: dict[tuple[str, ...], dict[CandidateKind, Errors]], pairs: np.ndarray,
                   n_parts: int) -> tuple[np.ndarray, np.ndarray]:
    """Per part, the smallest held-out error of any candidate of a pair holding it, as the error of one
    observation: a pair of two observed parts carries the noise of two observations (divided by
    sqrt 2), a pair with the camera (part 0, exact) that of one."""
    best_t = np.full(n_parts, np.inf)
    best_r = np.full(n_parts, np.inf)
    scale = _one_observation(pairs)
    for per in stats.values():
        for errors in per.values():
            for k, (a, b) in enumerate(pairs):
                if np.isfinite(errors.translation[k]):
                    for p in (a, b):
                        best_t[p] = min(best_t[p], errors.translation[k] * scale[k])
                if np.isfinite(errors.rotation[k]):  # NaN: a translation-only model (b's orientation unseen)
                    for p in (a, b):
                        best_r[p] = min(best_r[p], errors.rotation[k] * scale[k])
    return best_t, best_r


# --- the candidate set ---------------------------------------------------------------------------
def fit_candidates(ds: Dataset, params: FitParams, *, grid: gp.GPGrid | None = None,
                   rows: tuple[np.ndarray, np.ndarray] | None = None) -> CandidateSet:
    """Fit and evaluate every candidate (module docstring); `rows` gives explicit (train, test) step
    indices (default: every `params.test_every`-th step held out, or `params.folds` folds)."""
    n = len(ds.steps)
    if rows is not None and params.folds:
        raise ConfigError("give explicit train/test rows or folds, not both")
    if rows is None:
        test = split_steps(n, params.test_every)
        train_rows, test_rows = np.flatnonzero(~test), np.flatnonzero(test)
    else:
        train_rows, test_rows = (np.asarray(r, dtype=np.intp) for r in rows)
    span = np.ptp(ds.actions, axis=0) if n else np.zeros(len(ds.joints))
    excited = tuple(j for j, s in zip(ds.joints, span) if s > params.excite_threshold)
    all_rows = np.arange(n)
    counted = all_rows if params.folds else train_rows
    out = CandidateSet(excited=excited, not_excited=tuple(j for j in ds.joints if j not in excited),
                       n_train=len(counted) if not params.folds else n, n_test=n if params.folds else len(test_rows),
                       folds=params.folds)
    counts = ds.seen[:, counted].sum(axis=1)
    out.rare_parts = {p: int(c) for p, c in zip(ds.parts, counts) if c < params.min_samples}
    all_pairs = [(i, j) for i in range(len(ds.parts)) for j in range(i + 1, len(ds.parts))]
    both = np.array([[ds.seen[a, counted] & ds.seen[b, counted]] for a, b in all_pairs], dtype=bool).reshape(
        len(all_pairs), len(counted))
    oriented = ds.oriented
    # a pair is fitted in the frame of a part whose orientation is observed: two position-only parts
    # are no candidate, and one is always the second part of its pair (a translation-only model)
    pairs = np.array([(a, b) if oriented[a] else (b, a) for (a, b), u in zip(all_pairs, both.sum(axis=1) >= 2)
                      if u and (oriented[a] or oriented[b])], dtype=np.intp).reshape(-1, 2)
    out.pairs = [(ds.parts[a], ds.parts[b]) for a, b in pairs]
    out.position_only = tuple(ds.position_only_parts)
    subsets = [s for c in range(min(params.max_complexity, len(excited)) + 1) for s in itertools.combinations(excited, c)]
    if params.kinds == "kinematic":
        subsets = [s for s in subsets if len(s) <= kin.MAX_CHAIN_JOINTS]
    base_subsets = set(subsets)
    fold_of = np.arange(n) % params.folds if params.folds else None

    def run(subsets_: list[tuple[str, ...]], chains: dict[tuple[str, ...], np.ndarray], kinds: dict[str, str],
            sigma: tuple[float, float] | None, correct: bool, search: bool = True
            ) -> tuple[_Split, np.ndarray, dict, dict, dict]:
        """Fit `subsets_` on the splits: the final split, its training mask and the held-out errors."""
        if fold_of is not None:
            held = [_fit_split(ds, params, subsets_, pairs, np.flatnonzero(fold_of != f), np.flatnonzero(fold_of == f),
                               grid, sigma, correct=correct, long_chains=chains, joint_kinds=kinds,
                               chain_search=search)[0]
                    for f in range(params.folds)]
            gp_e = {s: _combine([h.gp_errors[s] for h in held]) for s in held[0].gp_errors}
            kin_e = {s: _combine([h.kin_errors[s] for h in held]) for s in held[0].kin_errors}
            cor_e = {s: _combine([h.cor_errors[s] for h in held]) for s in held[0].cor_errors}
            sig = sigma or _noise_from(gp_e or kin_e, subsets_, pairs, len(ds.parts), params.robust)
            fin, (m_f, _) = _fit_split(ds, params, subsets_, pairs, all_rows, np.zeros(0, dtype=np.intp), grid, sig,
                                       correct=correct, long_chains=chains, joint_kinds=kinds, chain_search=search)
            return fin, m_f, gp_e, kin_e, cor_e
        fin, (m_f, _) = _fit_split(ds, params, subsets_, pairs, train_rows, test_rows, grid, sigma, long_chains=chains,
                                   joint_kinds=kinds, chain_search=search)
        return fin, m_f, fin.gp_errors, fin.kin_errors, {}

    final, m_fit, gp_err, kin_err, cor_err = run(subsets, {}, {}, None, True)
    fit_rows = all_rows if params.folds else train_rows
    out.corrected = dict(final.corrected) if params.folds else {}
    out.fits = {s: (fit, out.pairs) for s, fit in final.gp.items()}
    out.kinematic = dict(final.kinematic)
    out.joint_kinds = dict(final.joint_kinds)

    def summarise_all(subsets_: Sequence[tuple[str, ...]]) -> dict[tuple[str, ...], dict[CandidateKind, Errors]]:
        result: dict[tuple[str, ...], dict[CandidateKind, Errors]] = {}
        for subset in subsets_:
            per: dict[CandidateKind, Errors] = {}
            if subset in gp_err:
                per[CandidateKind.GP] = summarise(*gp_err[subset], robust=params.robust)
            if subset in kin_err:
                per[CandidateKind.KINEMATIC] = _unusable_is_nan(summarise(*kin_err[subset], robust=params.robust),
                                                                out.kinematic[subset])
            if subset in cor_err:
                per[CandidateKind.CORRECTED] = _unusable_is_nan(summarise(*cor_err[subset], robust=params.robust),
                                                                out.kinematic[subset])
            result[subset] = per
        return result

    # per candidate: the errors of each kind, then the choice
    z_fit = None
    stats = summarise_all(subsets)
    # serial chains for the parts that no candidate explains (`_long_chains`), fitted on the same splits
    long_chains: dict[tuple[str, ...], np.ndarray] = {}
    if params.kinds != "gp" and params.max_chain:
        weak = _weakly_explained(ds, pairs, fit_rows, stats, params.max_complexity) | set(
            needs_more_actions(ds, pairs, fit_rows, excited, params.max_complexity))
        explained = _explained_noise(stats, pairs, ds, params.robust, weak)
        noise = _sensor_noise(ds) or explained
        long_chains = _long_chains(ds, pairs, fit_rows, excited, params, weak,
                                   skip=_within_noise(stats, len(pairs), noise), sigma=noise or CHAIN_SIGMA)
        long_chains = {s: o for s, o in long_chains.items() if s not in base_subsets}
    chain_owner = {s: set(int(i) for i in owners) for s, owners in long_chains.items()}
    if long_chains:
        chain_subsets = list(long_chains)
        # the loss scale of the chains: the sensor's noise where extract gives it, else the noise the
        # parts that small candidates explain show, else a tight default (a weak model's error would
        # make every start look like it explains the part)
        sigma = noise or CHAIN_SIGMA
        # where small candidates explain other parts, a chain no start explains holds joints that do
        # not move its pair: no search for it (`chain.fit_chain`'s ``search``)
        more, _, more_gp, more_kin, _ = run(chain_subsets, long_chains, out.joint_kinds, sigma, False,
                                            search=explained is None)
        gp_err.update(more_gp)
        kin_err.update(more_kin)
        out.kinematic.update(more.kinematic)
        out.fits.update({s: (fit, out.pairs) for s, fit in more.gp.items()})
        subsets += chain_subsets
        stats.update(summarise_all(chain_subsets))
    out.needs_more_actions = needs_more_actions(ds, pairs, fit_rows, excited, params.max_complexity)
    for subset in long_chains:  # a part a chain explains needs no more actions
        for k in chain_owner[subset]:
            fit = out.kinematic[subset]
            if fit.usable[k]:
                for part in (ds.parts[pairs[k][0]], ds.parts[pairs[k][1]]):
                    out.needs_more_actions.pop(part, None)
    theta_t, theta_r = params.theta_t, params.theta_r
    auto_t, auto_r_or_none, out.sigma_estimate = _auto_thresholds(stats, pairs, ds.parts, ds.seen.sum(axis=1), params.robust,
                                                                  weak=set(out.needs_more_actions) | (
                                                                      _weakly_explained(ds, pairs, fit_rows, stats,
                                                                                        params.max_complexity)
                                                                      if params.max_chain else set()),
                                                                  refuse=params.theta_auto)
    auto_r = theta_r if auto_r_or_none is None else auto_r_or_none  # no orientation observed: nothing to judge
    if params.theta_auto:
        if not (auto_t >= MIN_AUTO_THETA_T and auto_r >= MIN_AUTO_THETA_R):
            estimate = f"{auto_t * 1e3:.2g} mm" + ("" if auto_r_or_none is None else
                                                   f" / {math.degrees(auto_r):.2g} deg")
            floor = f"{MIN_AUTO_THETA_T * 1e3:.1f} mm" + ("" if auto_r_or_none is None else
                                                          f" / {math.degrees(MIN_AUTO_THETA_R):.2f} deg")
            raise ConfigError(
                f"--theta auto cannot set thresholds: 3 sigma of the estimated noise is {estimate}, below {floor}: the "
                "observations carry no noise (a synthetic log recorded without --noise?); give the thresholds "
                "(--theta params --theta-t M --theta-r-deg D) or record with noise")
        theta_t, theta_r = auto_t, auto_r
    out.theta_t, out.theta_r = theta_t, theta_r

    # corrections where a GP beats the joints: fitted on the training rows, measured like the others
    if params.kinds == "auto" and not params.folds:
        z_fit, _ = pair_transforms(ds, pairs, fit_rows)
        z_test, m_test = pair_transforms(ds, pairs, test_rows)
        col = {j: k for k, j in enumerate(ds.joints)}
        for subset in subsets:
            per = stats[subset]
            if not subset or CandidateKind.GP not in per or CandidateKind.KINEMATIC not in per:
                continue
            s_gp = per[CandidateKind.GP].score(theta_t, theta_r)
            s_kin = per[CandidateKind.KINEMATIC].score(theta_t, theta_r)
            with np.errstate(invalid="ignore"):
                if not np.any(s_gp * (1 + params.prefer_simpler) < s_kin):
                    continue
            cols = sorted(col[j] for j in subset)
            cor = kin.fit_correction(out.kinematic[subset], ds.actions[fit_rows][:, cols], z_fit, mask=m_fit, grid=grid)
            out.corrected[subset] = cor
            if len(test_rows):
                pred = kin.predict_corrected(cor, ds.actions[test_rows][:, cols])
                c_err = summarise(*sample_errors(pred, z_test, m_test, translation_only_pairs(ds, pairs)),
                                  robust=params.robust)
                per[CandidateKind.CORRECTED] = _unusable_is_nan(c_err, out.kinematic[subset])

    n_rows_fit = m_fit.sum(axis=1)
    tonly = translation_only_pairs(ds, pairs)
    for subset in subsets:
        per = stats[subset]
        complexity = len(subset)
        scores = {kind: e.score(theta_t, theta_r) for kind, e in per.items()}
        for k, (a, b) in enumerate(pairs):
            if subset in chain_owner and k not in chain_owner[subset] and subset not in base_subsets:
                continue  # a long chain is a candidate of the pairs those actions move
            kind = _choose(scores, k, params.prefer_simpler)
            if kind is None:  # no kind has held-out samples: report the GP's (or the joints') NaN row
                kind = CandidateKind.GP if CandidateKind.GP in per else CandidateKind.KINEMATIC
            e = per[kind]
            et, er, eq6 = float(e.translation[k]), float(e.rotation[k]), float(e.eq6[k])
            usable = kind is CandidateKind.GP or bool(out.kinematic[subset].usable[k])
            valid = bool(et < theta_t and (er < theta_r or tonly[k]) and n_rows_fit[k] >= params.min_samples
                         and usable)
            log_q = math.log(1.0 / eq6) - complexity * math.log(1.0 / theta_t) if eq6 > 0 else math.inf
            out.rows.append({
                "part_a": ds.parts[a], "part_b": ds.parts[b], "actions": list(subset), "complexity": complexity,
                "kind": kind.value, "n_train": int(n_rows_fit[k]), "n_test": int(e.n_samples[k]),
                "error_t": et, "error_r": er, "error_eq6": eq6, "valid": valid, "log_q": log_q,
                "model_subset": ",".join(subset), "model_index": k, "translation_only": bool(tonly[k]),
                "alternatives": {kd.value: [float(v.translation[k]), float(v.rotation[k])] for kd, v in per.items()},
            })
    if params.dominance:
        _dominated(out.rows, theta_t, theta_r, params.dominance, params.min_samples)
    return out


#: a part whose best candidate's held-out error exceeds this fraction of the RMS spread of its
#: positions (in every pair holding it) is explained by none of them: it gets a serial chain
WEAK_FRACTION = 0.25
#: per-axis noise (m, rad) of a relative pose that serial chains are fitted at when extract gave no
#: per-pose uncertainty (a tight scale: the robust loss stays consistent, and restarts run until the
#: chain explains the data to within a few of it or stop improving)
CHAIN_SIGMA = (1e-3, math.radians(0.1))


def _explained_noise(stats: dict[tuple[str, ...], dict[CandidateKind, Errors]], pairs: np.ndarray, ds: Dataset,
                     robust: bool, weak: set[str]) -> tuple[float, float] | None:
    """Per-axis noise (m, rad) of a relative pose from the best held-out errors of the parts that
    some small candidate explains (not `weak`, as `_auto_thresholds` estimates it), or None if
    every part is weak or no orientation is observed. Without it a chain at the paper's noise (44 mm)
    is judged against `CHAIN_SIGMA`: no start explains it, and every random and peeled restart runs
    (a 200-step sturm6 fit took minutes instead of seconds)."""
    if not weak or all(p in weak for p in ds.parts[1:]):
        return None
    try:
        _, _, info = _auto_thresholds(stats, pairs, ds.parts, ds.seen.sum(axis=1), robust, weak=weak, refuse=True)
    except BodySchemaError:
        return None
    if info["rotation_rms_3d_rad"] is None:
        return None
    per_axis = math.sqrt(2 / 3)  # one observation's 3D RMS -> a relative pose's per-axis sigma
    return info["translation_rms_3d_m"] * per_axis, info["rotation_rms_3d_rad"] * per_axis


def _sensor_noise(ds: Dataset) -> tuple[float, float] | None:
    """Per-axis noise (m, rad) of a relative pose of two observations from extract's per-pose
    uncertainty (the median over the observed parts), or None where it is not known."""
    if ds.sigma is None:
        return None
    values = ds.sigma[1:][ds.seen[1:]]
    t = values[:, 0][np.isfinite(values[:, 0]) & (values[:, 0] > 0)]
    r = values[:, 1][np.isfinite(values[:, 1]) & (values[:, 1] > 0)]
    if not t.size:
        return None
    return (float(np.median(t)) * math.sqrt(2), float(np.median(r)) * math.sqrt(2) if r.size else CHAIN_SIGMA[1])


#: a pair whose positions spread over more than this (m) moves, when its observations' noise is unknown
MOVED_SPREAD = 0.02
#: a pair whose best error is within this factor of the noise the simple pairs show is explained
#: (`_weakly_explained`)
EXPLAINED_FACTOR = 2.0


def _weakly_explained(ds: Dataset, pairs: np.ndarray, rows: np.ndarray,
                      stats: dict[tuple[str, ...], dict[CandidateKind, Errors]],
                      max_actions: int | None = None) -> set[str]:
    """Parts that no candidate explains: in every pair holding them, the best held-out translation
    error is above `WEAK_FRACTION` of the RMS spread of the pair's translations on `rows` (a model of
    the right actions predicts far inside the motion it explains; the first-order motion test,
    `needs_more_actions`, can miss this: on 120 Panda flange poses it finds two of the seven joints).

    Where the noise is as large as the motion (the paper's 44 mm against a limb's offset of a few
    centimetres) every pair's spread is mostly noise and its true model's error is most of it: every
    part of sturm6, its static base too, looked weakly explained, and a chain of all six joints was
    fitted to every camera pair (90 s of a 100-step learning). So with `max_actions`, a pair is
    explained, whatever its spread, when its best error (as one observation's: a pair of two observed
    parts carries sqrt 2 of the noise) is within `EXPLAINED_FACTOR` of the smallest such error of the
    other pairs that the motion test finds moved by at most `max_actions` actions (their best errors are
    the noise). A data set of one pair, or where no other pair is that simple (two hands behind ten
    joints each), has no such reference."""
    if not len(pairs):
        return set()
    z, mask = pair_transforms(ds, pairs, rows)
    t = np.where(mask[..., None], z[..., :3, 3], np.nan)
    spread = np.sqrt(np.nanmean(np.sum((t - np.nanmean(t, axis=1, keepdims=True)) ** 2, axis=-1), axis=1))
    best = np.full(len(pairs), np.inf)
    for per in stats.values():
        for e in per.values():
            best = np.fmin(best, np.where(np.isfinite(e.translation), e.translation, np.inf))
    weak_pair = np.isfinite(spread) & (best > WEAK_FRACTION * spread)
    if weak_pair.any() and max_actions is not None and len(pairs) > 1:
        col = {j: k for k, j in enumerate(ds.joints)}
        span = np.ptp(ds.actions[rows], axis=0) if len(rows) else np.zeros(len(ds.joints))
        cols = [col[j] for j, sp in zip(ds.joints, span) if sp > 0]
        moves, decided = kin.moving_actions(ds.actions[rows][:, cols], z, mask=mask,
                                            translation_only=translation_only_pairs(ds, pairs))
        simple = decided & (moves.sum(axis=0) <= max_actions) & np.isfinite(best)
        one = best * _one_observation(pairs)
        for w in np.flatnonzero(weak_pair).tolist():
            others = one[simple & (np.arange(len(pairs)) != w)]
            if others.size and one[w] <= EXPLAINED_FACTOR * float(others.min()):
                weak_pair[w] = False
    if weak_pair.any():
        # a pair that nothing moves (a part fixed to the camera) has only noise to spread: it moves if
        # the motion test says so, or if it spreads over more than ten times its observations' noise
        # (`ds.sigma`), or, with no noise known, over more than `MOVED_SPREAD` (the first-order test
        # misses wide motions: a UR5's flange behind six joints of +-170 degrees)
        col = {j: k for k, j in enumerate(ds.joints)}
        span = np.ptp(ds.actions[rows], axis=0) if len(rows) else np.zeros(len(ds.joints))
        cols = [col[j] for j, sp in zip(ds.joints, span) if sp > 0]
        idx = np.flatnonzero(weak_pair)
        moves, decided = kin.moving_actions(ds.actions[rows][:, cols], z[idx], mask=mask[idx],
                                            translation_only=translation_only_pairs(ds, pairs)[idx])
        floor = np.full(idx.size, MOVED_SPREAD)
        if ds.sigma is not None:
            var = ds.sigma[pairs[idx, 0]][:, rows, 0] ** 2 + ds.sigma[pairs[idx, 1]][:, rows, 0] ** 2
            with warnings.catch_warnings():  # a pair without any known uncertainty: NaN, the default floor
                warnings.simplefilter("ignore", RuntimeWarning)
                noise = np.sqrt(np.nanmedian(np.where(mask[idx], var, np.nan), axis=1))
            floor = np.where(np.isfinite(noise) & (noise > 0), 10.0 * noise, floor)
        weak_pair[idx] = (decided & moves.any(axis=0)) | (spread[idx] > floor)
    explained: set[int] = set()
    holding: set[int] = set()
    for k, (a, b) in enumerate(pairs):
        for part in (int(a), int(b)):
            holding.add(part)
            if not weak_pair[k] and np.isfinite(best[k]):
                explained.add(part)
    return {ds.parts[p] for p in holding - explained if p != 0}


def _within_noise(stats: dict[tuple[str, ...], dict[CandidateKind, Errors]], n_pairs: int,
                  noise: tuple[float, float] | None) -> np.ndarray:
    """``(n_pairs,)`` bool: pairs whose best held-out translation error is within three times the
    per-axis relative-pose `noise` (as a mean 3D norm: 1.596 sigma): a small candidate already
    explains them, and no chain is fitted for them (at the paper's 44 mm a short limb's spread is
    mostly noise, so its part looks weakly explained; a chain of every joint cannot fit a pair that
    some of them do not move, and its restarts cost minutes). None: no pair is skipped."""
    if noise is None or not n_pairs:
        return np.zeros(n_pairs, dtype=bool)
    best = np.full(n_pairs, np.inf)
    for per in stats.values():
        for e in per.values():
            best = np.fmin(best, np.where(np.isfinite(e.translation), e.translation, np.inf))
    return best <= 3.0 * (MEAN_NORM_PER_RMS * math.sqrt(3)) * noise[0]


def _long_chains(ds: Dataset, pairs: np.ndarray, rows: np.ndarray, excited: Sequence[str], params: FitParams,
                 parts: set[str], skip: np.ndarray | None = None,
                 sigma: tuple[float, float] = CHAIN_SIGMA) -> dict[tuple[str, ...], np.ndarray]:
    """Serial-chain candidates for `parts`, the parts that no candidate of at most
    ``max_complexity`` actions explains (`needs_more_actions`, `_weakly_explained`); subset -> the
    pairs it is a candidate of.

    The chain of such a pair holds every excited action, up to `FitParams.max_chain` of them (the
    first-order motion test misses joints deep in a chain of wide motions: on 150 Panda flange poses
    it finds joints 2, 4 and 6 of 7, so it cannot choose the chain's joints), unless the joints the
    test finds, grown by incremental joint addition (`pipeline.learn.kinematic.chain.grow_chain`),
    explain the pair (the other arm's joints do not move a torso's hand, and no chain of unit-scale
    joints holding them fits it); with more excited actions than `FitParams.max_chain`, that grown
    chain whether it explains the pair or not. ``sigma``: the per-axis noise (m, rad) the
    chains are fitted at. One subset per pair and none for the parts that
    smaller candidates explain, so many candidate joints cost one chain per such pair, not a
    combinatorial search; none for a pair of two such parts other than the observer (they are reached
    through its pairs). ``skip``: pairs a small candidate explains within the noise
    (`_within_noise`), left without a chain."""
    if not parts or params.max_complexity >= len(excited) or not len(pairs):
        return {}
    col = {j: k for k, j in enumerate(ds.joints)}
    cols = [col[j] for j in excited]
    z, mask = pair_transforms(ds, pairs, rows)
    tonly = translation_only_pairs(ds, pairs)
    # a pair of two weak parts needs no chain of its own: each is reached through the observer's pair
    # (or an explained part's), and on noisy data every part can be weak (28 pairs of sturm6)
    holding = [k for k, (a, b) in enumerate(pairs) if (ds.parts[a] in parts or ds.parts[b] in parts)
               and (a == 0 or b == 0 or not (ds.parts[a] in parts and ds.parts[b] in parts))
               and not (skip is not None and skip[k])]
    if not holding:
        return {}
    moves, decided = kin.moving_actions(ds.actions[rows][:, cols], z[holding], mask=mask[holding],
                                        translation_only=tonly[holding])
    out: dict[tuple[str, ...], list[int]] = {}
    x = ds.actions[rows][:, cols]
    for h, k in enumerate(holding):
        found = [i for i, moved in enumerate(moves[:, h]) if moved]
        if len(excited) <= params.max_chain:
            movers = tuple(excited)
            if decided[h] and found and len(found) < len(excited):
                # some excited actions may not move the pair (the other arm of a torso): the chain of
                # the joints incremental addition finds, alone if it explains the pair
                grown = chain.grow_chain(x, z[k], start=found, mask=mask[k], translation_only=bool(tonly[k]),
                                         max_joints=params.max_chain, sigma=sigma, search=False)
                if grown.explained:
                    movers = tuple(excited[i] for i in grown.columns)
        elif not decided[h] or not found:
            continue
        else:
            grown = chain.grow_chain(x, z[k], start=found, mask=mask[k], translation_only=bool(tonly[k]),
                                     max_joints=params.max_chain, sigma=sigma)
            movers = tuple(excited[i] for i in grown.columns)
        if params.max_complexity < len(movers) <= params.max_chain:
            out.setdefault(movers, []).append(k)
    return {s: np.array(v, dtype=np.intp) for s, v in out.items()}


def needs_more_actions(ds: Dataset, pairs: np.ndarray, rows: np.ndarray, excited: Sequence[str],
                       max_complexity: int) -> dict[str, tuple[str, ...]]:
    """Parts that no candidate of at most `max_complexity` actions can explain: every pair holding
    the part is moved by more actions than that (`pipeline.learn.kinematic.moving_actions`, from the
    data alone: with `--theta auto` a model that misses an action would otherwise set the noise
    estimate, and so its own threshold). Part -> the fewest actions that move one of its pairs. A part
    with a pair seen together too rarely to tell gets no verdict (that pair might be the simple one)."""
    if max_complexity >= len(excited) or not len(pairs):
        return {}
    col = {j: k for k, j in enumerate(ds.joints)}
    cols = [col[j] for j in excited]
    z, mask = pair_transforms(ds, pairs, rows)
    moves, decided = kin.moving_actions(ds.actions[rows][:, cols], z, mask=mask,
                                        translation_only=translation_only_pairs(ds, pairs))  # (len(excited), m)
    fewest: dict[int, tuple[str, ...]] = {}
    undecided: set[int] = set()
    for k, (a, b) in enumerate(pairs):
        if not decided[k]:  # seen together too rarely to tell: no verdict on either part
            undecided |= {int(a), int(b)}
            continue
        movers = tuple(j for j, moved in zip(excited, moves[:, k]) if moved)
        for p in (int(a), int(b)):
            if p not in fewest or len(movers) < len(fewest[p]):
                fewest[p] = movers
    return {ds.parts[p]: m for p, m in sorted(fewest.items())
            if p != 0 and p not in undecided and len(m) > max_complexity}


def _dominated(rows: list[dict[str, Any]], theta_t: float, theta_r: float, ratio: float, min_test: int) -> None:
    """Mark candidates not valid that a valid candidate of the same pair with one more action beats by
    `ratio` in held-out score (`FitParams.dominance`): the simpler one misses a joint. Only candidates
    with at least `min_test` held-out samples are compared: on one or two samples (a pair of parts
    seen together rarely) a ratio of errors is noise, and the simpler model keeps its verdict."""
    by_pair: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        by_pair.setdefault((r["part_a"], r["part_b"]), []).append(r)
    for group in by_pair.values():
        valid = [(r, set(r["actions"]), np.array([r["error_t"] / theta_t, _rotation_ratio(r["error_r"], theta_r)]))
                 for r in group if r["valid"] and r["n_test"] >= min_test]
        for r, acts, s in valid:
            for _, other_acts, other_s in valid:
                if len(other_acts) == len(acts) + 1 and acts < other_acts and _beats(other_s, s, ratio):
                    r["valid"] = False
                    break


def _beats(better: np.ndarray, simpler: np.ndarray, ratio: float) -> bool:
    """Whether held-out scores `better` (translation, rotation; in thresholds) beat `simpler`'s by
    `ratio`: in their sum, or in one of them while the other is no more than `DOMINANCE_SLACK` worse
    (a missing joint that moves a part's orientation more than its origin shows in rotation alone)."""
    if float(simpler.sum()) <= _SCORE_FLOOR:
        return False
    if float(better.sum()) * ratio < float(simpler.sum()):
        return True
    for k in (0, 1):
        other = 1 - k
        if simpler[k] > _SCORE_FLOOR and better[k] * ratio < simpler[k] \
                and better[other] <= simpler[other] * DOMINANCE_SLACK:
            return True
    return False


#: how much worse in its other component a candidate that beats a simpler one in one component may be
DOMINANCE_SLACK = 1.1


#: held-out scores below this (errors a millionth of the thresholds) are round-off: noise-free data
_SCORE_FLOOR = 1e-6


def _rotation_ratio(error_r: float, theta_r: float) -> float:
    """A candidate's rotational share of its score; 0 for a translation-only one (error NaN)."""
    return 0.0 if math.isnan(error_r) else error_r / theta_r


def _unusable_is_nan(errors: Errors, fit: kin.KinematicFit) -> Errors:
    """A joint model that is not usable (it predicts its rigid mean) is no candidate of its subset."""
    bad = ~fit.usable if fit.n_actions else np.zeros(fit.n_models, dtype=bool)
    return Errors(np.where(bad, np.nan, errors.translation), np.where(bad, np.nan, errors.rotation),
                  np.where(bad, np.nan, errors.eq6), errors.n_samples)


def _choose(scores: dict[CandidateKind, np.ndarray], k: int, prefer_simpler: float) -> CandidateKind | None:
    """The simplest kind whose score is within `prefer_simpler` of the best one (module docstring)."""
    finite = {kind: float(s[k]) for kind, s in scores.items() if math.isfinite(float(s[k]))}
    if not finite:
        return None
    best = min(finite.values())
    for kind in CandidateKind:  # simplest first
        if kind in finite and finite[kind] <= best * (1 + prefer_simpler):
            return kind
    return None


def _auto_thresholds(stats: dict[tuple[str, ...], dict[CandidateKind, Errors]], pairs: np.ndarray,
                     parts: tuple[str, ...], seen_steps: np.ndarray, robust: bool, *, weak: set[str] | None = None,
                     refuse: bool = True) -> tuple[float, float | None, dict[str, Any]]:
    """theta = 3 sigma, with sigma from the best model of every part but the rarely seen ones: those
    seen in fewer than `RARE_PART_FRACTION` of the steps the median part is (``seen_steps``, per part
    with the camera first; ``left_out`` names them).

    Whatever else is true, the best candidate of each part explains its motion, so its held-out
    error is the observation noise of the relative pose; sigma is taken from the noisiest part.
    The held-out translational error is the mean norm of a 3D Gaussian error (or its robust
    estimate, `summarise`): 1.596 sigma per axis, i.e. 0.921 of the 3D RMS. A relative pose of two
    observed parts carries sqrt(2) times the noise of one, a pair with the camera (exact) that of
    one; theta is 3 sigma of one observation (the paper's sensor model), sigma as a 3D RMS.
    ``mean_best_error_*`` reports the noisiest part's best error as that of a pair of observations. A
    noise-free data set (simulation without noise) gives thresholds below `MIN_AUTO_THETA_T` /
    `MIN_AUTO_THETA_R`, which `fit_candidates` refuses. The rotation is estimated from the parts
    whose orientation is observed (None without any: the rotation threshold then judges nothing).

    ``weak``: parts that no candidate can explain (every pair holding them is moved by more actions
    than any candidate has, `needs_more_actions`): their best error is a weak model's, not the
    noise, and taking it would raise the thresholds until a weak model passes (a Panda flange behind
    seven joints: 594 mm held out with a rigid model chosen). They are left out (``weak_left_out``);
    if every part is weak, the noise cannot be estimated and this raises `ConfigError` (with
    ``refuse``; otherwise the weak parts are counted: the estimate is then only reported).
    """
    best_t, best_r = _best_per_part(stats, pairs, len(parts))
    finite = np.isfinite(best_t[1:])
    if not finite.any():
        raise BodySchemaError("cannot estimate the observation noise: no candidate has held-out samples "
                              "(too few steps, or no two parts seen together)")
    # a part seen far more rarely than the others is mostly hidden: its few poses are of markers
    # peeking out, and its best model is trained on a few rows; its error is not the noise (one such
    # part made the thresholds 78-336 mm / 34-83 deg instead of about 28 mm / 5 deg)
    counted = seen_steps[1:] >= RARE_PART_FRACTION * np.median(seen_steps[1:])
    left_out = [parts[1 + i] for i in np.flatnonzero(finite & ~counted)]
    if not (finite & counted).any():
        counted, left_out = np.ones_like(counted), []
    strong = np.array([p not in (weak or set()) for p in parts[1:]], dtype=bool)
    weak_left_out = [parts[1 + i] for i in np.flatnonzero(finite & counted & ~strong)]
    if not (finite & counted & strong).any() and not refuse:  # a report of the estimate only
        strong, weak_left_out = np.ones_like(strong), []
    elif not (finite & counted & strong).any():
        raise NoiseEstimateError("--theta auto cannot estimate the noise: every part is moved by more actions than any "
                          f"candidate has ({', '.join(weak_left_out)}), and a weak model's error is not the noise; allow "
                          "serial chains (--max-chain), raise --max-complexity, or give the thresholds (--theta params "
                          "--theta-t M --theta-r-deg D)")
    counted = counted & strong
    # the worst part's best model: noise differs between parts (marker size, distance, how a single
    # marker is seen), and one global threshold must admit every part's true model
    mean_t = float(np.max(best_t[1:][finite & counted]))
    finite_r = np.isfinite(best_r[1:]) & counted
    mean_r = float(np.max(best_r[1:][finite_r])) if finite_r.any() else None
    # (the errors are already those of one observation: a relative pose of two carries sqrt 2 more)
    sigma_t = mean_t / MEAN_NORM_PER_RMS
    sigma_r = None if mean_r is None else mean_r / MEAN_NORM_PER_RMS
    return 3 * sigma_t, None if sigma_r is None else 3 * sigma_r, {
        "translation_rms_3d_m": sigma_t, "rotation_rms_3d_rad": sigma_r, "mean_best_error_t_m": mean_t * math.sqrt(2),
        "mean_best_error_r_rad": None if mean_r is None else mean_r * math.sqrt(2), "left_out": left_out,
        "weak_left_out": weak_left_out}


# --- cross-validated errors of chosen models -----------------------------------------------------
@dataclass(frozen=True)
class ChosenModel:
    """A chosen candidate to cross-validate: its pair (fitted as Z_a->b), actions and kind."""

    part_a: str
    part_b: str
    actions: tuple[str, ...]
    kind: CandidateKind


def cross_validated_errors(ds: Dataset, params: FitParams, models: Sequence[ChosenModel], *, folds: int,
                           sigma: tuple[float, float]) -> list[Errors | None]:
    """Held-out errors of each of `models` by `folds`-fold cross-validation over every step of `ds`
    (each step held out once; the statistic of `summarise`), or None where a model cannot be refitted
    this way (a long chain, a pair seen together on too few steps).

    A chosen model's held-out error is the noise of its pair plus what the model misses. One split
    holds out a fifth of the steps: at the detector's 100 learning steps about 19 samples, whose mean
    error is off by about 10 % (the scatter of a 3D error's norm over sqrt 19). The monitor's
    sequential test needs the noise better than that (a variance 30 % low sets off false alarms), and
    k-fold gives every learning step as a held-out sample. `sigma`: the joint fits' per-axis
    relative-pose noise (m, rad)."""
    index = {p: i for i, p in enumerate(ds.parts)}
    fold_of = np.arange(len(ds.steps)) % folds
    out: list[Errors | None] = []
    for model in models:
        subset = tuple(j for j in ds.joints if j in model.actions)
        if len(subset) != len(model.actions) or len(subset) > kin.MAX_CHAIN_JOINTS \
                or model.part_a not in index or model.part_b not in index:
            out.append(None)
            continue
        pairs = np.array([[index[model.part_a], index[model.part_b]]], dtype=np.intp)
        kinds = "gp" if model.kind is CandidateKind.GP else "kinematic" if model.kind is CandidateKind.KINEMATIC \
            else "auto"
        p = dataclasses.replace(params, kinds=kinds)
        held = [_fit_split(ds, p, [subset], pairs, np.flatnonzero(fold_of != f), np.flatnonzero(fold_of == f),
                           None, sigma, correct=model.kind is CandidateKind.CORRECTED)[0] for f in range(folds)]
        per_kind = {CandidateKind.GP: [h.gp_errors for h in held], CandidateKind.KINEMATIC: [h.kin_errors for h in held],
                    CandidateKind.CORRECTED: [h.cor_errors for h in held]}[model.kind]
        if model.kind is not CandidateKind.GP:  # a joint fit that is not usable predicts its rigid mean
            per_kind = [e for e, h in zip(per_kind, held) if subset in h.kinematic and bool(h.kinematic[subset].usable[0])]
        if not per_kind or any(subset not in e for e in per_kind):
            out.append(None)
            continue
        errors = summarise(*_combine([e[subset] for e in per_kind]), robust=params.robust)
        out.append(errors if int(errors.n_samples[0]) >= 2 * folds else None)
    return out
