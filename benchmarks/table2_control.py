"""The paper's Table 2: following a 30-waypoint trajectory on the 4-DOF arm before and after its
middle limb is bent by 45 degrees, with a static and with an adaptively repaired body schema.

Per run (seed): a healthy babbling log of `--learn-steps` steps is recorded and the body schema
learned from it from scratch (fit + select); the engineered schema comes from the URDF
(`pipeline analytic`). A trajectory of 30 waypoints, reachable by construction (ground-truth
forward kinematics of a joint-space path through random configurations), is followed by IK on
the schema (`recorder follow`), and the error is the ground-truth distance of the hand to each
waypoint:

- (a) the unchanged arm with the initial schema;
- (b) the bent arm with the static schema;
- (c) the bent arm after `--adapt-steps` K steps of babbling with online adaptation (`Monitor`),
  then following (still adapting);
- (c') as (c), but a new local model goes on learning while it is valid, up to `--refine-to`
  samples (`MonitorParams.refine_to`; the paper's models stop at |D_train| = 30; beyond the paper);
- (c+) as (c'), with `--corrections` visual re-aiming steps per waypoint (beyond the paper).

In the fast mode the monitor uses the paper's thresholds (150 mm, 45 deg); on rendered logs 3 sigma
of the noise estimated when the schema was learned (as `--theta auto`) and `--trim 0.2`, as
`pipeline detect` recommends there.

Errors are mean +- 2 std over all waypoints of all runs, and in brackets 2 std of the per-run mean
errors (the paper's "two standard deviations of the errors obtained on 20 runs" reads either way).

    python benchmarks/table2_control.py [--runs 20] [--mode synthetic|camera] [--json FILE]
                                        [--jobs N | --scheduler ADDRESS|local:N]   (one task per run)
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io.benchmarks import write_benchmark
from pipeline.io.logs import LogReader
from pipeline.learn.analytic import analytic_document
from pipeline.learn.candidates import FitParams, fit_candidates
from pipeline.learn.dataset import dataset_from_tables
from pipeline.learn.schema import BodySchema, schema_from_candidates
from pipeline.learn.structure import NoValidTreeError
from pipeline.monitor import Monitor, MonitorParams
from pipeline.stages.engine import add_engine_arguments, engine_from_arguments
from pipeline.stages.extract import extract
from recorder.arms import load_arm
from recorder.babble import (
    PAPER_NOISE_DEG_PER_AXIS,
    PAPER_NOISE_MM_PER_AXIS,
    ObserveMode,
    RecordSettings,
    record,
)
from recorder.follow import FollowSettings, follow, make_trajectory
from recorder.scenarios import load_scenario

PAPER = {"a": "7.03 +- 10.87", "b": "189.35 +- 28.36", "c": "15.24 +- 1.86"}
BENT_NOW = """description: The middle limb is bent by 45 degrees from the first step.
events:
  - {step: 0, fault: bent, kind: deform-link, link: middle, bend_deg: 45}
"""
ROWS = (("a", "unchanged", "static"), ("b", "deformed", "static"), ("c", "deformed", "adaptive"),
        ("c'", "deformed", "adaptive, refining"), ("c+", "deformed", "adaptive, refining + corrections"))


def settings(mode: str, steps: int, seed: int) -> RecordSettings:
    if mode == "camera":
        return RecordSettings(steps=steps, seed=seed, observe=ObserveMode.CAMERA, teleport=True)
    return RecordSettings(steps=steps, seed=seed, observe=ObserveMode.SYNTHETIC, noise_mm=PAPER_NOISE_MM_PER_AXIS,
                          noise_deg=PAPER_NOISE_DEG_PER_AXIS, teleport=True)


def stat(errors: list[list[float]]) -> str:
    """mean +- 2 std over every waypoint of every run, and [+- 2 std of the per-run means]."""
    if not errors:
        return "-"
    e = np.concatenate([np.asarray(r) for r in errors]) * 1e3
    runs = np.array([np.mean(r) for r in errors]) * 1e3
    return f"{e.mean():.2f} +- {2 * e.std():.2f} [{2 * runs.std():.2f}]"


@dataclass(frozen=True)
class RunJob:
    """One run of the table (a task of the engine): learn, then follow for every row."""

    run: int
    mode: str
    learn_steps: int
    adapt_steps: int
    corrections: int
    refine_to: int


def run_one(job: RunJob) -> dict[str, Any]:
    """Per (start, row): the waypoint errors (m) of this run; and the follows left out or stale."""
    camera = job.mode == "camera"
    fit_params = FitParams(theta_auto=camera)
    monitor_params = MonitorParams()
    refining = MonitorParams(refine_to=job.refine_to)
    errors: dict[tuple[str, str], list[float]] = {}
    unrecovered = {"learned": 0, "engineered": 0}
    stale = {"learned": 0, "engineered": 0}
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        arm = load_arm("sturm4", fiducials=None, workdir=tmp)
        (tmp / "bent.yaml").write_text(BENT_NOW)
        healthy, bent = load_scenario("babble", arm), load_scenario(str(tmp / "bent.yaml"), arm)
        run = job.run
        log = tmp / f"learn-{run}.mcap"
        record(arm, healthy, settings(job.mode, job.learn_steps, run), log)
        ex = extract(log)
        ds = dataset_from_tables(ex.observations, ex.actions, ex.summary.parts)
        cs = fit_candidates(ds, fit_params)
        learned = schema_from_candidates(cs, ds)
        if camera:  # the paper's 150 mm / 45 deg belong to its 44 mm noise: judge by 3 sigma of ours
            monitor_params = MonitorParams(theta_t=cs.theta_t, theta_r_deg=float(np.degrees(cs.theta_r)), trim=0.2)
            refining = replace(monitor_params, refine_to=job.refine_to)
        engineered = BodySchema.from_document(analytic_document(LogReader(log).header()), tmp)
        traj = make_trajectory(arm, 30, run)
        for start, schema in (("learned", learned), ("engineered", engineered)):
            for key, _, kind in ROWS:
                if start == "engineered" and key == "c+":
                    continue
                rs = settings(job.mode, 1, 1000 + run)
                adaptive = kind.startswith("adaptive")
                fs = FollowSettings(record=rs, adapt_steps=job.adapt_steps if adaptive else 0,
                                    corrections=job.corrections if key == "c+" else 0)
                model = Monitor(schema, params=monitor_params if key == "c" else refining) if adaptive else schema
                try:
                    out = follow(arm, healthy if key == "a" else bent, model, traj, fs,
                                 tmp / f"f-{run}-{start}-{key}.mcap")
                except NoValidTreeError:  # an arm the monitor could not repair in time is a result
                    unrecovered[start] += 1
                    continue
                errors[(start, key)] = list(out.errors_m)
                stale[start] += out.stale_steps
    return {"errors": errors, "unrecovered": unrecovered, "stale": stale}


#: the previous release's rendered-camera means (mm), learned / engineered start (issue 11: row (c) 10.7 / 12.9)
PREVIOUS_CAMERA = {"c": "10.7 / 12.9"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--mode", choices=["synthetic", "camera"], default="synthetic",
                    help="synthetic: fast mode at the paper's noise; camera: rendered frames, OpenCV perception")
    ap.add_argument("--learn-steps", type=int, default=150, help="healthy babbling steps the schema is learned from")
    ap.add_argument("--adapt-steps", type=int, default=100, help="K: babbling steps with adaptation after the bend")
    ap.add_argument("--corrections", type=int, default=2, help="visual re-aiming steps per waypoint in row (c+)")
    ap.add_argument("--refine-to", type=int, default=100, help="training samples a new model grows to in (c'), (c+)")
    ap.add_argument("--json", type=Path, default=None, help="also write the table as JSON (the report's format)")
    add_engine_arguments(ap)
    args = ap.parse_args()
    camera = args.mode == "camera"
    engine = engine_from_arguments(args)
    t0 = time.perf_counter()
    jobs = [RunJob(run, args.mode, args.learn_steps, args.adapt_steps, args.corrections, args.refine_to)
            for run in range(args.runs)]

    def done(k: int, _result: dict[str, Any]) -> None:
        print(f"  run {k + 1}/{args.runs} done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)

    results = engine.map(run_one, jobs, on_done=done)
    errors: dict[tuple[str, str], list[list[float]]] = {(s, r[0]): [] for s in ("learned", "engineered") for r in ROWS}
    unrecovered = {"learned": 0, "engineered": 0}
    stale = {"learned": 0, "engineered": 0}
    for res in results:
        for (start, key), e in res["errors"].items():
            errors[(start, key)].append(e)
        for start in unrecovered:
            unrecovered[start] += res["unrecovered"][start]
            stale[start] += res["stale"][start]
    mode = "rendered camera" if camera else "fast mode at the paper's noise (44 mm / 15 deg RMS)"
    title = (f"Table 2 on sturm4 (middle limb bent by 45 deg), {mode}: control error in mm, mean +- 2 std over "
             f"{args.runs} runs x 30 waypoints [2 std of the run means]; schema learned from {args.learn_steps} "
             f"steps, K = {args.adapt_steps}")
    print(title)
    columns = ["body shape", "model", "ours, learned start", "ours, engineered start", "paper (Table 2)",
               "previous release (mean, learned / engineered)"]
    rows = []
    for key, shape, kind in ROWS:
        label = {"c'": f"adaptive, models grow to {args.refine_to} samples",
                 "c+": f"(c') + {args.corrections} visual corrections"}.get(key, kind)
        rows.append([shape, f"({key}) {label}", stat(errors[("learned", key)]),
                     stat(errors[("engineered", key)]) if key != "c+" else "-", PAPER.get(key, "-"),
                     PREVIOUS_CAMERA.get(key, "-") if camera else "-"])
    print(f"  {columns[0]:10s} {columns[1]:44s} {columns[2]:>26s} {columns[3]:>26s} {columns[4]:>17s}  previous")
    for r in rows:
        print(f"  {r[0]:10s} {r[1]:44s} {r[2]:>26s} {r[3]:>26s} {r[4]:>17s}  {r[5]}")
    notes = [f"adaptive follows left out because the schema had no valid tree after 300 babbling steps: {unrecovered}",
             f"commanded steps steered with the last valid tree while a repair was under way: {stale}",
             f"{time.perf_counter() - t0:.0f} s in all"]
    for n in notes:
        print(f"  {n}")
    if args.json:
        write_benchmark(args.json, name="table2" if not camera else "table2-camera", title=title,
                        script="benchmarks/table2_control.py", columns=columns, rows=rows, notes=notes)


if __name__ == "__main__":
    main()
