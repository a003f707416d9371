"""The `extract` stage end to end: frames per second (MCAP reading, PNG decoding, detection, pose,
tables) on one core, accuracy against the log's ground truth, and memory as the log grows.

    python benchmarks/bench_extract.py [--arm sturm6] [--steps 200]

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
    code = ("import resource, sys; from pipeline.extract import extract; extract(__import__('pathlib').Path(sys.argv[1]));"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", code, str(log)], capture_output=True, text=True, check=True)
    return int(out.stdout.strip()) / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arm", default="sturm6")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--log", type=Path, default=None, help="use this rendered log instead of recording one")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        log = args.log
        if log is None:
            log = Path(tmp) / "bench.mcap"
            record_log(args.arm, args.steps, log)
        with threadpool_limits(1):
            t0 = time.perf_counter()
            result = extract(log)
            dt = time.perf_counter() - t0
        s = result.summary
        e = s["error_vs_ground_truth"]
        print(f"extract on {log.name}: {s['frames_read']} frames, one core")
        print(f"  {s['frames_read'] / dt:.0f} frames/s end to end (read + decode + detect + pose)   [target >= 100]")
        print(f"  translation error median {e['translation_mm']['median']:.2f} mm, p95 {e['translation_mm']['p95']:.1f} mm")
        print(f"  rotation error    median {e['rotation_deg']['median']:.2f} deg, p95 {e['rotation_deg']['p95']:.2f} deg")
        print("  detection rate: " + ", ".join(f"{p} {r:.1%}" for p, r in s["detection_rate"].items()))
        if args.log is None:
            longer = Path(tmp) / "long.mcap"
            record_log(args.arm, args.steps * 4, longer)
            print(f"  peak memory: {peak_rss_mb(log):.0f} MB for {args.steps} frames, "
                  f"{peak_rss_mb(longer):.0f} MB for {args.steps * 4} frames (streaming: flat)")


if __name__ == "__main__":
    main()
