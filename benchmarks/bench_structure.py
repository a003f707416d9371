"""Structure from scratch across seeds: does the learned tree imply the true dependencies?

For every arm, observation mode and seed: record a babbling log, learn the body schema from its
first N steps for growing N, and check that for every pair of body parts the actions on the tree
path equal the joints really between them (parts on one link: none). Prints, per arm and mode,
the fraction of seeds with the exact structure at the full length and the median number of steps
it took (the smallest N tried that gave it).

    python benchmarks/bench_structure.py [--seeds 20] [--arms sturm2,sturm4,sturm6,sturm7,kuka_iiwa]
                                         (also URDF arms, e.g. pybullet_data:franka_panda/panda.urdf, with
                                         markers placed by --fiducials auto)
                                         [--joints J1,J2,...]   (a URDF arm's joints to babble; default:
                                         the arm chain read from the URDF's structure, no gripper)
                                         [--modes synthetic,camera] [--steps 200]
                                         [--jobs N | --scheduler ADDRESS|local:N]   (one task per seed)
                                         [--json FILE]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import BodySchemaError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.benchmarks import write_benchmark
from pipeline.learn.candidates import FitParams, fit_candidates
from pipeline.learn.dataset import dataset_from_tables
from pipeline.learn.evaluate import structure_mismatches
from pipeline.learn.schema import schema_from_candidates
from pipeline.stages.engine import add_engine_arguments, engine_from_arguments
from pipeline.stages.extract import extract
from recorder.arms import AUTO_FIDUCIALS, arm_label, is_urdf_arm, load_arm
from recorder.babble import (
    PAPER_NOISE_3D_DEG,
    PAPER_NOISE_3D_MM,
    PAPER_NOISE_DEG_PER_AXIS,
    PAPER_NOISE_MM_PER_AXIS,
    ObserveMode,
    RecordSettings,
    record,
)
from recorder.scenarios import load_scenario

#: the paper (2-DOF arm, its noise): "the body schema converges robustly within the first 10 observations"
PAPER = "2-DOF arm: converges within the first 10 observations"
#: the previous releases' exact fraction at N=100 steps, paper noise, synthetic mode (issue 11, then the
#: release before this change)
PREVIOUS = {"panda": "70-90 %, then 90 %", "xarm6": "70-90 %, then 85 %"}


def exact_structure(ds, n: int, truth: dict, tmp: Path, theta_auto: bool) -> bool:  # type: ignore[no-untyped-def]
    params = FitParams(theta_auto=theta_auto)
    rows_all = np.arange(n)
    test = rows_all[rows_all % params.test_every == params.test_every - 1]
    train = rows_all[rows_all % params.test_every != params.test_every - 1]
    try:
        schema = schema_from_candidates(fit_candidates(ds, params, rows=(train, test)), ds)
    except BodySchemaError:
        return False
    return not structure_mismatches(schema, truth)


@dataclass(frozen=True)
class SeedJob:
    """One log of the sweep (a task of the engine): the first prefix that gives the exact structure."""

    arm: str
    mode: str
    seed: int
    steps: int
    prefixes: tuple[int, ...]
    noise: tuple[float, float] | None = None  # synthetic mode: (mm, deg) per axis instead of the paper's, fit --theta auto
    joints: tuple[str, ...] | None = None  # a URDF arm's joints to babble (None: the arm chain, `load_arm`'s default)


def run_seed(job: SeedJob) -> tuple[bool, int | None, float]:
    """(exact at the full length, the smallest prefix with the exact structure, seconds)."""
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        arm = load_arm(job.arm, fiducials=AUTO_FIDUCIALS if is_urdf_arm(job.arm) else None, workdir=tmp,
                       joints=job.joints)
        scen = load_scenario("babble", arm)
        log = tmp / f"{job.seed}.mcap"
        synthetic = job.mode == "synthetic"
        settings = RecordSettings(
            steps=job.steps, seed=job.seed, observe=ObserveMode.SYNTHETIC if synthetic else ObserveMode.CAMERA,
            noise_mm=(job.noise[0] if job.noise else PAPER_NOISE_MM_PER_AXIS) if synthetic else 0.0,
            noise_deg=(job.noise[1] if job.noise else PAPER_NOISE_DEG_PER_AXIS) if synthetic else 0.0,
            dropout=0.1 if synthetic else 0.0, teleport=True)
        record(arm, scen, settings, log)
        truth = L.LogReader(log).header().json_attachment(C.ATTACHMENT_GROUND_TRUTH)
        result = extract(log)
        ds = dataset_from_tables(result.observations, result.actions, result.summary.parts)
        auto = not synthetic or job.noise is not None  # paper thresholds for paper noise; else 3 sigma from the data
        first = next((n for n in job.prefixes if exact_structure(ds, n, truth, tmp / f"m{job.seed}_{n}", auto)), None)
        exact = first == job.steps or (first is not None and exact_structure(ds, job.steps, truth, tmp / "full", auto))
    return exact, first, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--arms", default="sturm2,sturm4,sturm6,sturm7,kuka_iiwa")
    ap.add_argument("--modes", default="synthetic,camera")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--json", dest="json_path", type=Path, default=None)
    ap.add_argument("--noise", type=float, nargs=2, default=None, metavar=("MM", "DEG"),
                    help="synthetic mode: this noise per axis instead of the paper's, with --theta auto")
    ap.add_argument("--joints", default=None, help="comma-separated joints to babble on the URDF arms "
                    "(default: the arm chain read from the URDF's structure, its gripper left out)")
    add_engine_arguments(ap)
    args = ap.parse_args()
    joints = None if args.joints is None else tuple(j.strip() for j in args.joints.split(",") if j.strip())
    engine = engine_from_arguments(args)
    prefixes = tuple([n for n in (25, 50, 100, 150, 200, 300, 400) if n < args.steps] + [args.steps])
    print(f"structure from scratch, {args.seeds} seeds, prefixes {list(prefixes)} steps; synthetic = paper noise "
          f"({PAPER_NOISE_3D_MM:.0f} mm / {PAPER_NOISE_3D_DEG:.0f} deg RMS, 10 % dropout) with the paper's thresholds; "
          f"camera = rendered frames with --theta auto; on {engine.describe()}"
          + (f"; synthetic noise here {args.noise[0]:g} mm / {args.noise[1]:g} deg per axis with --theta auto"
             if args.noise else ""))
    print(f"{'arm':10s} {'mode':9s} {'exact':>6s} {'median steps':>13s} {'worst':>6s} {'s/seed':>7s}  previous")
    rows = []
    for arm_name in args.arms.split(","):
        for mode in args.modes.split(","):
            jobs = [SeedJob(arm_name, mode, seed, args.steps, prefixes,
                            None if args.noise is None else tuple(args.noise), joints if is_urdf_arm(arm_name) else None)
                    for seed in range(args.seeds)]
            results = engine.map(run_seed, jobs)
            exact = sum(r[0] for r in results)
            needed = [r[1] for r in results if r[1] is not None]
            per_seed = sum(r[2] for r in results) / args.seeds  # task time, whatever ran in parallel
            med = f"{int(np.median(needed))}" if needed else "-"
            worst = f"{max(needed)}" if needed else "-"
            prev = PREVIOUS.get(arm_label(arm_name), "-") if mode == "synthetic" and args.steps == 100 \
                and args.noise is None else "-"
            print(f"{arm_label(arm_name):10s} {mode:9s} {exact / args.seeds:6.0%} {med:>13s} {worst:>6s} "
                  f"{per_seed:7.1f}  {prev}", flush=True)
            rows.append([arm_label(arm_name), mode, f"{exact}/{args.seeds}", med, worst, round(per_seed, 1), prev])
    print(f"paper: {PAPER}")
    if args.json_path is not None:
        noise = (f"{args.noise[0]:g} mm / {args.noise[1]:g} deg per axis, --theta auto" if args.noise else
                 f"the paper's noise ({PAPER_NOISE_3D_MM:.0f} mm / {PAPER_NOISE_3D_DEG:.0f} deg RMS, 10 % dropout) "
                 "with its thresholds")
        write_benchmark(args.json_path, name="structure", title=f"Structure from scratch at N={args.steps} steps",
                        script="benchmarks/bench_structure.py",
                        columns=["arm", "mode", "exact at N", "median steps to exact", "worst", "seconds per seed",
                                 "previous release (exact at N=100)"],
                        rows=rows,
                        notes=[f"synthetic mode: {noise}; camera mode: rendered frames, --theta auto; prefixes "
                               f"{list(prefixes)}", f"paper: {PAPER}"],
                        figures={"exact_fraction": {f"{r[0]} {r[1]}": r[2] for r in rows}})


if __name__ == "__main__":
    main()
