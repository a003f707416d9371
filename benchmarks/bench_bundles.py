"""Markers without a layout: a real user's log, with and without the marker bundles learned from it.

For each seed: record a rendered blocked-joint log (the joint blocks at step 100), repack its frames,
camera info and commands as a ROS 2 bag with a RealSense driver's topic names and nothing else (no
fiducial layout, no ground truth), and run `pipeline extract` -> `pipeline detect --theta auto --trim
0.2` four ways:

- layout: the original log with its fiducial layout (the reference);
- markers alone: the bag, every marker a part of its own (`--no-bundles`: the previous release);
- bundles: the bag, the marker bundles learned from it (the default now);
- tag array: the per-marker poses of the bag as an apriltag_ros ``AprilTagDetectionArray`` topic
  (a tag detector's output), bundles learned.

Prints per way the steps on which the tree was valid, the detection delay of the block on an edge
that carries the blocked joint, the end-effector's median prediction error, and the verdict, and
checks them against the targets: valid tree on >= 90 % as many steps as the layout run, block
detected within 30 steps, end-effector error <= 1.5 x the layout run's.

    python benchmarks/bench_bundles.py [--seeds 0,1,2] [--steps 300] [--arm sturm6] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.io.benchmarks import write_benchmark  # noqa: E402
from tests.userlogs import (  # noqa: E402
    REALSENSE_IMAGE,
    REALSENSE_INFO,
    ROBOT_COMMAND,
    TAG_TOPIC,
    repack_as_realsense_bag,
    write_tag_array_bag,
)

WAYS = ("layout", "markers alone", "bundles", "tag array")
BAG_TOPICS = ["--image-topic", REALSENSE_IMAGE, "--camera-info-topic", REALSENSE_INFO, "--command-topic", ROBOT_COMMAND]


def run(*args: str) -> str:
    out = subprocess.run([sys.executable, "-m", "pipeline.cli.main", *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"pipeline {' '.join(args)} failed: {out.stderr.strip()[-500:]}")
    return out.stdout


def tag_bag(extraction: Path, dst: Path) -> None:
    """The per-marker poses of a --no-bundles extraction as a tag detector's output."""
    import pandas as pd

    from pipeline.transforms import matrix_from_pose

    obs = pd.read_parquet(extraction / "observations.parquet")
    actions = pd.read_parquet(extraction / "actions.parquet")
    joints = [c for c in actions.columns if c not in ("step", "t_ns")]
    tags: dict[int, dict[int, Any]] = {}
    for row in obs.itertuples():
        T = matrix_from_pose([row.tx, row.ty, row.tz], [row.qx, row.qy, row.qz, row.qw])
        tags.setdefault(int(row.t_ns), {})[int(str(row.part).removeprefix("marker_"))] = T
    commands = [(int(r.t_ns), joints, [getattr(r, j) for j in joints]) for r in actions.itertuples()]
    write_tag_array_bag(dst, commands, tags, size=0.09)


def measure(run_dir: Path, fault: dict[str, Any]) -> dict[str, Any]:
    s = json.loads((run_dir / "summary.json").read_text())
    delay = None
    for e in s["events"]:
        carries = any(fault["joint"] in m["actions"] for m in e["mismatching"])
        if e["detected_step"] >= fault["step"] and carries:
            delay = e["detected_step"] - fault["step"]
            break
    verdict = s.get("verdict") or {}
    return {"valid": s["valid_tree_fraction"], "delay": delay, "ee_mm": (s["end_effector_error_median_m"] or
                                                                           float("nan")) * 1e3,
            "reliable": verdict.get("reliable"), "parts": None}


def one_seed(seed: int, steps: int, arm: str, tmp: Path) -> dict[str, dict[str, Any]]:
    log = tmp / f"log{seed}.mcap"
    subprocess.run([sys.executable, "-m", "recorder.cli", "record", "--arm", arm, "--scenario", "blocked-joint",
                    "--steps", str(steps), "--seed", str(seed), "--motion", "teleport", "-o", str(log)], check=True,
                   capture_output=True)
    bag = tmp / f"bag{seed}"
    repack_as_realsense_bag(log, bag)
    from pipeline.io.logs import open_log

    layout = open_log(log).header().json_attachment("fiducials.json")
    sizes = tmp / f"sizes{seed}.yaml"  # the user knows the markers' sizes, nothing else
    sizes.write_text("".join(f"{m['id']}: {{size: {m['size']}}}\n" for p in layout["parts"] for m in p["markers"]))
    marker = ["--marker-size", "0.09", "--marker-names", str(sizes), *BAG_TOPICS]
    ex = {w: tmp / f"ex{seed}-{w.replace(' ', '_')}" for w in WAYS}
    run("extract", str(log), "-o", str(ex["layout"]))
    run("extract", str(bag), "-o", str(ex["markers alone"]), *marker, "--no-bundles", "--min-visibility", "0")
    run("extract", str(bag), "-o", str(ex["bundles"]), *marker)
    tags = tmp / f"tags{seed}"
    tag_bag(ex["markers alone"], tags)
    run("extract", str(tags), "-o", str(ex["tag array"]), "--command-topic", ROBOT_COMMAND, "--observed-topic",
        TAG_TOPIC)
    fault = next(e for e in json.loads((ex["layout"] / "summary.json").read_text())["ground_truth_events"]
                 if e.get("action") == "fault")
    out = {}
    for w in WAYS:
        r = tmp / f"run{seed}-{w.replace(' ', '_')}"
        run("detect", str(ex[w]), "-o", str(r), "--theta", "auto", "--trim", "0.2")
        out[w] = measure(r, fault)
        out[w]["parts"] = len(json.loads((ex[w] / "summary.json").read_text())["parts"])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--arm", default="sturm6")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    results: dict[int, dict[str, dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            results[seed] = one_seed(seed, args.steps, args.arm, Path(tmp))
            print(f"seed {seed}: " + "; ".join(f"{w}: {r['parts']} parts, valid {r['valid']:.0%}, delay {r['delay']}, "
                                               f"ee {r['ee_mm']:.1f} mm" for w, r in results[seed].items()),
                  file=sys.stderr)
    columns = ["way", "parts", "valid tree (median)", "block detected (seeds)", "delay steps (median)",
               "end-effector mm (median)", "reliable verdicts", "valid vs layout", "ee vs layout"]
    rows = []
    ref_valid = statistics.median(results[s]["layout"]["valid"] for s in seeds)
    ref_ee = statistics.median(results[s]["layout"]["ee_mm"] for s in seeds)
    for w in WAYS:
        rs = [results[s][w] for s in seeds]
        delays = [r["delay"] for r in rs if r["delay"] is not None]
        valid = statistics.median(r["valid"] for r in rs)
        ee = statistics.median(r["ee_mm"] for r in rs)
        rows.append([w, statistics.median(r["parts"] for r in rs), round(valid, 3), f"{len(delays)}/{len(rs)}",
                     statistics.median(delays) if delays else None, round(ee, 1),
                     f"{sum(bool(r['reliable']) for r in rs)}/{len(rs)}", round(valid / ref_valid, 2),
                     round(ee / ref_ee, 2)])
    width = max(len(c) for c in columns)
    for row in rows:
        print(f"{row[0]:<14} " + "  ".join(f"{c}: {v}" for c, v in zip(columns[1:], row[1:])))
    print(f"targets (bundles and tag array): valid vs layout >= 0.9, block detected within 30 steps on an edge with "
          f"the blocked joint, ee vs layout <= 1.5; the previous release is the 'markers alone' row{' ' * 0}")
    del width
    if args.json:
        write_benchmark(args.json, name="bundles", title="Markers without a layout: learned marker bundles",
                        script="benchmarks/bench_bundles.py", columns=columns, rows=rows,
                        notes=[f"{args.arm}, rendered, blocked joint at step 100, {args.steps} steps, seeds {args.seeds}; "
                               "detect --theta auto --trim 0.2; 'markers alone' is the previous release's "
                               "behaviour (--no-bundles)",
                               "targets: valid tree >= 0.9 x the layout run's, block detected within 30 steps, "
                               "end-effector error <= 1.5 x the layout run's"],
                        figures={str(s): results[s] for s in seeds})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
