"""A fleet of logs through `pipeline detect`: ``--scheduler local:2`` (a Dask LocalCluster of two
worker processes) against ``--jobs 1`` (one process), in the same run, on the same logs.

`--logs` fast-mode logs (`--steps` steps each, ``--motion teleport --observe synthetic``, every other
one with a blocked joint) are recorded first (not timed), then each command runs as a user runs it
(a subprocess, its own extraction cache, no report), and the wall-clock times give the speed-up.
Memory per worker is the peak resident memory of each worker process (``fleet.parquet``); to see
whether a task's memory grows with the log's length, a second, fresh cluster runs `--long-logs`
logs of `--long-steps` steps and its workers' peaks are printed beside the short logs'.

    python benchmarks/bench_fleet.py [--logs 40] [--steps 200] [--long-logs 2] [--long-steps 2000] [--json FILE]
                                     [--keep-logs DIR]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq

from pipeline.io.benchmarks import write_benchmark
from pipeline.stages.engine import Engine

DETECT_ARGS = ["--theta-t", "0.075", "--theta-r-deg", "18", "--no-report"]


def record_one(job: tuple[str, str, int, int, str]) -> str:
    """Record one fast-mode log (arm, scenario, steps, seed, path)."""
    arm_name, scenario, steps, seed, path = job
    from recorder.arms import load_arm
    from recorder.babble import ObserveMode, RecordSettings, record
    from recorder.scenarios import load_scenario

    with tempfile.TemporaryDirectory() as tmp:
        arm = load_arm(arm_name, fiducials=None, workdir=Path(tmp))
        record(arm, load_scenario(scenario, arm), RecordSettings(
            steps=steps, seed=seed, observe=ObserveMode.SYNTHETIC, noise_mm=10.0, noise_deg=3.0, dropout=0.1,
            teleport=True), Path(path))
    return path


def record_logs(directory: Path, arm: str, n: int, steps: int, seed0: int) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    jobs = [(arm, "blocked-joint" if k % 2 else "babble", steps, seed0 + k,
             str(directory / f"{arm}-{steps}-{seed0 + k:04d}.mcap")) for k in range(n)]
    missing = [j for j in jobs if not Path(j[4]).is_file()]
    Engine.from_options(jobs=2).map(record_one, missing)
    return [Path(j[4]) for j in jobs]


def detect(logs: list[Path], out: Path, engine: list[str]) -> tuple[float, list[dict]]:
    """Wall-clock seconds of one `pipeline detect` over the logs, and its fleet.parquet rows."""
    cmd = [str(Path(sys.executable).parent / "pipeline"), "detect", *map(str, logs), "-o", str(out), "--cache",
           str(out.with_name(out.name + "-cache")), *engine, *DETECT_ARGS]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd[:3])} ... {' '.join(engine)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return seconds, pq.read_table(out / "fleet.parquet").to_pylist()


def concurrency(rows: list[dict], wall_s: float) -> float:
    """Task-seconds per wall-clock second: how many tasks were in flight on average."""
    return sum(r["seconds"] for r in rows) / wall_s


def per_worker(rows: list[dict]) -> dict[str, float]:
    out: dict[str, float] = {}
    for r in rows:
        out[r["worker"]] = max(out.get(r["worker"], 0.0), r["peak_rss_mb"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=40)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--arm", default="sturm4")
    ap.add_argument("--workers", type=int, default=2, help="LocalCluster workers (--scheduler local:N)")
    ap.add_argument("--long-logs", type=int, default=2, help="logs of the memory check (0: skip it)")
    ap.add_argument("--long-steps", type=int, default=2000)
    ap.add_argument("--json", dest="json_path", type=Path, default=None)
    ap.add_argument("--keep-logs", type=Path, default=None,
                    help="record the logs into this directory, reusing those already there (same settings)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        t0 = time.perf_counter()
        logs = record_logs(args.keep_logs or tmp / "logs", args.arm, args.logs, args.steps, 0)
        print(f"recorded {len(logs)} logs of {args.steps} steps ({args.arm}, fast mode, teleport) in "
              f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
        load_before = os.getloadavg()[0]
        serial_s, serial_rows = detect(logs, tmp / "jobs1", ["--jobs", "1"])
        dask_s, dask_rows = detect(logs, tmp / "dask", ["--scheduler", f"local:{args.workers}"])
        load_after = os.getloadavg()[0]
        same = [(a["detected_steps"], a["status"]) for a in serial_rows] == [(b["detected_steps"], b["status"])
                                                                               for b in dask_rows]
        short_mem = per_worker(dask_rows)
        long_mem: dict[str, float] = {}
        if args.long_logs:
            long_logs = record_logs((args.keep_logs or tmp) / "long", args.arm, args.long_logs, args.long_steps, 1000)
            _, long_rows = detect(long_logs, tmp / "dask-long", ["--scheduler", f"local:{args.workers}"])
            long_mem = per_worker(long_rows)
    speedup = serial_s / dask_s
    steps = sum(r["steps"] or 0 for r in serial_rows)
    print(f"{args.logs} logs x {args.steps} steps ({args.arm}), extract + detect per log, one process vs "
          f"a LocalCluster of {args.workers} workers, same run:")
    print(f"  --jobs 1              {serial_s:7.1f} s  ({steps / serial_s:6.0f} steps/s)  "
          f"tasks in flight {concurrency(serial_rows, serial_s):.2f}")
    print(f"  --scheduler local:{args.workers}   {dask_s:7.1f} s  ({steps / dask_s:6.0f} steps/s)  "
          f"tasks in flight {concurrency(dask_rows, dask_s):.2f}  speed-up {speedup:.2f}x (cluster start-up "
          "included)")
    print(f"  1-minute load average of the machine ({os.cpu_count()} cores) before and after: {load_before:.1f}, "
          f"{load_after:.1f} (other processes share the cores: the speed-up is bounded by the cores left)")
    print(f"  same detections in both: {same}")
    print(f"  peak memory per worker, {args.steps}-step logs: "
          + ", ".join(f"{mb:.0f} MB" for mb in short_mem.values())
          + f" (one process: {max(r['peak_rss_mb'] for r in serial_rows):.0f} MB)")
    if long_mem:
        print(f"  peak memory per worker, {args.long_steps}-step logs: "
              + ", ".join(f"{mb:.0f} MB" for mb in long_mem.values()))
    if args.json_path is not None:
        rows = [["--jobs 1", round(serial_s, 1), round(steps / serial_s), 1.0,
                 round(max(r["peak_rss_mb"] for r in serial_rows))],
                [f"--scheduler local:{args.workers}", round(dask_s, 1), round(steps / dask_s), round(speedup, 2),
                 round(max(short_mem.values()))]]
        notes = [f"{args.logs} fast-mode logs of {args.steps} steps ({args.arm}), extraction and detection per log; "
                 "wall-clock of the whole command, cluster start-up included", f"same detections: {same}",
                 f"tasks in flight: {concurrency(serial_rows, serial_s):.2f} (--jobs 1), "
                 f"{concurrency(dask_rows, dask_s):.2f} (Dask)",
                 f"load average before and after: {load_before:.1f}, {load_after:.1f} on {os.cpu_count()} cores"]
        if long_mem:
            notes.append(f"peak memory per worker on {args.long_steps}-step logs: "
                         + ", ".join(f"{mb:.0f} MB" for mb in long_mem.values()))
        write_benchmark(args.json_path, name="fleet", title="A fleet of logs: Dask LocalCluster against one process",
                        script="benchmarks/bench_fleet.py", columns=["engine", "seconds", "steps/s", "speed-up",
                                                                       "peak MB per worker"],
                        rows=rows, notes=notes,
                        figures={"speedup": speedup, "serial_s": serial_s, "dask_s": dask_s,
                                 "memory_mb_per_worker": short_mem, "memory_mb_per_worker_long": long_mem})


if __name__ == "__main__":
    main()
