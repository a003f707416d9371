"""The paper's Table 1: recovery times after a failure, its repair and the same failure again.

For each scenario (blocked-joint, deformed-limb) and seed, a 400-step log is recorded (four blocks
of 100 steps: healthy, fault, repaired, fault again; the paper sampled such blocks from two
recorded logs, we record one log per seed) and replayed through the monitor. Rows:

- paper protocol: fast mode at the paper's noise, |D_train| 30, |D_test| 15, 150 mm / 45 deg, the
  paper's window test, an engineered start: the analytic schema from the log's URDF (`pipeline analytic`);
- ours: the same data learned from scratch by `pipeline detect` with its defaults (the sequential
  test, `--test cusum`; on rendered frames with the docs' `--theta auto --trim 0.2`);
- the previous release's figures (its results page) and the paper's, printed beside them.

Delays and recovery times are given as mean +- std and median over the seeds, and the fraction of seeds
whose first detection named an edge moved by the faulty joint (or at the deformed link).

False detections are counted on fault-free babble logs of 1,000 steps. `--json FILE` also writes
the table (our rows beside the paper's) as a benchmark result for `pipeline report --benchmarks`.

    python benchmarks/table1_detect.py [--seeds 20] [--babble-seeds 5] [--arm sturm6] [--json FILE]
                                       [--mode synthetic|camera] [--ours-test cusum|window]
                                       [--jobs N | --scheduler ADDRESS|local:N]

Each log (scenario and seed) is one task: ``--scheduler local:2`` runs them on a Dask LocalCluster,
``--scheduler tcp://HOST:8786`` on a cluster (the workers need this package installed).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io import contracts as C
from pipeline.io.benchmarks import write_benchmark
from pipeline.io.logs import LogReader
from pipeline.learn.analytic import analytic_document
from pipeline.learn.dataset import dataset_from_tables
from pipeline.learn.schema import BodySchema
from pipeline.monitor import Monitor, MonitorParams, dataset_steps
from pipeline.stages.detect import dataset_uncertainty, match_events
from pipeline.stages.engine import add_engine_arguments, engine_from_arguments
from pipeline.stages.extract import extract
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

COLUMNS = ["scenario", "row", "visibility", "detection delay", "after failure", "after repair", "same failure",
           "end-effector error after recovery"]
PAPER = {"blocked-joint": ("91.9 %", "16.50 +- 1.20", "0.45 +- 0.86", "0.65 +- 1.15", "about 51 mm (1.16 x noise)"),
         "deformed-limb": ("79.0 %", "20.20 +- 1.96", "11.10 +- 0.83", "12.10 +- 1.64", "about 47 mm (1.07 x noise)")}


def settings(steps: int, seed: int, camera: bool) -> RecordSettings:
    if camera:
        return RecordSettings(steps=steps, seed=seed, observe=ObserveMode.CAMERA, teleport=True)
    return RecordSettings(steps=steps, seed=seed, observe=ObserveMode.SYNTHETIC, noise_mm=PAPER_NOISE_MM_PER_AXIS,
                          noise_deg=PAPER_NOISE_DEG_PER_AXIS, dropout=0.1, teleport=True)


def replay(ds, params: MonitorParams, schema: BodySchema | None):  # type: ignore[no-untyped-def]
    monitor = Monitor(schema, params=params) if schema is not None else Monitor(params=params, parts=list(ds.parts))
    ee = []
    for (step, actions, obs), sigma in zip(dataset_steps(ds), dataset_uncertainty(ds)):
        ee.append(monitor.update(step, actions, obs, uncertainty=sigma).status.end_effector_error_t)
    return monitor.events, np.array(ee)


@dataclass(frozen=True)
class SeedJob:
    """One log of the sweep: record it, extract it, replay it for every row (a task of the engine)."""

    arm: str
    scenario: str
    steps: int
    seed: int
    camera: bool
    paper: MonitorParams
    ours: MonitorParams


def rows_to_run(job: SeedJob, engineered: BodySchema):  # type: ignore[no-untyped-def]
    out = [] if job.camera else [("paper protocol", job.paper, engineered)]
    return out + [("ours (scratch, defaults)", job.ours, None)]


def run_seed(job: SeedJob) -> dict[str, Any]:
    """Per row: the matched ground-truth events and end-effector errors; and the observation noise."""
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        arm = load_arm(job.arm, fiducials=None, workdir=tmp)
        log = tmp / f"{job.scenario}-{job.seed}.mcap"
        record(arm, load_scenario(job.scenario, arm), settings(job.steps, job.seed, job.camera), log)
        engineered = BodySchema.from_document(analytic_document(LogReader(log).header()), tmp)
        result = extract(log)
        ds = dataset_from_tables(result.observations, result.actions, result.summary.parts)
        truth = result.summary.ground_truth_events or []
        out: dict[str, Any] = {"noise_mm": observation_noise(log, ds, engineered.end_effector) * 1e3, "rows": {}}
        for name, params, schema in rows_to_run(job, engineered):
            events, ee = replay(ds, params, schema)
            matched = [r.model_dump() for r in match_events(events, truth, int(ds.steps[-1])).matched] if truth else []
            out["rows"][name] = {"events": len(events), "matched": matched, "ee": ee,
                                 "visibility": float(ds.seen[1:].mean()),
                                 "localised": localised_right(events, truth)}
        return out


def localised_right(events: list[Any], truth: list[dict[str, Any]]) -> bool | None:
    """Whether the first detection after the first fault named an edge the fault acts on: one moved by
    the blocked joint, or one at the deformed link (None: no fault in the log)."""
    if not truth:
        return None
    start = int(truth[0]["step"])
    stop = int(truth[1]["step"]) if len(truth) > 1 else None
    first = next((e for e in events if e.detected_step >= start and (stop is None or e.detected_step < stop)), None)
    if first is None:
        return False
    joint, link = truth[0].get("joint"), truth[0].get("link")
    return any((joint is not None and joint in e.actions) or (link is not None and link in (e.parent, e.child))
               for e in first.mismatching)


def observation_noise(log: Path, ds, part: str) -> float:  # type: ignore[no-untyped-def]
    """RMS 3D error (m) of the part's observed position against the ground truth, over the steps seen."""
    truth = [poses_from_tf(m.message)
             for m in LogReader(log).messages([C.TOPIC_GROUND_TRUTH])]
    k = ds.part_index(part)
    d = [np.linalg.norm(ds.poses[k, i, :3, 3] - truth[int(s)][part][:3, 3]) for i, s in enumerate(ds.steps)
         if ds.seen[k, i]]
    return float(np.sqrt(np.mean(np.square(d))))


def fmt(values: list[float]) -> str:
    v = np.array([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return "-"
    missing = len(values) - v.size
    return (f"{v.mean():.2f} +- {v.std():.2f} (median {np.median(v):g})"
            + (f" ({missing} not recovered)" if missing else ""))


#: the previous release's results page: fast mode, the full protocol (20 seeds, 5 fault-free logs) with
#: detect's defaults then (the sequential test with the switch test at a margin of 1 nat and the
#: change-point start, its noise model from one split's held-out steps; a change acted on inside an
#: open detection scored at that detection's replacement);
#: camera mode, `--seeds 2 --babble-seeds 1`, the window test with speculative replacements (the repair
#: and the repeat counted 0 when the remembered model took over within the step the tree turned invalid):
#: delay, after failure, after repair, same failure
PREVIOUS = {("synthetic", "blocked-joint"): ("5.15 +- 2.24", "11.30 +- 2.28", "1.05 +- 1.40", "0.60 +- 0.86"),
            ("synthetic", "deformed-limb"): ("3.15 +- 1.15", "10.30 +- 2.26", "0.95 +- 1.02", "1.05 +- 0.80"),
            ("camera", "blocked-joint"): ("21.00 +- 3.00", "21.50 +- 2.50", "0.00 +- 0.00", "0.00 +- 0.00"),
            ("camera", "deformed-limb"): ("19.00 +- 1.00", "25.00 +- 5.00", "0.00 +- 0.00", "0.00 +- 0.00")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--babble-seeds", type=int, default=5)
    ap.add_argument("--arm", default="sturm6")
    ap.add_argument("--ours-test", choices=["cusum", "window"], default=MonitorParams().test,
                    help="the test of our row (default: detect's default)")
    ap.add_argument("--mode", choices=["synthetic", "camera"], default="synthetic",
                    help="camera: rendered frames; our row then uses --theta auto --trim 0.2 and the paper row "
                         "(its thresholds belong to its noise) is left out")
    ap.add_argument("--json", dest="json_path", type=Path, default=None,
                    help="also write the table as a benchmark result (JSON) for `pipeline report --benchmarks`")
    add_engine_arguments(ap)
    args = ap.parse_args()
    engine = engine_from_arguments(args)
    camera = args.mode == "camera"
    paper_params = MonitorParams(test="window")
    ours = MonitorParams(test=args.ours_test, theta_auto=camera, trim=0.2 if camera else 0.0)
    mode = "rendered camera" if camera else "fast mode at the paper's noise"
    print(f"Table 1 on {args.arm}, {mode}, {args.seeds} seeds; recovery times in steps "
          f"(mean +- std); engineered start = the analytic schema from the URDF; on {engine.describe()}")
    t0 = time.perf_counter()
    jobs = [SeedJob(args.arm, scenario, 400, seed, camera, paper_params, ours)
            for scenario in ("blocked-joint", "deformed-limb") for seed in range(args.seeds)]
    jobs += [SeedJob(args.arm, "babble", 1000, 500 + seed, camera, paper_params, ours)
             for seed in range(args.babble_seeds)]
    results = engine.map(run_seed, jobs)
    seconds = time.perf_counter() - t0
    header = f"{'scenario':14s} {'row':22s} {'visibility':>10s} {'delay':>14s} {'after failure':>16s} " \
             f"{'after repair':>16s} {'same failure':>16s} {'EE err after rec.':>17s}"
    print(header)
    table: list[list[str]] = []
    for scenario in ("blocked-joint", "deformed-limb"):
        rows: dict[str, tuple[list[Any], ...]] = {}
        right: dict[str, list[bool]] = {}
        noise: list[float] = []
        for job, res in zip(jobs, results):
            if job.scenario != scenario:
                continue
            noise.append(res["noise_mm"])
            for name, r in res["rows"].items():
                vis, delay, fail, rep, again, err = rows.setdefault(name, ([], [], [], [], [], []))
                right.setdefault(name, []).append(bool(r["localised"]))
                m = r["matched"]
                vis.append(r["visibility"])
                delay.append(m[0]["delay"])
                fail.append(m[0]["recovery_time"])
                rep.append(m[1]["recovery_time"])
                again.append(m[2]["recovery_time"])
                rec = m[0]["recovered_step"]
                ee = r["ee"]
                err.append(float(np.nanmedian(ee[rec:200])) * 1e3 if rec is not None and rec < 200 else None)
        rms = float(np.mean(noise))
        for name, (vis, delay, fail, rep, again, err) in rows.items():
            e = [x for x in err if x is not None]
            cell = f"{fmt(err)} mm ({np.mean(e) / rms:.2f} x noise)" if e else "-"
            where = f"right edge {sum(right[name])}/{len(right[name])}"
            print(f"{scenario:14s} {name:22s} {np.mean(vis):10.1%} {fmt(delay):>14s} {fmt(fail):>16s} "
                  f"{fmt(rep):>16s} {fmt(again):>16s} {cell:>30s}  {where}")
            table.append([scenario, f"{name}, {args.seeds} seeds; {where}", f"{np.mean(vis):.1%}", fmt(delay),
                          fmt(fail), fmt(rep), fmt(again), cell])
        print(f"{scenario:14s} our observation noise of the end-effector: {rms:.1f} mm RMS (3D)")
        p = PAPER[scenario]
        print(f"{scenario:14s} {'paper (Table 1)':22s} {p[0]:>10s} {'-':>14s} {p[1]:>16s} {p[2]:>16s} {p[3]:>16s} "
              f"{p[4]:>17s}")
        table.append([scenario, "paper (Table 1)", p[0], "-", p[1], p[2], p[3], p[4]])
        prev = PREVIOUS[(args.mode, scenario)]
        print(f"{scenario:14s} {'previous release':22s} {'-':>10s} {prev[0]:>14s} {prev[1]:>16s} {prev[2]:>16s} "
              f"{prev[3]:>16s} {'-':>17s}")
        what = ("sequential test, 20 seeds" if args.mode == "synthetic" else "window test, scratch, spec.; 2 seeds")
        table.append([scenario, f"previous release ({what})", "-", *prev, "-"])
    false: dict[str, int] = {}
    for job, res in zip(jobs, results):
        if job.scenario == "babble":
            for name, r in res["rows"].items():
                false[name] = false.get(name, 0) + r["events"]
    false_line = (f"false detections on fault-free babble ({args.babble_seeds} logs x 1,000 steps): "
                  + ", ".join(f"{k}: {v}" for k, v in false.items()))
    print(false_line)
    protocol = (f"protocol run: {args.seeds} seeds per scenario and {args.babble_seeds} fault-free logs"
                + (" (the paper's protocol: 20 and 5)" if (args.seeds, args.babble_seeds) != (20, 5) else "")
                + f"; took {seconds / 60:.1f} min on {engine.describe()}")
    print(protocol)
    if args.json_path is not None:
        write_result(args, table, [
            f"{args.arm}, {mode}; recovery times in steps (mean +- std over seeds, and the median); our row: "
            f"`pipeline detect`'s defaults learned from scratch (--test {args.ours_test}"
            + (", --theta auto --trim 0.2" if camera else "") + "); engineered start = the analytic schema from the "
            "URDF; the paper sampled its four blocks of 100 steps from two recorded logs, we record one 400-step log "
            "per seed; a recovery time counts from the ground-truth step to a valid tree that held",
            false_line, protocol])


def write_result(args: argparse.Namespace, rows: list[list[str]], notes: list[str]) -> None:
    """The table as a benchmark result, written atomically."""
    write_benchmark(args.json_path, name="table1-camera" if args.mode == "camera" else "table1",
                    title="Table 1: recovery after a failure, its repair and the same failure again",
                    script="benchmarks/table1_detect.py", columns=COLUMNS, rows=rows, notes=notes)


if __name__ == "__main__":
    main()
