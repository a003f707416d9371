"""False alarms on fault-free babbling, and how fast a camera move is repaired, on every built-in arm.

For every arm and seed, two fast-mode logs at the paper's noise (teleported motion, 10 % dropout)
are recorded and replayed by `pipeline detect` as a user runs it (learned from scratch, the default
parameters): `--steps` steps of fault-free babbling, where any detection is a false alarm, and the
built-in `camera-moved` scenario, where the figure is the number of steps from the move to a
valid tree again (the recovery time of the matched event; the issue's target is 40 steps).

    python benchmarks/bench_faults.py [--seeds 20] [--arms sturm2,sturm4,sturm6,sturm7,kuka_iiwa]
                                      [--steps 400] [--jobs N | --scheduler ADDRESS|local:N] [--json FILE]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io.benchmarks import write_benchmark
from pipeline.monitor import MonitorParams
from pipeline.stages.detect import run_detect
from pipeline.stages.engine import add_engine_arguments, engine_from_arguments

#: the previous release's figures (issue 11): sturm6 took 59 steps and kuka_iiwa 41 to repair a camera
#: move on fast-mode logs at the paper's noise; one sturm6 seed reported a false body change
PREVIOUS = {"camera repair steps": {"sturm6": 59, "kuka_iiwa": 41}}


@dataclass(frozen=True)
class Job:
    arm: str
    seed: int
    steps: int


def run_job(job: Job) -> dict[str, Any]:
    from recorder.arms import load_arm
    from recorder.babble import (
        PAPER_NOISE_DEG_PER_AXIS,
        PAPER_NOISE_MM_PER_AXIS,
        ObserveMode,
        RecordSettings,
        record,
    )
    from recorder.scenarios import load_scenario

    out: dict[str, Any] = {"arm": job.arm, "seed": job.seed}
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        arm = load_arm(job.arm, fiducials=None, workdir=tmp)
        settings = RecordSettings(steps=job.steps, seed=job.seed, observe=ObserveMode.SYNTHETIC,
                                  noise_mm=PAPER_NOISE_MM_PER_AXIS, noise_deg=PAPER_NOISE_DEG_PER_AXIS, dropout=0.1,
                                  teleport=True)
        for scenario in ("babble", "camera-moved"):
            log = tmp / f"{scenario}.mcap"
            record(arm, load_scenario(scenario, arm), settings, log)
            s = run_detect(log, tmp / f"run-{scenario}", MonitorParams(), cache_root=tmp / "cache")
            if scenario == "babble":
                out["false_alarms"] = s.n_events
                out["false_alarm_steps"] = [e.detected_step for e in s.events]
            else:
                gt = s.ground_truth
                row = gt.matched[0] if gt is not None and gt.matched else None
                out["camera_detected"] = bool(row is not None and row.detected)
                out["camera_repair"] = None if row is None else row.recovery_time
                out["camera_false"] = 0 if gt is None else gt.false_detections
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--arms", default="sturm2,sturm4,sturm6,sturm7,kuka_iiwa")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--json", dest="json_path", type=Path, default=None)
    add_engine_arguments(ap)
    args = ap.parse_args()
    engine = engine_from_arguments(args)
    arms = args.arms.split(",")
    jobs = [Job(a, s, args.steps) for a in arms for s in range(args.seeds)]
    t0 = time.perf_counter()
    results = engine.map(run_job, jobs)
    rows, notes = [], []
    print(f"{args.seeds} seeds x {args.steps} steps per arm, fast mode at the paper's noise, from scratch, on "
          f"{engine.describe()} ({time.perf_counter() - t0:.0f} s)")
    print(f"{'arm':10s} {'false alarms':>12s} {'camera detected':>16s} {'repair median':>14s} {'max':>5s} "
          f"{'<= 40 steps':>11s}  previous")
    for arm in arms:
        mine = [r for r in results if r["arm"] == arm]
        false = sum(r["false_alarms"] + r["camera_false"] for r in mine)
        detected = sum(r["camera_detected"] for r in mine)
        repairs = [r["camera_repair"] for r in mine if r["camera_repair"] is not None]
        within = sum(1 for x in repairs if x <= 40)
        med = float(np.median(repairs)) if repairs else float("nan")
        worst = max(repairs) if repairs else None
        prev = PREVIOUS["camera repair steps"].get(arm)
        print(f"{arm:10s} {false:12d} {detected:>10d}/{len(mine):<5d} {med:14.1f} {worst if worst is not None else '-':>5} "
              f"{within:>5d}/{len(mine):<5d}  {prev if prev is not None else '-'}")
        where = [(r["seed"], r["false_alarm_steps"]) for r in mine if r["false_alarms"]]
        if where:
            print(f"  false alarms (seed, steps): {where}")
        rows.append([arm, false, f"{detected}/{len(mine)}", med, worst, f"{within}/{len(mine)}",
                     prev if prev is not None else "-"])
    notes.append(f"{args.seeds} seeds x {args.steps} steps per arm; false alarms = detections on fault-free babble "
                 "plus detections before the camera moves; repair = steps from the move to a valid tree again")
    if args.json_path is not None:
        write_benchmark(args.json_path, name="faults", title="False alarms and camera-move repair on every built-in arm",
                        script="benchmarks/bench_faults.py",
                        columns=["arm", "false alarms", "camera move detected", "repair steps (median)", "max",
                                 "repaired within 40 steps", "previous release (steps)"],
                        rows=rows, notes=notes,
                        figures={"false_alarms": sum(r[1] for r in rows)})


if __name__ == "__main__":
    main()
