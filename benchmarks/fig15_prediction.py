"""The paper's Fig. 15 on the 2-DOF arm: end-effector prediction and control errors of a body
schema learned from scratch from N samples, beside the observation noise (fast mode at the
paper's noise).

For each N and each seed: record a babbling log, learn the schema (all candidates, the spanning
tree) from its first N steps, judge validity on an independent test set of 15 later steps (as the
paper does), and predict the end-effector position on those 15 steps; errors are against the
ground-truth pose. The observation noise is the error of the end-effector's own observations.
Control: for each test step, IK on the learned schema (`BodySchema.solve_ik`) towards the true
end-effector position there (reachable by construction); the control error is where the true arm
puts the end-effector with those angles (its exact forward kinematics, the analytic schema from
the URDF, which matches PyBullet's to 1e-9 m) against the target.

    python benchmarks/fig15_prediction.py [--seeds 10] [--out fig15.csv] [--json fig15.json]

Paper (Fig. 15, 44 mm marker noise): the schema converges within about 10 observations; the
prediction error falls below the observation noise after about 7-15 samples; the control error is
in the order of the perception noise (about 50 mm), slightly above the prediction error.
"""
from __future__ import annotations

import argparse
import csv
import tempfile
from pathlib import Path

import numpy as np

from pipeline.control.ik import solve_ik
from pipeline.errors import BodySchemaError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.benchmarks import write_benchmark
from pipeline.learn.analytic import analytic_document
from pipeline.learn.candidates import FitParams, fit_candidates
from pipeline.learn.dataset import dataset_from_tables
from pipeline.learn.schema import BodySchema, refine_schema, schema_from_candidates
from pipeline.stages.extract import extract
from pipeline.transforms import poses_from_tf
from recorder.arms import load_arm
from recorder.babble import (
    PAPER_NOISE_3D_MM,
    PAPER_NOISE_DEG_PER_AXIS,
    PAPER_NOISE_MM_PER_AXIS,
    ObserveMode,
    RecordSettings,
    record,
)
from recorder.scenarios import load_scenario

SAMPLES = (4, 5, 7, 10, 15, 20, 30, 50, 100)
N_TEST = 15

#: prediction / observation noise of the releases before: Gaussian processes only (10 seeds), and where
#: measured, the one before this with joint models (3 seeds)
PREVIOUS = {4: "4.54 (GP only)", 5: "3.45 (GP only)", 7: "3.03 (GP only)", 10: "1.88 (GP only); 0.95",
            15: "1.56 (GP only)", 20: "1.32 (GP only)", 30: "1.13 (GP only)", 50: "0.84 (GP only)",
            100: "0.54 (GP only)"}


def schema_from(ds, params: FitParams, train: np.ndarray, test: np.ndarray) -> BodySchema:  # type: ignore[no-untyped-def]
    """What `pipeline fit` and `pipeline select` make of the training steps (refined, with joint models)."""
    cs = fit_candidates(ds, params, rows=(train, test))
    schema = schema_from_candidates(cs, ds)
    if params.kinds == "gp" or cs.sigma_estimate is None:
        return schema
    per_axis = 1.0 / np.sqrt(3)
    return refine_schema(schema, ds, train, sigma_t=cs.sigma_estimate["translation_rms_3d_m"] * per_axis,
                         sigma_r=cs.sigma_estimate["rotation_rms_3d_rad"] * per_axis).schema


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--out", type=Path, default=None, help="write the curve as CSV")
    ap.add_argument("--json", type=Path, default=None, help="write the figure as JSON (the report's format)")
    ap.add_argument("--rotation-noise-deg", type=float, default=PAPER_NOISE_DEG_PER_AXIS,
                    help="rotation noise per axis (default: the paper preset's 8.66 deg, 15 deg RMS in 3D)")
    args = ap.parse_args()
    params = FitParams()
    per_axis_mm, per_axis_deg = PAPER_NOISE_MM_PER_AXIS, args.rotation_noise_deg
    errors: dict[int, list[float]] = {n: [] for n in SAMPLES}
    control: dict[int, list[float]] = {n: [] for n in SAMPLES}
    found: dict[int, int] = {n: 0 for n in SAMPLES}
    noise: list[float] = []
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        arm = load_arm("sturm2", fiducials=None, workdir=tmp)
        scen = load_scenario("babble", arm)
        for seed in range(args.seeds):
            log = tmp / f"s{seed}.mcap"
            record(arm, scen, RecordSettings(steps=max(SAMPLES) + N_TEST, seed=seed, observe=ObserveMode.SYNTHETIC,
                                             noise_mm=per_axis_mm, noise_deg=per_axis_deg, teleport=True), log)
            result = extract(log)
            exact = BodySchema.from_document(analytic_document(L.LogReader(log).header()), tmp)
            ds = dataset_from_tables(result.observations, result.actions, result.summary.parts)
            truth = [poses_from_tf(m.message)
                     for m in L.LogReader(log).messages([C.TOPIC_GROUND_TRUTH])]
            test = np.arange(max(SAMPLES), max(SAMPLES) + N_TEST)
            ee = "gripper"
            k = ds.part_index(ee)
            noise += [float(np.linalg.norm(ds.poses[k, i, :3, 3] - truth[i][ee][:3, 3])) for i in test if ds.seen[k, i]]
            for n in SAMPLES:
                try:
                    schema = schema_from(ds, params, np.arange(n), test)
                except BodySchemaError:
                    continue
                found[n] += 1
                pred = schema.predict(ds.actions[test], [ee])[ee]
                errors[n] += [float(np.linalg.norm(pred[j, :3, 3] - truth[i][ee][:3, 3])) for j, i in enumerate(test)]
                for i in test:
                    target = truth[i][ee][:3, 3]
                    angles = solve_ik(schema, target, part=ee).actions
                    control[n].append(float(np.linalg.norm(exact.predict(angles, [ee])[ee][:3, 3] - target)))
    obs_noise = float(np.mean(noise))
    print(f"Fig. 15: sturm2, fast mode, {PAPER_NOISE_3D_MM:.0f} mm RMS position noise (the paper's), "
          f"{per_axis_deg:.2f} deg per axis rotation noise, {args.seeds} seeds, {N_TEST} test steps each")
    print(f"  observation noise (mean end-effector localisation error): {obs_noise * 1e3:.1f} mm   [paper: 44 mm]")
    print("  N samples | schema found | mean prediction error (mm) | vs noise | mean control error (mm) | vs noise "
          "| previous (vs noise)")
    rows = []
    for n in SAMPLES:
        e = float(np.mean(errors[n])) if errors[n] else float("nan")
        c = float(np.mean(control[n])) if control[n] else float("nan")
        rows.append((n, found[n] / args.seeds, e * 1e3, e / obs_noise, c * 1e3, c / obs_noise))
        print(f"  {n:9d} | {found[n] / args.seeds:11.0%} | {e * 1e3:26.1f} | {e / obs_noise:8.2f} | {c * 1e3:23.1f} | "
              f"{c / obs_noise:8.2f} | {PREVIOUS.get(n, '-')}")
    print("  paper: prediction below the observation noise after about 7-15 samples, converged within about 10; "
          "control error about the perception noise (~50 mm), slightly above the prediction error")
    if args.out:
        with open(args.out, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["n_samples", "schema_found", "prediction_error_mm", "ratio_to_noise", "control_error_mm",
                        "control_ratio_to_noise", "observation_noise_mm"])
            for r in rows:
                w.writerow([*r, obs_noise * 1e3])
    if args.json:
        ns = [float(r[0]) for r in rows]
        write_benchmark(
            args.json, name="fig15", title=f"Fig. 15: sturm2, fast mode at the paper's noise, {args.seeds} seeds",
            script="benchmarks/fig15_prediction.py",
            columns=["N samples", "schema found", "prediction error (mm)", "prediction / noise",
                     "control error (mm)", "control / noise", "previous releases (prediction / noise)"],
            rows=[[str(r[0]), f"{r[1]:.0%}", f"{r[2]:.1f}", f"{r[3]:.2f}", f"{r[4]:.1f}", f"{r[5]:.2f}",
                   PREVIOUS.get(int(r[0]), "-")] for r in rows],
            notes=[f"observation noise (mean end-effector localisation error): {obs_noise * 1e3:.1f} mm; paper 44 mm",
                   "paper: prediction below the observation noise after about 7-15 samples; control error about "
                   "the perception noise (~50 mm)"],
            curves=[{"label": label, "x": ns, "y": [r[k] for r in rows], "x_label": "samples N",
                     "y_label": "error (mm)"} for label, k in (("prediction", 2), ("control", 4))]
            + [{"label": "observation noise", "x": ns, "y": [obs_noise * 1e3] * len(ns), "x_label": "samples N",
                "y_label": "error (mm)"}],
            figures={"samples": [int(r[0]) for r in rows], "prediction_error_mm": [r[2] for r in rows],
                     "control_error_mm": [r[4] for r in rows], "observation_noise_mm": obs_noise * 1e3})


if __name__ == "__main__":
    main()
