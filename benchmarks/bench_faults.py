"""False alarms on fault-free babbling, and how fast a camera move is repaired, on every built-in arm.

For every arm and seed, in fast mode, two logs at the paper's noise (teleported motion, 10 % dropout)
are recorded and replayed by `pipeline detect` as a user runs it (learned from scratch, the default
parameters): `--steps` steps of fault-free babbling, where any detection is a false alarm, and the
built-in `camera-moved` scenario, where the figure is the number of steps from the move to a
valid tree again (the recovery time of the matched event; the issue's target is 40 steps).
In camera mode (rendered frames through marker detection) only the fault-free log is recorded:
there the figure is the false alarms, with the parameters the DVC pipeline's `detect` uses on
rendered frames and the docs give for camera logs (`--theta auto --trim 0.2`: the paper's 150 mm and
45 degrees belong to its 44 mm noise, and on millimetre-accurate poses they let a rigid model pass
for a joint, which fails once the babbling moves that joint further).

    python benchmarks/bench_faults.py [--seeds 20] [--arms sturm2,sturm4,sturm6,sturm7,kuka_iiwa]
                                      (also URDF arms, e.g. pybullet_data:xarm/xarm6_robot.urdf, with
                                      markers placed by --fiducials auto)
                                      [--joints J1,J2,...]   (a URDF arm's joints to babble; default:
                                      the arm chain read from the URDF's structure, no gripper)
                                      [--modes synthetic,camera] [--camera-seeds K]
                                      [--steps 400] [--jobs N | --scheduler ADDRESS|local:N] [--json FILE]
"""
from __future__ import annotations

import argparse
import sys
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
from recorder.arms import AUTO_FIDUCIALS, arm_label, is_urdf_arm, load_arm

#: the previous release's figures: median steps to repair a camera move and how many of 20 seeds took
#: at most 40 (fast mode, the paper's noise); before the joint models, sturm6 took 59 steps and kuka_iiwa
#: 41, and one sturm6 seed reported a false body change
PREVIOUS = {"camera repair steps": {"sturm2": "28 (19/20)", "sturm4": "28 (20/20)", "sturm6": "28.5 (20/20)",
                                    "sturm7": "27 (20/20)", "kuka_iiwa": "32 (19/20)", "xarm6": "40 (12/20)"},
            # rendered fault-free logs, 20 seeds, --theta auto --trim 0.2: false alarms (logs with any)
            "camera false alarms": {"sturm2": "0", "sturm4": "0", "sturm6": "0", "sturm7": "0", "kuka_iiwa": "0",
                                    "xarm6": "6 (3 logs)"}}


@dataclass(frozen=True)
class Job:
    arm: str
    seed: int
    steps: int
    mode: str = "synthetic"
    joints: tuple[str, ...] | None = None  # a URDF arm's joints to babble (None: the arm chain, `load_arm`'s default)


def run_job(job: Job) -> dict[str, Any]:
    from recorder.babble import (
        PAPER_NOISE_DEG_PER_AXIS,
        PAPER_NOISE_MM_PER_AXIS,
        ObserveMode,
        RecordSettings,
        record,
    )
    from recorder.scenarios import load_scenario

    out: dict[str, Any] = {"arm": job.arm, "seed": job.seed, "mode": job.mode}
    synthetic = job.mode == "synthetic"
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        arm = load_arm(job.arm, fiducials=AUTO_FIDUCIALS if is_urdf_arm(job.arm) else None, workdir=tmp,
                       joints=job.joints)
        if synthetic:
            settings = RecordSettings(steps=job.steps, seed=job.seed, observe=ObserveMode.SYNTHETIC,
                                      noise_mm=PAPER_NOISE_MM_PER_AXIS, noise_deg=PAPER_NOISE_DEG_PER_AXIS,
                                      dropout=0.1, teleport=True)
        else:
            settings = RecordSettings(steps=job.steps, seed=job.seed, observe=ObserveMode.CAMERA, teleport=True)
        for scenario in ("babble", "camera-moved") if synthetic else ("babble",):
            log = tmp / f"{scenario}.mcap"
            record(arm, load_scenario(scenario, arm), settings, log)
            params = MonitorParams() if synthetic else MonitorParams(theta_auto=True, trim=0.2)
            s = run_detect(log, tmp / f"run-{scenario}", params, cache_root=tmp / "cache")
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
    ap.add_argument("--modes", default="synthetic", help="synthetic (fast mode, both logs), camera (rendered babble)")
    ap.add_argument("--camera-seeds", type=int, default=None,
                    help="seeds in camera mode (default: --seeds); rendering 400 steps takes minutes per log")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--json", dest="json_path", type=Path, default=None)
    ap.add_argument("--joints", default=None, help="comma-separated joints to babble on the URDF arms "
                    "(default: the arm chain read from the URDF's structure, its gripper left out)")
    add_engine_arguments(ap)
    args = ap.parse_args()
    joints = None if args.joints is None else tuple(j.strip() for j in args.joints.split(",") if j.strip())
    engine = engine_from_arguments(args)
    arms = args.arms.split(",")
    modes = args.modes.split(",")
    unknown = set(modes) - {"synthetic", "camera"}
    if unknown:
        ap.error(f"--modes: unknown mode(s) {', '.join(sorted(unknown))}; expected synthetic and/or camera")
    seeds = {"synthetic": args.seeds, "camera": args.camera_seeds if args.camera_seeds is not None else args.seeds}
    jobs = [Job(a, s, args.steps, m, joints if is_urdf_arm(a) else None) for m in modes for a in arms for s in range(seeds[m])]
    t0 = time.perf_counter()

    def done(k: int, r: dict[str, Any]) -> None:  # a line per finished log pair: a sweep runs for hours
        print(f"[{k + 1}/{len(jobs)}] {r['arm']} {r['mode']} seed {r['seed']}: {r.get('false_alarms')} false "
              f"alarm(s), camera repair {r.get('camera_repair', '-')} ({time.perf_counter() - t0:.0f} s)",
              file=sys.stderr, flush=True)

    results = engine.map(run_job, jobs, on_done=done)
    rows, notes = [], []
    print(f"{', '.join(f'{seeds[m]} seeds ({m})' for m in modes)} x {args.steps} steps per arm at the paper's "
          f"noise (camera mode: rendered), from scratch, on {engine.describe()} ({time.perf_counter() - t0:.0f} s)")
    print(f"{'arm':10s} {'mode':10s} {'false alarms':>12s} {'camera detected':>16s} {'repair median':>14s} "
          f"{'max':>5s} {'<= 40 steps':>11s}  previous")
    for mode in modes:
        for arm in arms:
            label = arm_label(arm)
            mine = [r for r in results if r["arm"] == arm and r["mode"] == mode]
            false = sum(r["false_alarms"] + r.get("camera_false", 0) for r in mine)
            prev = PREVIOUS["camera repair steps"].get(label)
            if mode == "synthetic":
                detected = sum(r["camera_detected"] for r in mine)
                repairs = [r["camera_repair"] for r in mine if r["camera_repair"] is not None]
                within = sum(1 for x in repairs if x <= 40)
                med: float | str = float(np.median(repairs)) if repairs else float("nan")
                worst: int | str = max(repairs) if repairs else "-"
                cols = [f"{detected}/{len(mine)}", med, worst, f"{within}/{len(mine)}",
                        prev if prev is not None else "-"]
            else:
                cols = ["-", "-", "-", "-", PREVIOUS["camera false alarms"].get(label, "-")]
            print(f"{label:10s} {mode:10s} {false:12d} {cols[0]:>16s} {cols[1]!s:>14s} {cols[2]!s:>5s} "
                  f"{cols[3]:>11s}  {cols[4]}")
            slow = [(r["seed"], r["camera_repair"]) for r in mine if mode == "synthetic"
                    and (r["camera_repair"] is None or r["camera_repair"] > 40)]
            if slow:
                print(f"  camera move not repaired within 40 steps (seed, steps; None: never): {slow}")
            where = [(r["seed"], r["false_alarm_steps"]) for r in mine if r["false_alarms"]]
            if where:
                print(f"  false alarms (seed, steps): {where}")
            rows.append([label, mode, false, *cols])
    notes.append(f"{', '.join(f'{seeds[m]} seeds in {m} mode' for m in modes)}, {args.steps} steps per log; "
                 "false alarms = detections on fault-free babble plus (fast mode) detections before the camera "
                 "moves; repair = steps from the move to a valid tree again; camera mode records only the "
                 "fault-free log and detects with --theta auto --trim 0.2 (the rendered-frame parameters)")
    notes.append("previous release: median repair steps (seeds within 40 steps), in camera mode false alarms; "
                 "the release before the joint models: sturm6 59 and kuka_iiwa 41 steps to repair a camera move; "
                 "one sturm6 seed reported a false body change 82 steps before the move")
    if args.json_path is not None:
        write_benchmark(args.json_path, name="faults", title="False alarms and camera-move repair",
                        script="benchmarks/bench_faults.py",
                        columns=["arm", "mode", "false alarms", "camera move detected", "repair steps (median)", "max",
                                 "repaired within 40 steps",
                                 "previous release (fast: repair median, within 40; camera: false alarms)"],
                        rows=rows, notes=notes,
                        figures={"false_alarms": sum(r[2] for r in rows)})


if __name__ == "__main__":
    main()
