"""End-effector prediction accuracy of a body schema learned from scratch, on held-out steps.

For each arm and observation mode: record a babbling log, learn the schema from its first `--first`
steps (every 5th of them held out; `pipeline fit` + `pipeline select`, with `--theta auto` on rendered
frames), predict the end-effector pose on the held-out steps (those and every later step) and
compare with the ground truth; the observation noise is the error of the end-effector's own
observations on the same steps. Each log is learned twice in the same run: with the paper's
Gaussian processes only (`--kinds gp`, the previous release) and with every kind (`--kinds auto`,
joint models, refinement).

    python benchmarks/bench_prediction.py [--arms sturm2,sturm4,sturm6,sturm7] [--steps 400] [--first 240]
        [--modes synthetic,camera] [--json FILE]

Paper: prediction below the observation noise once trained (Fig. 15); after recovery about 47-51 mm
at 44 mm marker noise (section 5). Target of the accuracy work: a ratio to the observation noise of
at most 1.0 on rendered sturm6 and sturm7 logs (9.6 and 10.2 with GPs only).
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.benchmarks import write_benchmark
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

#: measured before the parametric models (README of the previous release): predicted / observed mm
PREVIOUS = {("sturm2", "synthetic"): "15.4 / 38.4 (0.40)", ("sturm4", "synthetic"): "27.3 / 38.4 (0.71)",
            ("sturm6", "synthetic"): "38.7 / 35.7 (1.08)", ("sturm7", "synthetic"): "49.8 / 41.2 (1.21)",
            ("sturm2", "camera"): "2.3 / 1.6 (1.38)", ("sturm4", "camera"): "8.3 / 1.4 (6.05)",
            ("sturm6", "camera"): "20.7 / 2.2 (9.56)", ("sturm7", "camera"): "19.2 / 1.9 (10.15)"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arms", default="sturm2,sturm4,sturm6,sturm7")
    ap.add_argument("--modes", default="synthetic,camera")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--first", type=int, default=240, help="Learn from the first N steps (every 5th held out).")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="Write the result (benchmark contract) here.")
    args = ap.parse_args()
    print(f"end-effector prediction on held-out steps (every 5th of the first {args.first} of {args.steps}, then "
          "the rest); synthetic = paper noise and thresholds, camera = rendered frames with --theta auto")
    print(f"{'arm':8s} {'mode':9s} {'end-effector':12s} {'kinds':6s} {'pred median':>11s} {'obs noise median':>16s} "
          f"{'ratio':>6s}")
    rows = []
    figures: dict[str, float] = {}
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
                ds = dataset_from_tables(result.observations, result.actions, result.summary.parts)
                truth = [poses_from_tf(m.message) for m in L.LogReader(log).messages([C.TOPIC_GROUND_TRUTH])]
                first = min(args.first, len(ds.steps))
                held = np.zeros(len(ds.steps), dtype=bool)
                held[:first] = split_steps(first, FitParams().test_every)
                held[first:] = True
                test = np.flatnonzero(held)
                cells = [arm_name, mode]
                for kinds in ("gp", "auto"):
                    out = tmp / f"m-{kinds}"
                    # the paper's thresholds belong to the paper's noise; rendered frames are far less noisy
                    run_fit(tmp / "ex", out, FitParams(theta_auto=not synthetic, learn_steps=first, kinds=kinds))
                    doc = run_select(out)
                    schema = load_schema(out)
                    ee = doc.end_effector
                    assert ee is not None
                    pred = schema.predict(ds.actions[test], [ee])[ee]
                    k = ds.part_index(ee)
                    e_pred = [np.linalg.norm(pred[j, :3, 3] - truth[i][ee][:3, 3]) for j, i in enumerate(test)]
                    e_obs = [np.linalg.norm(ds.poses[k, i, :3, 3] - truth[i][ee][:3, 3]) for i in test if ds.seen[k, i]]
                    mp, mo = float(np.median(e_pred)), float(np.median(e_obs))
                    print(f"{arm_name:8s} {mode:9s} {ee:12s} {kinds:6s} {mp * 1e3:9.1f} mm {mo * 1e3:14.1f} mm "
                          f"{mp / mo:6.2f}", flush=True)
                    cells.append(f"{mp * 1e3:.1f} / {mo * 1e3:.1f} ({mp / mo:.2f})")
                    figures[f"{arm_name}.{mode}.{kinds}.ratio"] = mp / mo
                cells.append(PREVIOUS.get((arm_name, mode), "-"))
                rows.append(cells)
    if args.json:
        write_benchmark(args.json, name="prediction", title="End-effector prediction on held-out steps, against the "
                        "end-effector's own observation (median mm, ratio)", script="benchmarks/bench_prediction.py",
                        columns=["arm", "mode", "GPs only (--kinds gp)", "every kind (--kinds auto)",
                                 "previous release (GPs, README)"], rows=rows,
                        notes=["paper: prediction below the observation noise once trained (Fig. 15)",
                               "target: ratio <= 1.0 on rendered sturm6 and sturm7"], figures=figures)


if __name__ == "__main__":
    main()
