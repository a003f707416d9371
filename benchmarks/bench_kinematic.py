"""Benchmark the parametric kinematic local models and the whole-tree refinement (pipeline.learn).

Measured in one run:

1. Real data, the two-axis positioner of data/kinematic_calibration (205 camera_from_target poses):
   a two-revolute chain (camera -> target, k = 2), the chain with a GP correction of its residual,
   and the GP alone (pipeline.gp.fit_batch, default grid and a grid whose noise ratios reach
   1e-8): 5-fold held-out median errors (fold = index mod 5) and extrapolation (trained on
   joint 2 < 4.5 rad, tested above).
2. Speed: the kinematic models of every action subset (sizes 0, 1, 2) of bench_gp's synthetic
   7-joint / 10-part candidate set at 100 samples (pipeline.learn.kinematic.fit_subsets), beside
   pipeline.gp.fit_batch on the same set.
3. Small fits as the online monitor makes them (one model, 5-30 rows, cold and warm-started), and
   the refinement of a 7-edge tree (300 steps x 7 parts).

    python benchmarks/bench_kinematic.py                  # prints the figures
    python benchmarks/bench_kinematic.py --json out.json  # and writes them
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

# run from a checkout: import its own pipeline, not an installed one
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_gp import make_candidates  # noqa: E402  (same folder)
from scipy.spatial.transform import Rotation  # noqa: E402

from pipeline.errors import BodySchemaError  # noqa: E402
from pipeline.io.importers import import_measurements  # noqa: E402
from pipeline.learn import gp  # noqa: E402
from pipeline.learn import kinematic as K  # noqa: E402
from pipeline.learn.refine import ParametricEdge, TreeEdge, predict_tree, refine_tree  # noqa: E402
from pipeline.transforms import (  # noqa: E402
    geodesic_angle,
    invert,
    matrix_from_pose,
    transform_from_vector,
    vector_from_transform,
)

# the repository's copy of shared/data/kinematic_calibration (the same file, see its NOTICE)
MEASUREMENTS = Path(__file__).resolve().parents[1] / "tests" / "data" / "kinematic_calibration" / "measurements.yaml"
FINE_GRID = gp.GPGrid(noise_ratios=(1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0))
# The positioner's chain residual is about 0.23 mm / 0.025 deg per axis: the scale of its robust loss.
REAL_SIGMA_T = 2e-4
REAL_SIGMA_R = 4e-4


def best_time(fn: Callable[[], Any], repeat: int, clock: Callable[[], float] = time.perf_counter
              ) -> tuple[float, Any]:
    """Best time (s, wall clock by default) of ``repeat`` calls after one warm-up, and the last result."""
    out = fn()
    best = np.inf
    for _ in range(max(1, repeat)):
        start = clock()
        out = fn()
        best = min(best, clock() - start)
    return float(best), out


# ---------------------------------------------------------------------------------------------
# 1. the positioner


def load_positioner(path: Path) -> tuple[np.ndarray, np.ndarray]:
    result = import_measurements(path)
    obs = result.observations.to_pandas()
    act = result.actions.to_pandas()
    q = act[["joint_1", "joint_2"]].to_numpy(np.float64)
    z = matrix_from_pose(obs[["tx", "ty", "tz"]].to_numpy(np.float64), obs[["qx", "qy", "qz", "qw"]].to_numpy(np.float64))
    return q, z


def positioner_methods() -> dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]]:
    """name -> (q_train, Z_train, q_test) -> predicted camera_from_target (q, 4, 4)."""

    def chain(q: np.ndarray, z: np.ndarray) -> K.KinematicFit:
        return K.fit_kinematic(q, z[None], kinds=("revolute", "revolute"), sigma_t=REAL_SIGMA_T, sigma_r=REAL_SIGMA_R)

    def corrected(grid: gp.GPGrid) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
        def run(q: np.ndarray, z: np.ndarray, q_test: np.ndarray) -> np.ndarray:
            model = K.fit_correction(chain(q, z), q, z[None], grid=grid)
            return K.predict_corrected(model, q_test)[0]
        return run

    def plain_gp(grid: gp.GPGrid) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
        def run(q: np.ndarray, z: np.ndarray, q_test: np.ndarray) -> np.ndarray:
            fit = gp.fit_batch(q, vector_from_transform(z)[None], grid=grid)
            return transform_from_vector(gp.predict_mean(fit, q_test))[0]
        return run

    return {
        "two-revolute chain": lambda q, z, q_test: K.predict(chain(q, z), q_test)[0],
        "chain + GP correction (default grid)": corrected(gp.GPGrid()),
        "chain + GP correction (noise ratios to 1e-8)": corrected(FINE_GRID),
        "GP (default grid)": plain_gp(gp.GPGrid()),
        "GP (noise ratios to 1e-8)": plain_gp(FINE_GRID),
    }


def errors(pred: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (np.linalg.norm(pred[:, :3, 3] - obs[:, :3, 3], axis=1), geodesic_angle(pred[:, :3, :3], obs[:, :3, :3]))


def bench_positioner(path: Path) -> dict[str, Any]:
    q, z = load_positioner(path)
    n = len(q)
    out: dict[str, Any] = {"samples": n, "sigma_t_m": REAL_SIGMA_T, "sigma_r_rad": REAL_SIGMA_R, "methods": {}}
    extrapolate = q[:, 1] < 4.5
    for name, method in positioner_methods().items():
        start = time.perf_counter()
        folds_t, folds_r = [], []
        for fold in range(5):
            test = np.arange(n) % 5 == fold
            et, er = errors(method(q[~test], z[~test], q[test]), z[test])
            folds_t.append(et)
            folds_r.append(er)
        xt, xr = errors(method(q[extrapolate], z[extrapolate], q[~extrapolate]), z[~extrapolate])
        t_all, r_all = np.concatenate(folds_t), np.concatenate(folds_r)
        out["methods"][name] = {
            "fivefold_median_mm": float(np.median(t_all) * 1e3), "fivefold_median_deg": float(np.degrees(np.median(r_all))),
            "fivefold_mean_mm": float(np.mean(t_all) * 1e3),
            "extrapolation_median_mm": float(np.median(xt) * 1e3),
            "extrapolation_median_deg": float(np.degrees(np.median(xr))), "extrapolation_test_samples": int(xt.size),
            "seconds_for_6_fits": time.perf_counter() - start}
    fit = K.fit_kinematic(q, z[None], kinds=("revolute", "revolute"), sigma_t=REAL_SIGMA_T, sigma_r=REAL_SIGMA_R)
    out["chain_on_all_samples"] = K.describe(fit, 0)
    out["chain_fit_ms"] = 1e3 * best_time(lambda: K.fit_kinematic(q, z[None], kinds=("revolute", "revolute"),
                                                                   sigma_t=REAL_SIGMA_T, sigma_r=REAL_SIGMA_R), 5)[0]
    return out


# ---------------------------------------------------------------------------------------------
# 2. the synthetic candidate set


def bench_candidates(repeat: int, gp_repeat: int) -> dict[str, Any]:
    cands = make_candidates(samples=100, test_samples=15, noise_t=0.005, noise_r=0.01, missing=0.1,
                            rng=np.random.default_rng(0))
    z = transform_from_vector(np.nan_to_num(cands.y_train))
    z_test = transform_from_vector(np.nan_to_num(cands.y_test))
    sigma_t, sigma_r = 0.005, 0.01

    def kinematic() -> K.SubsetFits:
        return K.fit_subsets(cands.q_train, z, subsets=cands.subsets, sigma_t=sigma_t, sigma_r=sigma_r,
                             mask=cands.mask_train)

    def gaussian() -> list[gp.BatchFit]:
        return [gp.fit_batch(cands.q_train[:, list(s)], cands.y_train, mask=cands.mask_train) for s in cands.subsets]

    kin_s, fits = best_time(kinematic, repeat)
    gp_s, gp_fits = best_time(gaussian, gp_repeat)
    counts: dict[str, int] = {}
    usable: dict[str, int] = {}
    skipped = 0
    kin_valid, gp_valid, kin_err, gp_err = [], [], [], []
    theta_t, theta_r = 3 * sigma_t, 3 * sigma_r
    for subset, gp_fit in zip(cands.subsets, gp_fits):
        fit = fits.fits[subset]
        label = "+".join(k.value for k in fit.kinds) or "rigid"
        counts[label] = counts.get(label, 0) + fit.n_models
        usable[label] = usable.get(label, 0) + int(fit.usable.sum())
        skipped += sum("(not fitted:" in r for r in fit.reasons)
        ke = K.heldout_errors(fit, cands.q_test[:, list(subset)], z_test, mask=cands.mask_test)
        ge = gp.evaluate(gp_fit, cands.q_test[:, list(subset)], cands.y_test, mask=cands.mask_test)
        kin_valid.append(ke.is_valid(max_translation=theta_t, max_rotation=theta_r) & fit.usable)
        gp_valid.append(ge.is_valid(max_translation=theta_t, max_rotation=theta_r))
        kin_err.append(ke.translation)
        gp_err.append(ge.translation)
    kv, gv = np.concatenate(kin_valid), np.concatenate(gp_valid)
    ke_all, ge_all = np.concatenate(kin_err), np.concatenate(gp_err)
    both = kv & gv
    # what the structure search uses: per pair, the smallest complexity with a valid candidate
    size = np.array([len(s) for s in cands.subsets])
    n_pairs = len(cands.pairs)

    def simplest(valid: np.ndarray) -> np.ndarray:
        v = valid.reshape(len(cands.subsets), n_pairs)
        return np.array([size[v[:, i]].min() if v[:, i].any() else -1 for i in range(n_pairs)])

    kin_simplest, gp_simplest = simplest(kv), simplest(gv)
    # the single-action models of both kinds are fitted for the kind decision
    fitted_singles = 2 * 7 * len(cands.pairs)
    return {
        "models": cands.n_models, "pairs": len(cands.pairs), "subsets": len(cands.subsets), "samples": 100,
        "kinematic_seconds": kin_s, "gp_fit_batch_seconds": gp_s, "gp_over_kinematic": gp_s / kin_s,
        "kinds_decided": {str(j): k.value for j, k in fits.kinds.items()},
        "models_per_kind": counts, "usable_per_kind": usable, "single_action_fits_both_kinds": fitted_singles,
        "chain_models_skipped_joint_does_not_move_pair": skipped,
        "valid_kinematic": int(kv.sum()), "valid_gp": int(gv.sum()),
        "valid_same_verdict_fraction": float(np.mean(kv == gv)),
        "pairs_same_simplest_valid_complexity": int(np.sum(kin_simplest == gp_simplest)),
        "simplest_valid_complexity_histogram": {
            "kinematic": {str(c): int(np.sum(kin_simplest == c)) for c in (-1, 0, 1, 2)},
            "gp": {str(c): int(np.sum(gp_simplest == c)) for c in (-1, 0, 1, 2)}},
        "median_heldout_mm_where_both_valid": {"kinematic": float(np.median(ke_all[both]) * 1e3),
                                                "gp": float(np.median(ge_all[both]) * 1e3)},
    }


# ---------------------------------------------------------------------------------------------
# 3. small fits and the refinement


def bench_small_fits() -> dict[str, Any]:
    rng = np.random.default_rng(3)
    out: dict[str, Any] = {}
    for kinds in (("revolute",), ("revolute", "revolute")):
        chain = random_chain(rng, len(kinds))
        q = rng.uniform(-1.2, 1.2, (31, len(kinds)))
        z = noisy(chain(q), rng, 0.003, 0.01)[None]
        def fit(rows: int, init: K.KinematicFit | None = None, q: np.ndarray = q, z: np.ndarray = z,
                kinds: tuple[str, ...] = kinds) -> K.KinematicFit:
            return K.fit_kinematic(q[:rows], z[:, :rows], kinds=kinds, sigma_t=0.003, sigma_r=0.01, init=init)

        for rows in (5, 10, 20, 30):
            cold_s, previous = best_time(lambda r=rows: fit(r), 30)
            warm_s, _ = best_time(lambda r=rows, p=previous: fit(r + 1, p), 30)
            cold_cpu, _ = best_time(lambda r=rows: fit(r), 30, time.process_time)
            warm_cpu, _ = best_time(lambda r=rows, p=previous: fit(r + 1, p), 30, time.process_time)
            out[f"{'+'.join(kinds)} {rows} rows"] = {"cold_ms": 1e3 * cold_s, "warm_ms": 1e3 * warm_s,
                                                     "cold_cpu_ms": 1e3 * cold_cpu, "warm_cpu_ms": 1e3 * warm_cpu,
                                                     "usable": bool(previous.usable[0])}
    return out


def random_chain(rng: np.random.Generator, k: int) -> Callable[[np.ndarray], np.ndarray]:
    fixed = [transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.3, 0.3, 3)) for _ in range(k + 1)]

    def chain(q: np.ndarray) -> np.ndarray:
        out = np.broadcast_to(fixed[0], (len(q), 4, 4)).copy()
        for i in range(k):
            out = out @ turn(q[:, i]) @ fixed[i + 1]
        return out
    return chain


def transform(rotation: np.ndarray, translation: Any) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def turn(angle: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (len(angle), 1, 1))
    out[:, :3, :3] = Rotation.from_rotvec(np.outer(angle, [0.0, 0.0, 1.0])).as_matrix()
    return out


def noisy(poses: np.ndarray, rng: np.random.Generator, sigma_t: float, sigma_r: float) -> np.ndarray:
    noise = np.tile(np.eye(4), (len(poses), 1, 1))
    noise[:, :3, :3] = Rotation.from_rotvec(rng.normal(0.0, sigma_r, (len(poses), 3))).as_matrix()
    noise[:, :3, 3] = rng.normal(0.0, sigma_t, (len(poses), 3))
    return poses @ noise


def bench_refinement() -> dict[str, Any]:
    """A 7-joint serial arm, one part per link (7 parts besides the camera), 300 steps; per-part noise."""
    rng = np.random.default_rng(4)
    n_joints, n = 7, 300
    base = transform(Rotation.random(random_state=rng).as_matrix(), [0.2, -0.1, 1.2])
    offsets = [transform(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.2, 0.2, 3))
               for _ in range(n_joints)]
    sig_t = np.concatenate([[1e-9], rng.uniform(0.001, 0.006, n_joints)])
    sig_r = 2.0 * sig_t

    def arm(q: np.ndarray) -> np.ndarray:
        out = np.zeros((n_joints + 1, len(q), 4, 4))
        out[0] = np.eye(4)
        current = np.broadcast_to(base, (len(q), 4, 4))
        for j in range(n_joints):
            current = current @ offsets[j] @ turn(q[:, j])
            out[j + 1] = current
        return out

    q = rng.uniform(-1.2, 1.2, (n, n_joints))
    truth = arm(q)
    obs = truth.copy()
    for p in range(1, n_joints + 1):
        obs[p] = noisy(truth[p], rng, sig_t[p], sig_r[p])
    seen = rng.random(obs.shape[:2]) > 0.1
    seen[0] = True
    edges = []
    start = time.perf_counter()
    for j in range(n_joints):
        a, b = j, j + 1
        mask = seen[a] & seen[b]
        zab = invert(obs[a]) @ obs[b]
        fit = K.fit_kinematic(q[:, [j]], zab[None], mask=mask[None], kinds=("revolute",),
                              sigma_t=float(np.hypot(sig_t[a], sig_t[b])), sigma_r=float(np.hypot(sig_r[a], sig_r[b])))
        edges.append(TreeEdge(a, b, (j,), ParametricEdge(fit)))
    pairwise_s = time.perf_counter() - start
    refine_s, result = best_time(lambda: refine_tree(edges, q, obs, seen=seen, sigma_t=sig_t, sigma_r=sig_r), 2)
    q_test = rng.uniform(-1.2, 1.2, (200, n_joints))
    truth_test = arm(q_test)

    def gt(tree: list[TreeEdge]) -> np.ndarray:
        pred = predict_tree(tree, q_test, n_joints + 1)
        return np.median(np.linalg.norm(pred[1:, :, :3, 3] - truth_test[1:, :, :3, 3], axis=-1), axis=1) * 1e3

    return {"edges": n_joints, "parameters": result.report.n_parameters, "steps": n, "parts": n_joints,
            "pairwise_fit_seconds": pairwise_s, "refine_seconds": refine_s, "iterations": result.report.iterations,
            "ground_truth_median_mm_per_part": {"pairwise": gt(edges).tolist(), "refined": gt(list(result.edges)).tolist()},
            "observation_median_mm": {"before": result.report.before.overall_translation_median * 1e3,
                                      "after": result.report.after.overall_translation_median * 1e3}}


# ---------------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs of the kinematic fits (best reported)")
    parser.add_argument("--gp-repeat", type=int, default=1, help="timed runs of the GP fits (best reported)")
    parser.add_argument("--measurements", type=Path, default=MEASUREMENTS, help="positioner measurements.yaml")
    args = parser.parse_args()
    figures: dict[str, Any] = {}

    print(f"1. positioner ({args.measurements}):")
    try:
        real = bench_positioner(args.measurements)
    except BodySchemaError as exc:
        sys.exit(f"error: {exc}")
    figures["positioner"] = real
    print(f"   {real['samples']} samples; robust loss scale sigma_t {REAL_SIGMA_T * 1e3:g} mm, sigma_r "
          f"{np.degrees(REAL_SIGMA_R):.3f} deg per axis")
    print("   targets: 5-fold median <= 0.13 mm / 0.017 deg, extrapolation median <= 1 mm "
          "(a 2-axis least-squares model: 0.38 mm interpolating / 0.45 mm extrapolating, NOTES.md)")
    print(f"   {'method':46s} {'5-fold median':>20s} {'extrapolation median':>24s}")
    for name, r in real["methods"].items():
        print(f"   {name:46s} {r['fivefold_median_mm']:8.3f} mm {r['fivefold_median_deg']:6.4f} deg "
              f"{r['extrapolation_median_mm']:10.3f} mm {r['extrapolation_median_deg']:6.4f} deg")
    joints = real["chain_on_all_samples"]["joints"]
    print(f"   chain on all samples ({real['chain_fit_ms']:.1f} ms): " + "; ".join(
        f"joint {j['action'] + 1} axis {np.round(j['axis_in_a'], 4).tolist()} scale {j['scale']:.5f}" for j in joints))

    print("\n2. synthetic candidate set (bench_gp: 7 joints, 10 parts + camera, 100 samples, 10 % missing):")
    cand = bench_candidates(args.repeat, args.gp_repeat)
    figures["candidates"] = cand
    print(f"   {cand['models']} candidates ({cand['subsets']} subsets x {cand['pairs']} pairs)")
    print(f"   kinematic (fit_subsets, all subsets): {cand['kinematic_seconds']:.3f} s;  pipeline.gp.fit_batch on the "
          f"same set: {cand['gp_fit_batch_seconds']:.3f} s  (GP / kinematic {cand['gp_over_kinematic']:.1f}x)")
    print(f"   joint kinds decided: {cand['kinds_decided']}")
    print(f"   models per kind: {cand['models_per_kind']}; usable: {cand['usable_per_kind']}; plus "
          f"{cand['single_action_fits_both_kinds'] // 2} single-action fits of the other kind for the decision; "
          f"{cand['chain_models_skipped_joint_does_not_move_pair']} chain models not fitted (a joint does not move "
          "the pair)")
    print(f"   valid at 3 sigma (usable and held-out error below 3 sigma): kinematic {cand['valid_kinematic']}, GP "
          f"{cand['valid_gp']} (a GP also validates a subset with an action that does not move the pair; such a "
          "kinematic model is not usable)")
    hist = cand["simplest_valid_complexity_histogram"]
    print(f"   per pair, the smallest complexity with a valid candidate agrees for "
          f"{cand['pairs_same_simplest_valid_complexity']} of {cand['pairs']} pairs (pairs with complexity "
          f"none/0/1/2: kinematic {list(hist['kinematic'].values())}, GP {list(hist['gp'].values())})")
    print(f"   median held-out error where both are valid: kinematic "
          f"{cand['median_heldout_mm_where_both_valid']['kinematic']:.2f} mm, GP "
          f"{cand['median_heldout_mm_where_both_valid']['gp']:.2f} mm")

    print("\n3. small fits (one model, as the online monitor refits it), best of 30, wall (CPU) time:")
    small = bench_small_fits()
    figures["small_fits"] = small
    for name, r in small.items():
        print(f"   {name:26s} cold {r['cold_ms']:6.2f} ({r['cold_cpu_ms']:5.2f}) ms   warm-started with one more row "
              f"{r['warm_ms']:6.2f} ({r['warm_cpu_ms']:5.2f}) ms{'' if r['usable'] else '   (not usable)'}")
    ref = bench_refinement()
    figures["refinement"] = ref
    print(f"   refinement of a {ref['edges']}-edge tree ({ref['parameters']} parameters, {ref['steps']} steps x "
          f"{ref['parts']} parts): {ref['refine_seconds']:.3f} s, {ref['iterations']} iterations (pairwise fits "
          f"{ref['pairwise_fit_seconds']:.3f} s)")
    gt = ref["ground_truth_median_mm_per_part"]
    print(f"   ground-truth median error per part, mm: pairwise {np.round(gt['pairwise'], 3).tolist()}")
    print(f"                                           refined  {np.round(gt['refined'], 3).tolist()}")

    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2, default=float))
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
