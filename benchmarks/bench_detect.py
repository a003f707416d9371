"""Speed of the replay with failure detection and adaptation (`pipeline detect`'s inner loop).

A 400-step sturm6 log with a blocked joint (fast mode at the paper's noise) is replayed through
`Monitor.update`, from scratch and from the engineered schema, with the sequential test (detect's
default) and the paper's window test, and the steps per second printed beside the previous
release's (the window test only; the paper gives no replay speed).
The baseline, in the same process, is what the monitor avoids: refitting everything every step
(all candidate local models on the latest |D_train| steps, then the spanning tree), timed on
`--baseline-steps` steps and reported per step.

    python benchmarks/bench_detect.py [--steps 400] [--baseline-steps 20] [--json FILE]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.io.logs import LogReader
from pipeline.learn.analytic import analytic_document
from pipeline.learn.candidates import FitParams, fit_candidates
from pipeline.learn.dataset import dataset_from_tables
from pipeline.learn.schema import BodySchema
from pipeline.learn.structure import NoValidTreeError, candidates_from_rows, select_tree
from pipeline.monitor import Monitor, MonitorParams, dataset_steps
from pipeline.stages.detect import dataset_uncertainty
from pipeline.stages.extract import extract
from recorder.arms import load_arm
from recorder.babble import (
    PAPER_NOISE_DEG_PER_AXIS,
    PAPER_NOISE_MM_PER_AXIS,
    ObserveMode,
    RecordSettings,
    record,
)
from recorder.scenarios import load_scenario

#: the previous release's results page (measured with a load average of 13.8 on 2 cores: compare the
#: ratios to the baseline, which ran in the same process)
PREVIOUS = {"from scratch, cusum test": "13 (382x)", "from the engineered schema, cusum test": "21 (594x)",
            "from scratch, window test": "9 (245x)", "from the engineered schema, window test": "18 (508x)"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--baseline-steps", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as a benchmark result (JSON)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        arm = load_arm("sturm6", fiducials=None, workdir=tmp)
        log = tmp / "blocked.mcap"
        record(arm, load_scenario("blocked-joint", arm),
               RecordSettings(steps=args.steps, seed=args.seed, observe=ObserveMode.SYNTHETIC,
                              noise_mm=PAPER_NOISE_MM_PER_AXIS, noise_deg=PAPER_NOISE_DEG_PER_AXIS,
                              dropout=0.1, teleport=True), log)
        ex = extract(log)
        ds = dataset_from_tables(ex.observations, ex.actions, ex.summary.parts)
        engineered = BodySchema.from_document(analytic_document(LogReader(log).header()), tmp)
        steps = list(zip(dataset_steps(ds), dataset_uncertainty(ds)))
        params = MonitorParams()
        rates = {}
        rows = []
        for test in ("cusum", "window"):
            p = MonitorParams(test=test)
            for start, make in (("from scratch", lambda p=p: Monitor(params=p, parts=list(ds.parts))),
                                ("from the engineered schema", lambda p=p: Monitor(engineered, params=p))):
                name = f"{start}, {test} test"
                monitor = make()
                t0 = time.perf_counter()
                for (step, actions, obs), sigma in steps:
                    monitor.update(step, actions, obs, uncertainty=sigma)
                seconds = time.perf_counter() - t0
                rates[name] = len(steps) / seconds
                rows.append([f"monitor, {name}", f"{rates[name]:.0f}", f"{seconds:.2f}", len(monitor.events),
                             monitor.n_models, PREVIOUS.get(name, "-")])
                print(f"monitor, {name}: {len(steps)} steps in {seconds:.2f} s = {rates[name]:.0f} steps/s, "
                      f"{len(monitor.events)} event(s), {monitor.n_models} models held "
                      f"(previous release: {PREVIOUS.get(name, '-')} steps/s)")
        fit = FitParams(theta_t=params.theta_t, theta_r_deg=params.theta_r_deg)
        t0 = time.perf_counter()
        k0 = params.learn_steps
        for k in range(k0, k0 + args.baseline_steps):
            window = np.arange(max(0, k - params.d_train), k + 1)
            train, test = window[:-params.d_test // 3], window[-params.d_test // 3:]
            cs = fit_candidates(ds, fit, rows=(train, test))
            try:
                select_tree(candidates_from_rows(cs.rows), list(ds.parts), root=ds.parts[0], theta_t=cs.theta_t,
                            theta_r=cs.theta_r)
            except NoValidTreeError:
                pass
        per_step = (time.perf_counter() - t0) / args.baseline_steps
        print(f"baseline, refit every candidate and the tree every step: {1 / per_step:.1f} steps/s "
              f"({per_step:.2f} s per step, timed on {args.baseline_steps} steps)")
        for name, rate in rates.items():
            print(f"  monitor {name} is {rate * per_step:.0f}x faster than the baseline")
    if args.json:
        import os

        from pipeline.io.benchmarks import write_benchmark

        rows = [[*r[:5], f"{rates[str(r[0]).removeprefix('monitor, ')] * per_step:.0f}x", r[5]] for r in rows]
        rows.append(["baseline: refit every candidate and the tree every step", f"{1 / per_step:.1f}",
                     f"{per_step:.2f} per step", "", "", "1x", "0.0 (28.84 s per step)"])
        write_benchmark(
            args.json, name="bench_detect", title="Speed of the monitor: replay with detection and adaptation",
            script="benchmarks/bench_detect.py",
            columns=["replay", "steps/s", "seconds", "events", "models held", "faster than the baseline",
                     "previous release (steps/s)"], rows=rows,
            notes=[f"a {args.steps}-step sturm6 blocked-joint log, fast mode at the paper's noise, one process; the "
                   f"baseline timed on {args.baseline_steps} steps in the same process",
                   f"load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"])


if __name__ == "__main__":
    main()
