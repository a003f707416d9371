"""End-effector prediction accuracy of a body schema learned from scratch, on held-out steps.

For each arm and observation mode: record a babbling log, learn the schema (every 5th step held
out), predict the end-effector pose on the held-out steps and compare with the ground truth; the
observation noise is the error of the end-effector's own observations on the same steps.

    python benchmarks/bench_prediction.py [--arms sturm2,sturm4,sturm6,sturm7] [--steps 400] [--modes synthetic,camera]

Paper: prediction below the observation noise once trained (Fig. 15); after recovery about 47-51 mm
at 44 mm marker noise (section 5).
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.extracted import write_extracted
from pipeline.io.schemas import load_schema
from pipeline.learn.candidates import FitParams
from pipeline.learn.dataset import dataset_from_tables, split_steps
from pipeline.stages.extract import extract
from pipeline.stages.fit import run_fit
from pipeline.stages.select import run_select
from pipeline.transforms import poses_from_tf
from recorder.arms import load_arm
from recorder.babble import (
    PAPER_NOISE_DEG_PER_AXIS,
    PAPER_NOISE_MM_PER_AXIS,
    ObserveMode,
    RecordSettings,
    record,
)
from recorder.scenarios import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arms", default="sturm2,sturm4,sturm6,sturm7")
    ap.add_argument("--modes", default="synthetic,camera")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"end-effector prediction on held-out steps (every 5th of {args.steps}); synthetic = paper noise and "
          "thresholds, camera = rendered frames with --theta auto")
    print(f"{'arm':8s} {'mode':9s} {'end-effector':12s} {'pred median':>11s} {'obs noise median':>16s} {'ratio':>6s}")
    for arm_name in args.arms.split(","):
        for mode in args.modes.split(","):
            with tempfile.TemporaryDirectory() as tmp_s:
                tmp = Path(tmp_s)
                arm = load_arm(arm_name, fiducials=None, workdir=tmp)
                synthetic = mode == "synthetic"
                settings = RecordSettings(
                    steps=args.steps, seed=args.seed, teleport=True,
                    observe=ObserveMode.SYNTHETIC if synthetic else ObserveMode.CAMERA,
                    noise_mm=PAPER_NOISE_MM_PER_AXIS if synthetic else 0.0,
                    noise_deg=PAPER_NOISE_DEG_PER_AXIS if synthetic else 0.0, dropout=0.1 if synthetic else 0.0)
                log = tmp / "log.mcap"
                record(arm, load_scenario("babble", arm), settings, log)
                result = extract(log)
                write_extracted(result, tmp / "ex")
                # the paper's thresholds belong to the paper's noise; rendered frames are far less noisy
                run_fit(tmp / "ex", tmp / "m", FitParams(theta_auto=not synthetic))
                doc = run_select(tmp / "m")
                schema = load_schema(tmp / "m")
                ds = dataset_from_tables(result.observations, result.actions, result.summary.parts)
                ee = doc.end_effector
                truth = [poses_from_tf(m.message)
                         for m in L.LogReader(log).messages([C.TOPIC_GROUND_TRUTH])]
                test = np.flatnonzero(split_steps(len(ds.steps), FitParams().test_every))
                pred = schema.predict(ds.actions[test], [ee])[ee]
                k = ds.part_index(ee)
                e_pred = [np.linalg.norm(pred[j, :3, 3] - truth[i][ee][:3, 3]) for j, i in enumerate(test)]
                e_obs = [np.linalg.norm(ds.poses[k, i, :3, 3] - truth[i][ee][:3, 3]) for i in test if ds.seen[k, i]]
                mp, mo = float(np.median(e_pred)), float(np.median(e_obs))
                print(f"{arm_name:8s} {mode:9s} {ee:12s} {mp * 1e3:9.1f} mm {mo * 1e3:14.1f} mm {mp / mo:6.2f}", flush=True)


if __name__ == "__main__":
    main()
