"""Benchmark the batched GP local models against a naive scikit-learn loop.

A synthetic candidate set like the paper's 7-DOF arm: 10 observed parts plus the camera (55
unordered pairs) and action subsets of sizes 0, 1, 2 of the 7 joints (29 subsets), so 1595 local
models. Targets are the relative transforms of a random serial 7-joint chain with noise on each
relative transform (the paper's ``Z ~ N(Delta, sigma^2_sensor-rel)``); each part is missed at a
step with probability ``--missing``, so a pair's rows are the steps at which both were seen.

Prints the wall time of the naive loop (each model optimises its own hyperparameters), of the
batched path, their ratio, and agreement: held-out errors at equal fixed hyperparameters, and the
fraction of candidates with the same validity verdict when each optimises its own.

    python benchmarks/bench_gp.py                       # full naive loop (about 1-2 minutes)
    python benchmarks/bench_gp.py --naive-subset 200    # naive loop on 200 models, extrapolated
    python benchmarks/bench_gp.py --samples 400 --naive-subset 40
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, Kernel, WhiteKernel
from sklearn.gaussian_process.kernels import ConstantKernel as Constant
from threadpoolctl import threadpool_limits

from pipeline.io.benchmarks import write_benchmark
from pipeline.learn.candidates import FitParams, fit_candidates
from pipeline.learn.dataset import Dataset
from pipeline.learn.gp import (
    GPGrid,
    HeldOutErrors,
    evaluate,
    fit_batch,
    heldout_errors,
)
from pipeline.transforms import invert, vector_from_transform

N_JOINTS = 7
N_PARTS = 10  # observed parts; the camera is part 0 of the pairs


@dataclass(frozen=True)
class Candidates:
    """The candidate set: one row of models per action subset, one model per pair of parts."""

    subsets: list[tuple[int, ...]]
    pairs: list[tuple[int, int]]
    q_train: np.ndarray  # (n, 7) requested joint angles, radians
    q_test: np.ndarray  # (k, 7)
    y_train: np.ndarray  # (pairs, n, 12), NaN where a part was not seen
    y_test: np.ndarray  # (pairs, k, 12)
    mask_train: np.ndarray  # (pairs, n) bool
    mask_test: np.ndarray  # (pairs, k) bool

    @property
    def n_models(self) -> int:
        return len(self.subsets) * len(self.pairs)


def random_arm(rng: np.random.Generator) -> tuple[Callable[[np.ndarray], np.ndarray], np.ndarray]:
    """A random serial 7-joint chain with 10 parts on its 8 links, seen by a fixed camera: its
    forward kinematics ``q (n, joints) -> cam_from_part (n, parts + 1, 4, 4)`` (the camera first)
    and its joint limits."""
    axes = Rotation.random(N_JOINTS, random_state=rng).apply([0.0, 0.0, 1.0])
    link_offsets = [_transform(Rotation.random(random_state=rng).as_matrix() if j % 2 else np.eye(3),
                               rng.uniform(-0.05, 0.05, 3) + [0.0, 0.0, rng.uniform(0.1, 0.3)])
                    for j in range(N_JOINTS)]
    part_links = np.concatenate([np.arange(N_JOINTS + 1), rng.integers(1, N_JOINTS + 1, N_PARTS - N_JOINTS - 1)])
    part_offsets = [_transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.08, 0.08, 3))
                    for _ in range(N_PARTS)]
    cam_from_world = invert(_transform(Rotation.from_euler("zyx", [np.pi / 2, 0.3, -np.pi / 2]).as_matrix(),
                                       [1.5, 0.2, 0.8]))
    limits = rng.uniform(0.8, 2.5, N_JOINTS)

    def cam_from_parts(q: np.ndarray) -> np.ndarray:
        n = len(q)
        world_from_link = np.empty((n, N_JOINTS + 1, 4, 4))
        world_from_link[:, 0] = np.eye(4)
        for j in range(N_JOINTS):
            turn = np.zeros((n, 4, 4))
            turn[:, :3, :3] = Rotation.from_rotvec(q[:, j, None] * axes[j]).as_matrix()
            turn[:, 3, 3] = 1.0
            world_from_link[:, j + 1] = world_from_link[:, j] @ link_offsets[j] @ turn
        cam_from_part = np.empty((n, N_PARTS + 1, 4, 4))
        cam_from_part[:, 0] = np.eye(4)
        for i in range(N_PARTS):
            cam_from_part[:, i + 1] = cam_from_world @ world_from_link[:, part_links[i]] @ part_offsets[i]
        return cam_from_part

    return cam_from_parts, limits


def make_candidates(*, samples: int, test_samples: int, noise_t: float, noise_r: float, missing: float,
                    rng: np.random.Generator) -> Candidates:
    """Random serial 7-joint chain with 10 parts on its 8 links, seen by a fixed camera (`random_arm`)."""
    cam_from_parts, limits = random_arm(rng)

    def observe(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(q)
        cam_from_part = cam_from_parts(q)
        seen = np.column_stack([np.ones(n, dtype=bool), rng.random((n, N_PARTS)) >= missing])
        pairs = list(itertools.combinations(range(N_PARTS + 1), 2))
        y = np.empty((len(pairs), n, 12))
        mask = np.empty((len(pairs), n), dtype=bool)
        for p, (i, j) in enumerate(pairs):
            i_from_j = invert(cam_from_part[:, i]) @ cam_from_part[:, j]
            noise = np.zeros((n, 4, 4))
            noise[:, :3, :3] = Rotation.from_rotvec(rng.normal(0.0, noise_r, (n, 3))).as_matrix()
            noise[:, :3, 3] = rng.normal(0.0, noise_t, (n, 3))
            noise[:, 3, 3] = 1.0
            y[p] = vector_from_transform(i_from_j @ noise)
            mask[p] = seen[:, i] & seen[:, j]
            y[p][~mask[p]] = np.nan
        return y, mask

    q_train = rng.uniform(-limits, limits, (samples, N_JOINTS))
    q_test = rng.uniform(-limits, limits, (test_samples, N_JOINTS))
    y_train, mask_train = observe(q_train)
    y_test, mask_test = observe(q_test)
    subsets = [s for k in range(3) for s in itertools.combinations(range(N_JOINTS), k)]
    return Candidates(subsets=subsets, pairs=list(itertools.combinations(range(N_PARTS + 1), 2)),
                      q_train=q_train, q_test=q_test, y_train=y_train, y_test=y_test,
                      mask_train=mask_train, mask_test=mask_test)


def make_dataset(*, samples: int, test_samples: int, noise_t: float, noise_r: float, missing: float,
                 rng: np.random.Generator) -> tuple[Dataset, np.ndarray, np.ndarray]:
    """The same kind of arm (a random serial 7-joint chain, 10 parts on its links, a fixed camera)
    observed part by part with noise: the `Dataset` that `fit_candidates` learns from, and its
    training and held-out rows."""
    cam_from_parts, limits = random_arm(rng)
    n = samples + test_samples
    q = rng.uniform(-limits, limits, (n, N_JOINTS))
    cam_from_part = cam_from_parts(q)
    poses = np.empty((N_PARTS + 1, n, 4, 4))
    poses[0] = np.eye(4)
    for i in range(N_PARTS):
        noise = np.zeros((n, 4, 4))
        noise[:, :3, :3] = Rotation.from_rotvec(rng.normal(0.0, noise_r, (n, 3))).as_matrix()
        noise[:, :3, 3] = rng.normal(0.0, noise_t, (n, 3))
        noise[:, 3, 3] = 1.0
        poses[i + 1] = cam_from_part[:, i + 1] @ noise
    seen = np.vstack([np.ones(n, dtype=bool), rng.random((N_PARTS, n)) >= missing])
    poses[~seen] = np.nan
    ds = Dataset(np.arange(n), tuple(f"j{j}" for j in range(N_JOINTS)), q, ("camera_optical",
                 *(f"p{i}" for i in range(N_PARTS))), poses, seen)
    return ds, np.arange(samples), np.arange(samples, n)


def _transform(rotation: np.ndarray, translation: object) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = np.asarray(translation, dtype=np.float64)
    return out


@dataclass(frozen=True)
class BatchedResult:
    errors: HeldOutErrors  # over all models, subset-major (model = subset * pairs + pair)
    length_scale: np.ndarray
    noise_ratio: np.ndarray
    amplitude: np.ndarray
    seconds: float


def run_batched(cands: Candidates, grid: GPGrid, n_threads: int = 1) -> BatchedResult:
    """Fit and evaluate all models with the batched path (one `fit_batch` per action subset)."""
    start = time.perf_counter()
    errors, ls, lam, amp = [], [], [], []
    for subset in cands.subsets:
        cols = list(subset)
        fit = fit_batch(cands.q_train[:, cols], cands.y_train, mask=cands.mask_train, grid=grid, n_threads=n_threads)
        errors.append(evaluate(fit, cands.q_test[:, cols], cands.y_test, mask=cands.mask_test))
        ls.append(fit.length_scale)
        lam.append(fit.noise_ratio)
        amp.append(fit.amplitude)
    seconds = time.perf_counter() - start
    return BatchedResult(errors=_concat(errors), length_scale=np.concatenate(ls), noise_ratio=np.concatenate(lam),
                         amplitude=np.concatenate(amp), seconds=seconds)


def run_naive(cands: Candidates, models: np.ndarray,
              kernel_of: Callable[[int], tuple[Kernel, bool]]) -> tuple[HeldOutErrors, float]:
    """One scikit-learn GaussianProcessRegressor per model (12 outputs sharing one kernel).

    ``kernel_of(model)`` gives the kernel and whether to optimise it. The rigid models (no inputs)
    are the training mean in both paths."""
    n_pairs = len(cands.pairs)
    k = cands.q_test.shape[0]
    pred = np.zeros((models.size, k, 12))
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for row, model in enumerate(models):
            subset, pair = cands.subsets[model // n_pairs], model % n_pairs
            rows = cands.mask_train[pair]
            y = cands.y_train[pair][rows]
            mean = y.mean(axis=0)
            if not subset:
                pred[row] = mean
                continue
            kernel, optimise = kernel_of(int(model))
            gp = GaussianProcessRegressor(kernel=kernel, alpha=1e-10 if optimise else 0.0,
                                          optimizer="fmin_l_bfgs_b" if optimise else None,
                                          n_restarts_optimizer=0, normalize_y=False)
            gp.fit(cands.q_train[rows][:, list(subset)], y - mean)
            pred[row] = mean + gp.predict(cands.q_test[:, list(subset)])
    seconds = time.perf_counter() - start
    pairs = models % n_pairs
    errors = heldout_errors(pred, cands.y_test[pairs], mask=cands.mask_test[pairs])
    return errors, seconds


def _concat(errors: list[HeldOutErrors]) -> HeldOutErrors:
    return HeldOutErrors(*(np.concatenate([getattr(e, f) for e in errors])
                           for f in ("translation", "rotation", "eq6", "n_samples")))


def _take(errors: HeldOutErrors, idx: np.ndarray) -> HeldOutErrors:
    return HeldOutErrors(errors.translation[idx], errors.rotation[idx], errors.eq6[idx], errors.n_samples[idx])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=100, help="training samples (default 100; try 400)")
    parser.add_argument("--test-samples", type=int, default=15, help="held-out samples (default 15)")
    parser.add_argument("--noise-t", type=float, default=0.005, help="translation noise std per axis, m")
    parser.add_argument("--noise-r", type=float, default=0.01, help="rotation noise std per axis, rad")
    parser.add_argument("--missing", type=float, default=0.1, help="probability a part is not seen at a step")
    parser.add_argument("--naive-subset", type=int, default=None,
                        help="time the naive loop on N random models and extrapolate to the whole set")
    parser.add_argument("--threads", type=int, default=1, help="threads of the batched path (default 1)")
    parser.add_argument("--repeat", type=int, default=3, help="batched runs; the best time is reported")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", dest="json_path", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    cands = make_candidates(samples=args.samples, test_samples=args.test_samples, noise_t=args.noise_t,
                            noise_r=args.noise_r, missing=args.missing, rng=rng)
    total = cands.n_models
    n_pairs = len(cands.pairs)
    grid = GPGrid()
    theta_t, theta_r = 3 * args.noise_t, 3 * args.noise_r
    print(f"candidate set: {len(cands.subsets)} action subsets x {n_pairs} pairs = {total} local models "
          f"({total - n_pairs} GPs + {n_pairs} rigid), {args.samples} training / {args.test_samples} held-out "
          f"samples, {100 * args.missing:g} % missing per part = {100 * (1 - cands.mask_train.mean()):.1f} % "
          "of pair rows")
    print(f"grid: {len(grid.length_scales)} length scales x {len(grid.noise_ratios)} noise ratios; "
          f"valid: translation < {theta_t:g} m and rotation < {theta_r:g} rad")
    load = os.getloadavg()[0]
    print(f"both paths on one BLAS thread (batched --threads {args.threads}); load average {load:.2f} on "
          f"{os.cpu_count()} cores")

    run_batched(cands, grid, args.threads)  # warm-up (imports, first-call allocations)
    batched = min((run_batched(cands, grid, args.threads) for _ in range(max(1, args.repeat))),
                  key=lambda r: r.seconds)
    complete = dataclasses.replace(cands, mask_train=np.ones_like(cands.mask_train),
                                   y_train=_complete(cands.y_train, cands.mask_train))
    complete_s = min(run_batched(complete, grid, args.threads).seconds for _ in range(max(1, args.repeat)))
    print(f"\n(b) batched, fit + held-out evaluation, per-model hyperparameters from the grid: {batched.seconds:.3f} s "
          f"({1e3 * batched.seconds / total:.3f} ms per model); same set with no missing rows: {complete_s:.3f} s")

    fine = GPGrid(length_scales=tuple(np.geomspace(grid.length_scales[0], grid.length_scales[-1], 13)),
                  noise_ratios=tuple(np.geomspace(grid.noise_ratios[0], grid.noise_ratios[-1], 13)))
    fine_run = run_batched(cands, fine, args.threads)
    same_fine = np.mean(batched.errors.is_valid(max_translation=theta_t, max_rotation=theta_r)
                        == fine_run.errors.is_valid(max_translation=theta_t, max_rotation=theta_r))
    print(f"    a grid twice as fine (13 x 13): {fine_run.seconds:.3f} s, same validity verdict for "
          f"{100 * same_fine:.1f} % of candidates, mean Eq. 6 error ratio default / fine "
          f"{np.nanmean(batched.errors.eq6) / np.nanmean(fine_run.errors.eq6):.4f}")

    if args.naive_subset is None or args.naive_subset >= total:
        models = np.arange(total)
        label = "measured"
    else:
        models = np.sort(rng.choice(total, size=args.naive_subset, replace=False))
        label = f"EXTRAPOLATED from {models.size} random models"

    def optimised(model: int) -> tuple[Kernel, bool]:
        return Constant(1.0, (1e-8, 1e4)) * RBF(1.0, (1e-2, 1e3)) + WhiteKernel(1e-3, (1e-10, 1e1)), True

    def fixed(model: int) -> tuple[Kernel, bool]:
        c, lam = batched.amplitude[model], batched.noise_ratio[model]
        return Constant(c, "fixed") * RBF(batched.length_scale[model], "fixed") + WhiteKernel(c * lam, "fixed"), False

    # the naive loop on one BLAS thread, as the batched path runs by default: with two threads on a
    # busy machine its small factorisations slow down about tenfold (and the ratio with them)
    with threadpool_limits(limits=1):
        naive_errors, naive_s = run_naive(cands, models, optimised)
    naive_total = naive_s * total / models.size
    print(f"(a) naive scikit-learn loop, each model optimises its own hyperparameters: {naive_s:.1f} s on "
          f"{models.size} models; whole set {naive_total:.1f} s ({label})")
    print(f"    time ratio naive / batched: {naive_total / batched.seconds:.0f}x ({label})")

    with threadpool_limits(limits=1):
        fixed_errors, fixed_s = run_naive(cands, models, fixed)
    ours = _take(batched.errors, models)
    diff = max(float(np.nanmax(np.abs(getattr(fixed_errors, f) - getattr(ours, f))))
               for f in ("translation", "rotation", "eq6"))
    print(f"\nagreement at equal fixed hyperparameters (scikit-learn optimizer=None, {fixed_s:.1f} s on {models.size} "
          f"models): max abs diff of held-out errors (translation m, rotation rad, Eq. 6) {diff:.1e}")

    # (c) what `pipeline fit` runs: every candidate as every kind (GP, joint models, corrections) on an
    # arm of the same shape observed part by part
    ds, train, test = make_dataset(samples=args.samples, test_samples=args.test_samples, noise_t=args.noise_t,
                                   noise_r=args.noise_r, missing=args.missing, rng=np.random.default_rng(args.seed))
    params = FitParams(theta_t=3 * args.noise_t * 3 ** 0.5, theta_r_deg=float(np.degrees(3 * args.noise_r * 3 ** 0.5)))
    fit_candidates(ds, params, rows=(train, test))  # warm-up
    product = []
    for _ in range(max(1, args.repeat)):
        start = time.perf_counter()
        cs = fit_candidates(ds, params, rows=(train, test))
        product.append(time.perf_counter() - start)
    kinds = {}
    for r in cs.rows:
        kinds[r["kind"]] = kinds.get(r["kind"], 0) + 1
    print(f"\n(c) fit_candidates, every kind ({len(cs.rows)} candidates chosen as {kinds}): {min(product):.3f} s; "
          f"time ratio naive / (c): {naive_total / min(product):.0f}x ({label}); the target is >= 100x")

    gp = models >= n_pairs  # subset 0 (rigid) is the same mean in both paths
    valid_ours = ours.is_valid(max_translation=theta_t, max_rotation=theta_r)[gp]
    valid_naive = naive_errors.is_valid(max_translation=theta_t, max_rotation=theta_r)[gp]
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = (ours.eq6 - naive_errors.eq6)[gp] / naive_errors.eq6[gp]
    print(f"each optimises its own: same validity verdict for {100 * np.mean(valid_ours == valid_naive):.1f} % of "
          f"{gp.sum()} GP candidates (valid: batched {valid_ours.sum()}, naive {valid_naive.sum()})")
    print(f"    held-out Eq. 6 error, batched vs naive: median relative difference {100 * np.nanmedian(np.abs(rel)):.2f} %,"
          f" 90th percentile {100 * np.nanpercentile(np.abs(rel), 90):.2f} %, mean ratio "
          f"{np.nanmean(ours.eq6[gp]) / np.nanmean(naive_errors.eq6[gp]):.3f}")
    if args.json_path is not None:
        same = f"{100 * np.mean(valid_ours == valid_naive):.1f} %"
        write_benchmark(
            args.json_path, name="gp", title=f"Speed of fitting: {total} candidates of a 7-DOF arm, {args.samples} "
            f"training samples, {100 * args.missing:g} % missing per part", script="benchmarks/bench_gp.py",
            columns=["path", "seconds", "naive / this", "target", "previous release"],
            rows=[["naive scikit-learn loop, each GP optimises its own hyperparameters", round(naive_total, 1),
                   "1x", "-", "193.6 s (first release)"],
                  ["(b) batched GPs, hyperparameters from the grid", round(batched.seconds, 3),
                   f"{naive_total / batched.seconds:.0f}x", ">= 100x", "140x (first release)"],
                  ["(b) the same with no missing rows", round(complete_s, 3), f"{naive_total / complete_s:.0f}x", "-",
                   "-"],
                  [f"(c) fit_candidates, every kind ({', '.join(f'{v} {k}' for k, v in sorted(kinds.items()))})",
                   round(min(product), 3), f"{naive_total / min(product):.0f}x", ">= 100x", "-"]],
            notes=[f"naive loop {label}; both paths on one BLAS thread; load average {load:.2f} on "
                   f"{os.cpu_count()} cores",
                   f"agreement: held-out errors at equal fixed hyperparameters within {diff:.1e}; same validity "
                   f"verdict as the naive loop for {same} of {gp.sum()} GP candidates"],
            figures={"ratio_batched": round(naive_total / batched.seconds, 1),
                     "ratio_every_kind": round(naive_total / min(product), 1)})


def _complete(y: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Targets with the missing rows filled in from another observed row (timing only)."""
    out = y.copy()
    for p in range(len(y)):
        out[p][~mask[p]] = y[p][np.flatnonzero(mask[p])[0]]
    return out


if __name__ == "__main__":
    main()
