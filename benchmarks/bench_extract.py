"""The `extract` stage end to end: frames per second (MCAP reading, PNG decoding, detection, pose,
tables) on one core and with `--jobs` worker processes in the same run (the tables must be the
same), accuracy against the log's ground truth, and memory as the log grows.

    python benchmarks/bench_extract.py [--arm sturm6] [--steps 200] [--jobs 2] [--json FILE]

Accuracy targets (issue): median translation error a few mm at about a metre, no depth bias;
at least 100 frames/s including decoding on one core.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
from threadpoolctl import threadpool_limits

from pipeline.stages.extract import extract
from recorder.arms import load_arm
from recorder.babble import ObserveMode, RecordSettings, record
from recorder.scenarios import load_scenario


def record_log(arm_name: str, steps: int, out: Path) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        arm = load_arm(arm_name, fiducials=None, workdir=Path(tmp))
        record(arm, load_scenario("babble", arm), RecordSettings(steps=steps, observe=ObserveMode.CAMERA), out)


def peak_rss_mb(log: Path) -> float:
    """Peak resident memory of a fresh process extracting `log`."""
    code = ("import resource, sys; from pipeline.stages.extract import extract; "
            "extract(__import__('pathlib').Path(sys.argv[1]));"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", code, str(log)], capture_output=True, text=True, check=True)
    return int(out.stdout.strip()) / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arm", default="sturm6")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--log", type=Path, default=None, help="use this rendered log instead of recording one")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes of the parallel run")
    ap.add_argument("--json", dest="json_path", type=Path, default=None)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        log = args.log
        if log is None:
            log = Path(tmp) / "bench.mcap"
            record_log(args.arm, args.steps, log)
        with threadpool_limits(1):
            extract(log)  # warm the file cache and the imports
            t0 = time.perf_counter()
            result = extract(log)
            dt1 = time.perf_counter() - t0
            t0 = time.perf_counter()
            parallel = extract(log, jobs=args.jobs)
            dtn = time.perf_counter() - t0
        same = parallel.observations.equals(result.observations) and parallel.actions.equals(result.actions)
        s = result.summary
        e = s.error_vs_ground_truth
        assert e is not None
        frames = s.frames_read
        print(f"extract on {log.name}: {frames} frames")
        print(f"  one core:          {frames / dt1:6.0f} frames/s end to end (read + decode + detect + pose)  "
              "[target >= 100]")
        print(f"  {args.jobs} worker processes: {frames / dtn:6.0f} frames/s, {dt1 / dtn:.2f}x the one-core run  "
              f"[target >= 1.8x on 2 cores]; tables identical: {same}")
        print(f"  translation error median {e.translation_mm.median:.2f} mm, p95 {e.translation_mm.p95:.1f} mm")
        print(f"  rotation error    median {e.rotation_deg.median:.2f} deg, p95 {e.rotation_deg.p95:.2f} deg")
        print("  detection rate: " + ", ".join(f"{p} {r:.1%}" for p, r in s.detection_rate.items()))
        memory = ""
        if args.log is None:
            longer = Path(tmp) / "long.mcap"
            record_log(args.arm, args.steps * 4, longer)
            memory = (f"{peak_rss_mb(log):.0f} MB for {args.steps} frames, "
                      f"{peak_rss_mb(longer):.0f} MB for {args.steps * 4} frames")
            print(f"  peak memory: {memory} (streaming: flat)")
    if args.json_path is not None:
        from pipeline.io.benchmarks import write_benchmark

        write_benchmark(args.json_path, name="extract", title="Extraction throughput: one core and a process pool",
                        script="benchmarks/bench_extract.py",
                        columns=["run", "frames/s", "speed-up"],
                        rows=[["one core", round(frames / dt1, 1), 1.0],
                              [f"{args.jobs} worker processes", round(frames / dtn, 1), round(dt1 / dtn, 2)]],
                        notes=[f"{frames} rendered frames of {args.arm}; tables identical: {same}; translation "
                               f"error median {e.translation_mm.median:.2f} mm, p95 {e.translation_mm.p95:.1f} mm"
                               + (f"; peak memory {memory}" if memory else "")],
                        figures={"speedup": round(dt1 / dtn, 3), "frames_per_s_one_core": frames / dt1})


if __name__ == "__main__":
    main()
