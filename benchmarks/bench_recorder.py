"""Recorder throughput and dataset visibility.

Prints rendered steps per second (driven, and with --motion teleport as the demo records), the fast (synthetic) mode's steps per second with and without
simulated motion, and the per-part marker visibility of the rendered log (plain OpenCV ArUco
detection; the paper: markers visible 86.8 % of the time in its blocked-joint runs, Table 1: 91.9 % and
79.0 %).

    python benchmarks/bench_recorder.py [--arm sturm6] [--steps 100] [--json FILE]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from recorder.arms import load_arm
from recorder.babble import ObserveMode, RecordSettings, record
from recorder.scenarios import load_scenario
from recorder.visibility import marker_visibility


def timed(arm_name: str, out: Path, **kw: object) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        arm = load_arm(arm_name, fiducials=None, workdir=Path(tmp))
        scenario = load_scenario("babble", arm)
        settings = RecordSettings(**kw)  # type: ignore[arg-type]
        t0 = time.perf_counter()
        record(arm, scenario, settings, out, force=True)
        return settings.steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arm", default="sturm6")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as a benchmark result (JSON)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        rendered = timed(args.arm, d / "r.mcap", steps=args.steps, observe=ObserveMode.CAMERA)
        rendered_teleport = timed(args.arm, d / "rt.mcap", steps=args.steps, observe=ObserveMode.CAMERA, teleport=True)
        fast_drive = timed(args.arm, d / "s.mcap", steps=args.steps, observe=ObserveMode.SYNTHETIC)
        fast_teleport = timed(args.arm, d / "t.mcap", steps=args.steps, observe=ObserveMode.SYNTHETIC, teleport=True)
        vis = marker_visibility(d / "r.mcap")
        size_kb = (d / "r.mcap").stat().st_size / 1024 / args.steps
    print(f"arm {args.arm}, {args.steps} steps per run, one process")
    print(f"  rendered (camera, PNG, driven)       {rendered:7.1f} steps/s   {size_kb:.1f} kB/step")
    print(f"  rendered, --motion teleport (the demo's) {rendered_teleport:5.1f} steps/s   "
          f"({rendered_teleport / rendered:.1f}x rendered driven)")
    print(f"  fast mode (synthetic, driven)        {fast_drive:7.1f} steps/s   ({fast_drive / rendered:.1f}x rendered)")
    print(f"  fast mode (synthetic, --motion teleport) {fast_teleport:5.1f} steps/s   ({fast_teleport / rendered:.1f}x rendered)")
    print(f"  marker visibility (OpenCV ArUco defaults, {vis.frames} frames): mean {vis.mean_rate:.1%}"
          "   [paper, Table 1: 91.9 % / 79.0 %]")
    for part, rate in vis.rate.items():
        print(f"    {part:12s} {rate:6.1%}")
    if args.json:
        import os

        from pipeline.io.benchmarks import write_benchmark

        parts = ", ".join(f"{part} {rate:.1%}" for part, rate in vis.rate.items())
        write_benchmark(
            args.json, name="bench_recorder", title=f"Recorder throughput and marker visibility ({args.arm})",
            script="benchmarks/bench_recorder.py", columns=["what", "figure"],
            rows=[["rendered steps (camera, PNG, driven)", f"{rendered:.1f} steps/s, {size_kb:.1f} kB per step"],
                  ["rendered, --motion teleport (the demo's)",
                   f"{rendered_teleport:.1f} steps/s ({rendered_teleport / rendered:.1f}x rendered driven)"],
                  ["fast mode (synthetic, driven)", f"{fast_drive:.1f} steps/s ({fast_drive / rendered:.1f}x rendered)"],
                  ["fast mode (synthetic, --motion teleport)",
                   f"{fast_teleport:.1f} steps/s ({fast_teleport / rendered:.1f}x rendered)"],
                  [f"marker visibility (plain OpenCV ArUco defaults), {vis.frames} frames",
                   f"{vis.mean_rate:.1%} of part-frames ({parts})"]],
            notes=[f"{args.steps} steps per run, one process; load average during the run: {os.getloadavg()[0]:.1f} "
                   f"on {os.cpu_count()} cores",
                   "the paper: markers visible 86.8 % of the time in its blocked-joint runs; Table 1: 91.9 % and 79.0 %"])


if __name__ == "__main__":
    main()
