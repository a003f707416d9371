"""Batched Gaussian-process local models (Sturm, Plagemann, Burgard, section 3.1).

A local model maps the requested angles of an action subset ``A`` (inputs ``(n, |A|)``, radians) to
the 12-vector of a relative transform between two body parts: the rotation entries row-major, then
the translation in metres (`vector_from_transform`). Each of the 12 outputs is centred on its
training mean and gets a zero-mean GP prior; all 12 share one kernel::

    y_o(x) = mean_o + f_o(x) + eps,   f_o ~ GP(0, c R_l),   eps ~ N(0, c lambda)
    R_l(x, x') = exp(-|x - x'|^2 / (2 l^2))

The length scale ``l`` is isotropic in the units of the inputs (radians), not in standardised
units: a revolute joint turns a transform sinusoidally in its angle whatever range the babbling
covered, so radians are the natural scale, and a length scale that does not depend on the rows used
keeps a model fitted on masked rows identical to one fitted on those rows alone. (Give a prismatic
joint's input in comparable units.) An irrelevant input needs no per-dimension length scale: that
is the smaller action subset, which is fitted as a model of its own.

Complexity layer 0 (no inputs) is the rigid model: the prediction is the mean 12-vector, whose
rotation part projected by SVD is the chordal mean rotation (`transform_from_vector`).

Why it is fast: ``K = c (R_l + lambda I)``, so one eigendecomposition ``R_l = Q diag(s) Q^T`` per
length scale gives, for every noise ratio ``lambda`` and every output, ``y^T (R_l + lambda I)^-1 y``
and ``log det`` in O(n); the amplitude ``c`` maximises the likelihood in closed form. All models of
one action subset share ``R_l`` (it depends on the inputs only, not on the pair of parts), so each
model picks its own ``(l, lambda)`` by its own marginal likelihood while sharing the O(n^3) work.

Missing observations: a model uses only the rows ``M`` at which both its parts were seen. Its exact
likelihood still comes from the shared eigendecomposition, corrected for the few dropped rows ``D``
by a Schur complement (``det K_MM = det K det [K^-1]_DD``) or, where ``R_l`` has low numerical rank,
by Woodbury in the space of its leading eigenvectors (`_ClusterData`); models with the same mask
share these corrections, and a mask that drops most rows gets an eigendecomposition of its own.
That costs a small factorisation per model and noise ratio, so missing rows make the batch several
times slower than complete data (benchmarks/bench_gp.py prints both).
"""
from __future__ import annotations

from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from threadpoolctl import ThreadpoolController

from pipeline.errors import BodySchemaError, ConfigError
from pipeline.transforms import (
    geodesic_angle,
    project_to_rotation,
)

N_OUTPUTS = 12
"""Components of a transform vector: 9 rotation entries (row-major), then 3 translation (metres)."""

DEFAULT_LENGTH_SCALES: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
"""Isotropic SE length scales (radians). Validity verdicts and held-out errors of a 7-DOF candidate
set did not change with a grid twice as fine in both directions (benchmarks/bench_gp.py)."""

DEFAULT_NOISE_RATIOS: tuple[float, ...] = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0)
"""Noise-to-signal variance ratios ``lambda``. Sub-millimetre data (a calibration positioner's) wants
about 1e-8: a grid that stops at 1e-6 pushes the length scale down and ruins extrapolation
(benchmarks/bench_kinematic.py measures both)."""

# A model whose mask drops more than this fraction of its cluster's rows gets its own
# eigendecomposition: the Schur correction costs O(|D|^2 n) per grid point, the eigendecomposition
# O(n^3) per length scale.
_MAX_DROPPED_FRACTION = 0.5
# Eigenvalues of R below this fraction of the largest are at the round-off level of the
# eigendecomposition; they count as zero (their eigenvectors drop out of the per-model algebra).
_EIGEN_FLOOR = 1e-14
# Stacked small factorisations per numpy call: larger stacks fall out of cache.
_MAX_FACTORS_PER_CALL = 400
_LOG_2PI = float(np.log(2.0 * np.pi))
_TINY = 1e-300


class InsufficientDataError(BodySchemaError):
    """A local model has too few training rows (its two parts were seen together too rarely)."""


@dataclass(frozen=True)
class GPGrid:
    """Hyperparameter grid searched by marginal likelihood; the amplitude is found in closed form.

    ``length_scales`` are isotropic SE length scales in the units of the inputs (radians);
    ``noise_ratios`` are ``lambda = noise variance / signal amplitude``.
    """

    length_scales: tuple[float, ...] = DEFAULT_LENGTH_SCALES
    noise_ratios: tuple[float, ...] = DEFAULT_NOISE_RATIOS

    def __post_init__(self) -> None:
        for name in ("length_scales", "noise_ratios"):
            values = tuple(float(v) for v in np.atleast_1d(np.asarray(getattr(self, name), dtype=float)))
            if not values:
                raise ConfigError(f"GPGrid.{name} is empty; give at least one positive value")
            bad = [v for v in values if not (np.isfinite(v) and v > 0.0)]
            if bad:
                raise ConfigError(f"GPGrid.{name} must be finite and > 0; got {bad[0]!r}")
            object.__setattr__(self, name, values)


@dataclass(frozen=True)
class BatchFit:
    """Local models of one action subset fitted together (``m`` models, ``n`` training steps).

    Arrays over steps cover all ``n`` rows given to `fit_batch`; a model uses the rows of its
    ``mask`` only (its ``weights`` are 0 elsewhere). For the rigid model (no inputs)
    ``length_scale`` and ``noise_ratio`` are ``inf``, ``amplitude`` is 0 and ``weights`` are the
    centred targets.
    """

    inputs: np.ndarray
    """``(n, d)`` training inputs (radians), shared by all models."""
    mask: np.ndarray
    """``(m, n)`` bool, rows used by each model."""
    target_mean: np.ndarray
    """``(m, 12)`` training mean of each output (the rigid model's prediction)."""
    weights: np.ndarray
    """``(m, n, 12)`` ``(R_l + lambda I)^-1 (y - mean)`` on each model's rows."""
    length_scale: np.ndarray
    """``(m,)`` chosen length scale (radians)."""
    noise_ratio: np.ndarray
    """``(m,)`` chosen ``lambda``."""
    amplitude: np.ndarray
    """``(m,)`` signal variance ``c`` (units of the outputs squared)."""
    noise_variance: np.ndarray
    """``(m,)`` observation noise variance ``c * lambda`` (rigid: the residual variance)."""
    log_marginal_likelihood: np.ndarray
    """``(m,)`` log marginal likelihood of the 12 centred outputs at the chosen point."""
    lml_grid: np.ndarray
    """``(m, n_length_scales, n_noise_ratios)`` log marginal likelihood at every grid point
    (amplitude maximised); ``(m, 0, 0)`` for the rigid model."""
    grid: GPGrid = field(default_factory=GPGrid)

    @property
    def n_models(self) -> int:
        return int(self.mask.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self.inputs.shape[1])

    @property
    def is_rigid(self) -> bool:
        """Complexity layer 0: no action inputs, the prediction is the mean transform."""
        return self.n_inputs == 0

    @property
    def n_rows(self) -> np.ndarray:
        """``(m,)`` number of training rows of each model."""
        return self.mask.sum(axis=1)


@dataclass(frozen=True)
class HeldOutErrors:
    """Prediction errors of ``m`` models averaged over their test samples (NaN if none).

    ``translation``: metres, Euclidean norm of the translation difference. ``rotation``: radians,
    geodesic angle between the SVD-projected predicted rotation and the observed one. ``eq6``: the
    paper's Eq. 6, ``1/12 * sqrt(sum of the 12 squared component differences)`` of the raw mean.
    """

    translation: np.ndarray
    rotation: np.ndarray
    eq6: np.ndarray
    n_samples: np.ndarray

    def is_valid(self, *, max_translation: float, max_rotation: float) -> np.ndarray:
        """``(m,)`` bool: translational error below ``max_translation`` (m) and rotational error
        below ``max_rotation`` (rad); models without test samples are not valid."""
        with np.errstate(invalid="ignore"):
            return (self.translation < max_translation) & (self.rotation < max_rotation)


# ---------------------------------------------------------------------------------------------
# fitting

_controller: ThreadpoolController | None = None


@contextmanager
def single_blas_thread() -> Iterator[None]:
    """Run BLAS/LAPACK on one thread: many small factorisations lose to thread start-up and to
    numpy's and scipy's OpenBLAS oversubscribing the cores."""
    global _controller
    if _controller is None:
        _controller = ThreadpoolController()
    with _controller.limit(limits=1, user_api="blas"):
        yield


def fit_batch(X: Any, Y: Any, *, mask: Any = None, grid: GPGrid | None = None,
              n_threads: int = 1) -> BatchFit:
    """Fit ``m`` local models that share the inputs of one action subset.

    ``X``: ``(n, d)`` requested joint angles (radians) at the training steps, ``d = |A|`` (0 for
    the rigid model). ``Y``: ``(m, n, 12)`` target transform vectors of ``m`` models (pairs of
    parts); entries off a model's mask are ignored (may be NaN). ``mask``: ``(m, n)`` bool, the
    steps at which both parts of the model were observed (default: all). Each model picks its own
    ``(length scale, noise ratio)`` from ``grid`` by its log marginal likelihood summed over the 12
    outputs. ``n_threads``: length scales evaluated in parallel threads, each with single-threaded
    BLAS; the result does not depend on it (much of the work holds the GIL: two threads gained
    about 1.2x on two cores). Raises `InsufficientDataError` if a model has fewer than 2 rows.
    """
    grid = GPGrid() if grid is None else grid
    if n_threads < 1:
        raise ValueError(f"n_threads must be >= 1; got {n_threads}")
    x = np.asarray(X, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"X must be (n, d) inputs; got shape {x.shape}")
    y = np.asarray(Y, dtype=np.float64)
    n = x.shape[0]
    if y.ndim != 3 or y.shape[1:] != (n, N_OUTPUTS):
        raise ValueError(f"Y must be (m, {n}, {N_OUTPUTS}) targets for X of {n} rows; got shape {y.shape}")
    m = y.shape[0]
    if mask is None:
        mask_arr = np.ones((m, n), dtype=bool)
    else:
        mask_arr = np.asarray(mask, dtype=bool)
        if mask_arr.shape != (m, n):
            raise ValueError(f"mask must be ({m}, {n}) for Y of shape {y.shape}; got shape {mask_arr.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("X has non-finite entries; inputs are requested joint angles and always known")
    if not np.all(np.isfinite(y[mask_arr])):
        bad = sorted({int(i) for i in np.nonzero(~np.isfinite(y).all(axis=2) & mask_arr)[0]})
        raise ValueError(f"Y has non-finite entries on the rows of models {bad[:5]}; mask those rows out")
    n_rows = mask_arr.sum(axis=1)
    few = np.flatnonzero(n_rows < 2)
    if few.size:
        listed = ", ".join(f"model {i} ({n_rows[i]} rows)" for i in few[:5])
        raise InsufficientDataError(
            f"{few.size} local model(s) have fewer than 2 training rows: {listed}; "
            "drop part pairs that are seen together less than twice")

    y0 = np.where(mask_arr[..., None], y, 0.0)
    target_mean = y0.sum(axis=1) / n_rows[:, None]
    centred = np.where(mask_arr[..., None], y0 - target_mean[:, None, :], 0.0)

    with single_blas_thread():
        if x.shape[1] == 0:
            return _fit_rigid(x, mask_arr, target_mean, centred, grid)
        return _fit_gp(x, mask_arr, target_mean, centred, grid, n_threads)


def _fit_rigid(x: np.ndarray, mask: np.ndarray, target_mean: np.ndarray, centred: np.ndarray,
               grid: GPGrid) -> BatchFit:
    m, n = mask.shape
    n_rows = mask.sum(axis=1)
    sigma2 = np.maximum((centred**2).sum(axis=(1, 2)) / (N_OUTPUTS * n_rows), _TINY)
    lml = -0.5 * N_OUTPUTS * n_rows * (1.0 + _LOG_2PI + np.log(sigma2))
    return BatchFit(inputs=x, mask=mask, target_mean=target_mean, weights=centred,
                    length_scale=np.full(m, np.inf), noise_ratio=np.full(m, np.inf), amplitude=np.zeros(m),
                    noise_variance=sigma2, log_marginal_likelihood=lml, lml_grid=np.zeros((m, 0, 0)), grid=grid)


def _fit_gp(x: np.ndarray, mask: np.ndarray, target_mean: np.ndarray, centred: np.ndarray,
            grid: GPGrid, n_threads: int) -> BatchFit:
    m, n = mask.shape
    n_ls, n_lam = len(grid.length_scales), len(grid.noise_ratios)
    weights = np.zeros((m, n, N_OUTPUTS))
    lml_grid = np.empty((m, n_ls, n_lam))
    masks, group_of_model = np.unique(mask, axis=0, return_inverse=True)
    group_of_model = group_of_model.reshape(-1)
    for rows, groups in _clusters(masks):
        models = np.flatnonzero(np.isin(group_of_model, groups))
        local_group = np.searchsorted(groups, group_of_model[models])
        cluster_weights, lml_grid[models] = _fit_cluster(
            x[rows], centred[np.ix_(models, rows)], masks[np.ix_(groups, rows)], local_group, grid, n_threads)
        weights[np.ix_(models, rows)] = cluster_weights

    best = lml_grid.reshape(m, -1).argmax(axis=1)
    a_best, j_best = np.unravel_index(best, (n_ls, n_lam))
    noise_ratio = np.asarray(grid.noise_ratios)[j_best]
    quad = np.einsum("mno,mno->m", centred, weights)
    amplitude = np.maximum(quad, _TINY) / (N_OUTPUTS * mask.sum(axis=1))
    return BatchFit(inputs=x, mask=mask, target_mean=target_mean, weights=weights,
                    length_scale=np.asarray(grid.length_scales)[a_best], noise_ratio=noise_ratio,
                    amplitude=amplitude, noise_variance=amplitude * noise_ratio,
                    log_marginal_likelihood=lml_grid.reshape(m, -1)[np.arange(m), best], lml_grid=lml_grid,
                    grid=grid)


def _clusters(masks: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Split distinct row masks ``(g, n)`` into clusters sharing one eigendecomposition per length
    scale: ``(rows, groups)`` pairs, the rows of the cluster and the indices of its masks. Masks that
    drop few rows of the union join the shared cluster; the others get one of their own each."""
    union = masks.any(axis=0)
    shared = (union.sum() - masks.sum(axis=1)) <= _MAX_DROPPED_FRACTION * union.sum()
    out = []
    if shared.any():
        out.append((np.flatnonzero(masks[shared].any(axis=0)), np.flatnonzero(shared)))
    out.extend((np.flatnonzero(masks[g]), np.array([g])) for g in np.flatnonzero(~shared))
    return out


@dataclass(frozen=True)
class _Dropped:
    """For each of ``k`` models, the rows its mask drops from the cluster, padded to ``dmax``.

    ``rows`` are padded with the cluster size ``nc`` (callers append a zero row there)."""

    rows: np.ndarray  # (k, dmax) int
    valid: np.ndarray  # (k, dmax) bool
    count: np.ndarray  # (k,)

    @classmethod
    def of(cls, masks: np.ndarray) -> _Dropped:
        k, nc = masks.shape
        count = nc - masks.sum(axis=1)
        dmax = int(count.max(initial=0))
        rows = np.argsort(masks, axis=1, kind="stable")[:, :dmax]  # dropped rows (False) sort first
        valid = np.arange(dmax)[None, :] < count[:, None]
        return cls(rows=np.where(valid, rows, nc), valid=valid, count=count)

    def take(self, models: np.ndarray) -> _Dropped:
        count = self.count[models]
        dmax = int(count.max(initial=0))
        return _Dropped(rows=self.rows[models, :dmax], valid=self.valid[models, :dmax], count=count)

    @property
    def dmax(self) -> int:
        return int(self.rows.shape[1])


@dataclass(frozen=True)
class _Bucket:
    """Row masks with similar numbers of dropped rows, whose algebra is stacked together; the
    factorisations are per mask, shared by the models with that mask.

    ``flat`` indexes the dropped-row blocks of the stacked ``(n_lam, size, size)`` matrices over
    the union of dropped rows; padding points at distinct diagonal entries of an identity tail, so
    a padded block is block-diagonal with an identity and factors as the unpadded one."""

    dropped: _Dropped  # of the bucket's masks (gb,)
    flat: np.ndarray  # (gb, n_lam, dmax * dmax)
    models: np.ndarray  # (mb,) models with one of the bucket's masks
    member: np.ndarray  # (mb,) position of each model's mask in the bucket


def _buckets(dropped: _Dropped, group: np.ndarray, nc: int, union: np.ndarray, size: int, n_lam: int,
             max_masks: int) -> list[_Bucket]:
    position = np.full(nc + 1, -1, dtype=np.intp)
    position[union] = np.arange(union.size)
    order = np.argsort(dropped.count, kind="stable")
    order = order[dropped.count[order] > 0]
    # consecutive runs in order of dropped count whose padding wastes little
    starts = [0]
    for i in range(1, order.size):
        if i - starts[-1] >= max_masks or dropped.count[order[i]] > 1.2 * dropped.count[order[starts[-1]]] + 2:
            starts.append(i)
    where = np.full(dropped.count.size, -1, dtype=np.intp)
    out = []
    for start, stop in zip(starts, [*starts[1:], order.size]):
        if start >= stop:
            continue
        masks = order[start:stop]
        sub = dropped.take(masks)
        upos = np.where(sub.valid, position[sub.rows], union.size + np.arange(sub.dmax)[None, :])
        flat = (upos[:, :, None] * size + upos[:, None, :]).reshape(masks.size, 1, -1)
        flat = flat + (size * size) * np.arange(n_lam)[None, :, None]
        where[:] = -1
        where[masks] = np.arange(masks.size)
        models = np.flatnonzero(where[group] >= 0)
        out.append(_Bucket(dropped=sub, flat=flat, models=models, member=where[group[models]]))
    return out


def _fit_cluster(x: np.ndarray, centred: np.ndarray, masks: np.ndarray, group: np.ndarray, grid: GPGrid,
                 n_threads: int) -> tuple[np.ndarray, np.ndarray]:
    """Weights ``(mc, nc, 12)`` and log marginal likelihood grid ``(mc, n_ls, n_lam)`` of ``mc``
    models on the ``nc`` rows of a cluster: model ``i`` uses the rows of ``masks[group[i]]``
    (``masks (g, nc)`` distinct) and its ``centred`` targets are 0 elsewhere."""
    mc, nc, p = centred.shape
    lam = np.asarray(grid.noise_ratios)
    dropped = _Dropped.of(masks)
    union = np.flatnonzero(~masks.all(axis=0))
    size = union.size + dropped.dmax
    data = _ClusterData(
        sqdist=_sqdist(x, x), y_flat=centred.transpose(1, 0, 2).reshape(nc, mc * p),
        yy=(centred**2).sum(axis=(1, 2)), n_rows=masks.sum(axis=1)[group].astype(np.float64), lam=lam,
        union=union, size=size,
        buckets=_buckets(dropped, group, nc, union, size, lam.size,
                         max_masks=max(8, _MAX_FACTORS_PER_CALL // lam.size)))
    if n_threads > 1 and len(grid.length_scales) > 1:
        with ThreadPoolExecutor(max_workers=n_threads) as pool:
            per_scale = list(pool.map(data.log_marginal_likelihood, grid.length_scales))
    else:
        per_scale = [data.log_marginal_likelihood(length_scale) for length_scale in grid.length_scales]
    lml_grid = np.stack([lml for _, _, lml in per_scale], axis=1)

    a_best, j_best = np.unravel_index(lml_grid.reshape(mc, -1).argmax(axis=1), lml_grid.shape[1:])
    weights = np.empty((mc, nc, p))
    for a in np.unique(a_best):
        sel = np.flatnonzero(a_best == a)
        s, q, _ = per_scale[a]
        weights[sel] = _weights(s, q, centred[sel], lam[j_best[sel]], dropped.take(group[sel]))
    weights[~masks[group]] = 0.0
    return weights, lml_grid


@dataclass(frozen=True)
class _ClusterData:
    """What the likelihood of every model of a cluster needs, one length scale at a time.

    With ``R = Q diag(s) Q^T`` and ``e_j = s_j / (s_j + lambda)``, a model with all rows has
    ``lambda y^T (R + lambda I)^-1 y = |y|^2 - sum_j e_j z_j^2`` (``z = Q^T y``) and ``log det (R +
    lambda I) = sum_j log(s_j + lambda)``: O(n) per noise ratio and output. A model that drops rows
    ``D`` (its targets there set to 0) uses one of two exact routes, whichever is cheaper:

    - Schur complement on ``D``: ``lambda [(R + lambda I)^-1]_DD = G = I - Q_D diag(e) Q_D^T`` and
      ``lambda [(R + lambda I)^-1 y]_D = -H``, ``H = Q_D diag(e) z``, so ``log det (R_MM + lambda
      I) = log det (R + lambda I) + log det G - |D| log lambda`` and ``lambda y_M^T (R_MM +
      lambda I)^-1 y_M = |y|^2 - sum_j e_j z_j^2 - |chol(G)^-1 H|^2``; one small Cholesky
      factorisation per noise ratio.
    - low rank: ``R_MM = F F^T`` with ``F = Q_M diag(s)^1/2``, so by Woodbury ``lambda y_M^T (R_MM +
      lambda I)^-1 y_M = |y|^2 - |chol(A)^-1 F^T y|^2`` and ``log det (R_MM + lambda I) = log det A
      + (|M| - rank) log lambda`` with ``A = lambda I + F^T F``, ``F^T F = diag(s)^1/2 (I - Q_D^T
      Q_D) diag(s)^1/2`` and ``F^T y = diag(s)^1/2 z``; one Cholesky factorisation of the size of
      the numerical rank of ``R`` per noise ratio.

    Eigenvalues of ``R`` below the round-off level of its eigendecomposition count as zero.
    """

    sqdist: np.ndarray  # (nc, nc) squared input distances
    y_flat: np.ndarray  # (nc, mc * 12) centred targets, 0 off the masks
    yy: np.ndarray  # (mc,) sum of squared centred targets
    n_rows: np.ndarray  # (mc,)
    lam: np.ndarray  # (n_lam,) noise ratios
    union: np.ndarray  # rows dropped by some model
    size: int  # union.size + padding slots
    buckets: list[_Bucket]

    def log_marginal_likelihood(self, length_scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eigendecomposition ``s (nc,), Q (nc, nc)`` of ``R_l`` and the log marginal likelihood
        ``(mc, n_lam)`` of every model at every noise ratio."""
        nc = self.sqdist.shape[0]
        mc = self.yy.size
        lam, log_lam = self.lam, np.log(self.lam)
        n_lam, p, union, size = lam.size, N_OUTPUTS, self.union, self.size
        s, q = np.linalg.eigh(np.exp(self.sqdist * (-0.5 / length_scale**2)))
        s_r, q_r = _numerical_range(s, q)
        r = s_r.size
        e = s_r[:, None] / (s_r[:, None] + lam[None, :])  # (r, n_lam)
        z = (q_r.T @ self.y_flat).reshape(r, mc, p)
        lam_quad = self.yy[:, None] - (z**2).sum(axis=2).T @ e  # (mc, n_lam): lambda * quadratic form
        logdet = np.repeat((np.log(s_r[:, None] + lam[None, :]).sum(axis=0) + (nc - r) * log_lam)[None, :],
                           mc, axis=0)
        g_flat = None
        q_ext = np.vstack([q_r, np.zeros((1, r))])
        for b in self.buckets:
            gb, mb, dm = b.dropped.count.size, b.models.size, b.dropped.dmax
            zb = z[:, b.models, :].transpose(1, 0, 2)  # (mb, r, p)
            q_d = q_ext[b.dropped.rows]  # (gb, dm, r), padding rows 0
            n_dropped = b.dropped.count[b.member][:, None]
            if _low_rank_is_cheaper(r, dm, n_lam):
                root = np.sqrt(s_r)
                gram = root[:, None] * (np.eye(r) - np.swapaxes(q_d, 1, 2) @ q_d) * root[None, :]  # F^T F
                chol = np.linalg.cholesky(gram[:, None] + lam[None, :, None, None] * np.eye(r))  # (gb, n_lam, r, r)
                logdet[b.models] = (2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(axis=-1)[b.member]
                                    + (nc - n_dropped - r) * log_lam[None, :])
                f_y = np.broadcast_to((root[None, :, None] * zb)[:, None], (mb, n_lam, r, p))  # F^T y
                lam_quad[b.models] = self.yy[b.models, None] - (
                    _forward_substitution(chol[b.member], f_y) ** 2).sum(axis=(2, 3))
                continue
            if g_flat is None:
                q_u = q_r[union]
                g_ext = np.zeros((n_lam, size, size))
                for j in range(n_lam):
                    root_e = q_u * np.sqrt(e[:, j])
                    g_ext[j, :union.size, :union.size] = -(root_e @ root_e.T)
                g_ext[:, np.arange(size), np.arange(size)] += 1.0
                g_flat = g_ext.reshape(-1)
            chol = np.linalg.cholesky(np.take(g_flat, b.flat).reshape(gb, n_lam, dm, dm))
            logdet[b.models] += (2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(axis=-1)[b.member]
                                 - n_dropped * log_lam[None, :])
            h = q_d[b.member] @ (zb[:, :, None, :] * e[None, :, :, None]).reshape(mb, r, n_lam * p)
            h = np.ascontiguousarray(h.reshape(mb, dm, n_lam, p).transpose(0, 2, 1, 3))  # (mb, n_lam, dm, p)
            lam_quad[b.models] -= (_forward_substitution(chol[b.member], h) ** 2).sum(axis=(2, 3))
        return np.maximum(s, 0.0), q, _profile_lml(lam_quad / lam[None, :], logdet, self.n_rows, p)


def _low_rank_is_cheaper(rank: int, n_dropped: int, n_lam: int) -> bool:
    """Whether factorising ``lambda I + F^T F`` (size: the rank) beats the Schur correction (size:
    the dropped rows, plus forming ``H``), by floating-point operations per model."""
    p = N_OUTPUTS
    low_rank = n_lam * (rank**3 / 3 + rank**2 * p) + 2 * rank**2 * n_dropped
    schur = n_lam * (n_dropped**3 / 3 + n_dropped**2 * p + 2 * n_dropped * rank * p)
    return low_rank < schur


def _forward_substitution(lower: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``lower^-1 rhs`` for stacks of lower-triangular ``(..., d, d)`` and ``(..., d, p)``.

    A loop over the ``d`` rows vectorised over the stack: numpy has no batched triangular solve,
    and its general batched solve costs several times a Cholesky factorisation."""
    out = np.empty_like(rhs)
    for i in range(lower.shape[-1]):
        acc = rhs[..., i, :]
        if i:
            acc = acc - (lower[..., i:i + 1, :i] @ out[..., :i, :])[..., 0, :]
        out[..., i, :] = acc / lower[..., i, i, None]
    return out


def _weights(s: np.ndarray, q: np.ndarray, centred: np.ndarray, lam: np.ndarray, dropped: _Dropped) -> np.ndarray:
    """``(R_MM + lambda I)^-1 y_M`` ``(k, nc, 12)`` (0 off ``M``) for ``k`` models sharing the
    eigendecomposition ``(s, q)`` of ``R``, each with its own ``lambda`` and mask: ``P y`` with ``P
    = (R + lambda I)^-1``, less the Schur correction ``P_:D P_DD^-1 [P y]_D`` for the dropped rows."""
    k, nc, p = centred.shape
    inv_shift = 1.0 / (s[:, None] + lam[None, :])  # (nc, k)
    z = (q.T @ centred.transpose(1, 0, 2).reshape(nc, k * p)).reshape(nc, k, p)
    py = (q @ (z * inv_shift[:, :, None]).reshape(nc, k * p)).reshape(nc, k, p)
    if dropped.dmax:
        q_d = np.vstack([q, np.zeros((1, nc))])[dropped.rows]  # (k, d, nc)
        p_dd = (q_d * inv_shift.T[:, None, :]) @ np.swapaxes(q_d, 1, 2)
        p_dd += _pad_identity(dropped.valid)
        b = np.concatenate([py.transpose(1, 0, 2), np.zeros((k, 1, p))], axis=1)
        b = np.take_along_axis(b, dropped.rows[:, :, None], axis=1)  # (k, d, p): [P y]_D
        v = np.linalg.solve(p_dd, b)
        back = (np.swapaxes(q_d, 1, 2) @ v).transpose(1, 0, 2) * inv_shift[:, :, None]  # (nc, k, p)
        py = py - (q @ back.reshape(nc, k * p)).reshape(nc, k, p)
    return py.transpose(1, 0, 2)


def _numerical_range(s: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The eigenpairs of ``R`` above the round-off level of its eigendecomposition."""
    keep = s > _EIGEN_FLOOR * max(s[-1], 1.0)
    return s[keep], q[:, keep]


def _pad_identity(valid: np.ndarray) -> np.ndarray:
    """``(k, d, d)`` identity on the padding entries of ``valid (k, d)``, zero elsewhere."""
    k, d = valid.shape
    out = np.zeros((k, d, d))
    out[:, np.arange(d), np.arange(d)] = ~valid
    return out


def _profile_lml(quad: np.ndarray, logdet: np.ndarray, n_rows: np.ndarray, p: int) -> np.ndarray:
    """Log marginal likelihood of ``p`` outputs with the amplitude ``c`` at its maximum.

    ``quad = sum_o y_o^T (R + lambda I)^-1 y_o`` and ``logdet = log det (R + lambda I)``, ``(mc, L)``;
    with ``c* = quad / (p n)``: ``-p n / 2 (1 + log 2 pi c*) - p / 2 logdet``.
    """
    total = p * n_rows[:, None]
    amplitude = np.maximum(quad, _TINY) / total
    return -0.5 * total * (1.0 + _LOG_2PI + np.log(amplitude)) - 0.5 * p * logdet


def _sqdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances ``(na, nb)`` between rows of ``a (na, d)`` and ``b (nb, d)``."""
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)


# ---------------------------------------------------------------------------------------------
# prediction and evaluation


def predict(fit: BatchFit, X_new: Any, *, models: int | Sequence[int] | np.ndarray | None = None,
            include_noise: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Predictive mean ``(m', k, 12)`` and variance ``(m', k)`` at inputs ``X_new (k, d)``.

    ``models``: indices of the models to predict with (default: all; an int gives ``m' = 1``). The
    variance is that of the latent function, shared by the 12 outputs; with ``include_noise`` that
    of a new observation (what scikit-learn returns with a ``WhiteKernel``). The mean is the raw
    12-vector; `transform_from_vector` makes it a proper transform.
    """
    idx, x_new = _prepare(fit, X_new, models)
    mean = _predict_mean(fit, x_new, idx)
    k = x_new.shape[0]
    if fit.is_rigid:
        var = fit.noise_variance[idx] * (1.0 / fit.n_rows[idx] + float(include_noise))
        return mean, np.broadcast_to(var[:, None], (idx.size, k)).copy()
    var = np.empty((idx.size, k))
    for part, length_scale, systems in _kernel_systems(fit, idx):
        cross = np.exp(_sqdist(x_new, fit.inputs) * (-0.5 / length_scale**2))  # (k, n)
        rhs = cross.T[None] * fit.mask[idx[part], :, None]  # (c, n, k)
        with single_blas_thread():
            explained = (rhs * np.linalg.solve(systems, rhs)).sum(axis=1)  # (c, k)
        latent = np.maximum(1.0 - explained, 0.0)
        if include_noise:
            latent = latent + fit.noise_ratio[idx[part], None]
        var[part] = fit.amplitude[idx[part], None] * latent
    return mean, var


def predict_mean(fit: BatchFit, X_new: Any, *, models: int | Sequence[int] | np.ndarray | None = None
                 ) -> np.ndarray:
    """Predictive mean ``(m', k, 12)`` only, as in `predict` (cheap: no solve per model)."""
    idx, x_new = _prepare(fit, X_new, models)
    return _predict_mean(fit, x_new, idx)


def loo_residuals(fit: BatchFit) -> np.ndarray:
    """Leave-one-out residuals ``y_i - mean_-i(x_i)`` ``(m, n, 12)`` in closed form, NaN off each
    model's rows: ``[K^-1 y]_i / [K^-1]_ii`` with the hyperparameters and the training mean held
    fixed (for the rigid model the mean is re-estimated: ``n / (n - 1) (y_i - mean)``)."""
    mask = fit.mask[..., None]
    if fit.is_rigid:
        n_rows = fit.n_rows.astype(np.float64)
        return np.where(mask, fit.weights * (n_rows / (n_rows - 1.0))[:, None, None], np.nan)
    out = np.full(fit.weights.shape, np.nan)
    for part, _, systems in _kernel_systems(fit, np.arange(fit.n_models)):
        with single_blas_thread():
            precision_diag = np.diagonal(np.linalg.inv(systems), axis1=1, axis2=2)  # (c, n)
        out[part] = fit.weights[part] / precision_diag[:, :, None]
    return np.where(mask, out, np.nan)


def _kernel_systems(fit: BatchFit, idx: np.ndarray) -> Iterator[tuple[np.ndarray, float, np.ndarray]]:
    """Chunks ``(positions into idx, length scale, (c, n, n) matrices R_MM + lambda I)`` of the
    models ``idx``; rows off a model's mask become decoupled unit rows, so solving with the padded
    matrix uses ``R_MM`` only."""
    x = fit.inputs
    n = x.shape[0]
    chunk = max(1, 4_000_000 // max(n * n, 1))
    sqdist = _sqdist(x, x)
    for length_scale in np.unique(fit.length_scale[idx]):
        sel = np.flatnonzero(fit.length_scale[idx] == length_scale)
        corr = np.exp(sqdist * (-0.5 / length_scale**2))
        for start in range(0, sel.size, chunk):
            part = sel[start:start + chunk]
            mk = fit.mask[idx[part]]  # (c, n)
            systems = corr[None] * (mk[:, :, None] & mk[:, None, :])
            systems[:, np.arange(n), np.arange(n)] += np.where(mk, fit.noise_ratio[idx[part], None], 1.0)
            yield part, float(length_scale), systems


def _prepare(fit: BatchFit, X_new: Any, models: int | Sequence[int] | np.ndarray | None
             ) -> tuple[np.ndarray, np.ndarray]:
    if models is None:
        idx = np.arange(fit.n_models)
    else:
        idx = np.atleast_1d(np.asarray(models, dtype=np.intp))
        if idx.ndim != 1 or np.any((idx < -fit.n_models) | (idx >= fit.n_models)):
            raise ValueError(f"models must be indices into {fit.n_models} models; got {models!r}")
        idx = idx % fit.n_models
    x_new = np.asarray(X_new, dtype=np.float64)
    if x_new.ndim == 1 and fit.n_inputs <= 1:
        x_new = x_new.reshape(-1, fit.n_inputs)
    if x_new.ndim != 2 or x_new.shape[1] != fit.n_inputs:
        raise ValueError(f"X_new must be (k, {fit.n_inputs}) inputs; got shape {x_new.shape}")
    return idx, x_new


def _predict_mean(fit: BatchFit, x_new: np.ndarray, idx: np.ndarray) -> np.ndarray:
    k = x_new.shape[0]
    mean = np.broadcast_to(fit.target_mean[idx][:, None, :], (idx.size, k, N_OUTPUTS)).copy()
    if fit.is_rigid:
        return mean
    n = fit.inputs.shape[0]
    with single_blas_thread():
        for length_scale in np.unique(fit.length_scale[idx]):
            sel = np.flatnonzero(fit.length_scale[idx] == length_scale)
            cross = np.exp(_sqdist(x_new, fit.inputs) * (-0.5 / length_scale**2))  # (k, n)
            w = fit.weights[idx[sel]].transpose(1, 0, 2).reshape(n, sel.size * N_OUTPUTS)
            mean[sel] += (cross @ w).reshape(k, sel.size, N_OUTPUTS).transpose(1, 0, 2)
    return mean


def heldout_errors(predicted: Any, observed: Any, *, mask: Any = None) -> HeldOutErrors:
    """Errors of predicted 12-vectors ``(m, k, 12)`` against observed ones ``(m, k, 12)``.

    ``mask``: ``(m, k)`` bool, the test samples observed for each model (default: all).
    """
    pred = np.asarray(predicted, dtype=np.float64)
    obs = np.asarray(observed, dtype=np.float64)
    if pred.shape != obs.shape or pred.ndim != 3 or pred.shape[2] != N_OUTPUTS:
        raise ValueError(f"predicted and observed must both be (m, k, {N_OUTPUTS}); got {pred.shape}, {obs.shape}")
    m, k, _ = pred.shape
    mk = np.ones((m, k), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if mk.shape != (m, k):
        raise ValueError(f"mask must be ({m}, {k}); got shape {mk.shape}")
    obs = np.where(mk[..., None], obs, pred)  # unobserved samples contribute nothing
    diff = pred - obs
    trans = np.linalg.norm(diff[..., 9:12], axis=-1)
    rot = geodesic_angle(project_to_rotation(pred[..., :9].reshape(m, k, 3, 3)), obs[..., :9].reshape(m, k, 3, 3))
    eq6 = np.sqrt((diff**2).sum(axis=-1)) / N_OUTPUTS
    count = mk.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        def average(values: np.ndarray) -> np.ndarray:
            return np.where(count > 0, np.where(mk, values, 0.0).sum(axis=1) / count, np.nan)

        return HeldOutErrors(translation=average(trans), rotation=average(rot), eq6=average(eq6), n_samples=count)


def evaluate(fit: BatchFit, X_test: Any, Y_test: Any, *, mask: Any = None) -> HeldOutErrors:
    """Held-out errors of all models of ``fit`` on test inputs ``(k, d)`` and targets ``(m, k, 12)``;
    ``mask (m, k)``: test samples at which each model's two parts were observed (default: all)."""
    idx, x_test = _prepare(fit, X_test, None)
    y_test = np.asarray(Y_test, dtype=np.float64)
    if y_test.shape != (fit.n_models, x_test.shape[0], N_OUTPUTS):
        raise ValueError(f"Y_test must be ({fit.n_models}, {x_test.shape[0]}, {N_OUTPUTS}); got {y_test.shape}")
    return heldout_errors(_predict_mean(fit, x_test, idx), y_test, mask=mask)


def loo_errors(fit: BatchFit, Y: Any) -> HeldOutErrors:
    """Leave-one-out errors on the training rows from the closed-form residuals (no refits).

    ``Y``: the ``(m, n, 12)`` training targets given to `fit_batch`."""
    y = np.asarray(Y, dtype=np.float64)
    if y.shape != fit.weights.shape:
        raise ValueError(f"Y must be the training targets of shape {fit.weights.shape}; got {y.shape}")
    pred = np.where(fit.mask[..., None], y - np.nan_to_num(loo_residuals(fit)), 0.0)
    return heldout_errors(pred, y, mask=fit.mask)
