"""Does `recorder placement` predict what the camera really sees?

For each arm: the placement (the arm's own, or `--fiducials auto` on a URDF, timed), then, over the same
collision-free random configurations, per part: the bare ray test (in the image, facing the camera within
75 degrees, not hidden by the arm), the prediction `recorder placement` reports (`recorder.visibility.
predicted_visibility`: also the marker's projected size, viewing angle and the other fiducials), and the
fraction of the rendered frames (TinyRenderer, the recorder's camera) in which the pipeline's perception
poses the part. Prints per arm and part predicted vs rendered and the largest disagreement.

    python benchmarks/bench_placement.py [--configurations 100] [--arms sturm6,...] [--json docs/results/placement.json]

Every configuration is rendered (`recorder placement --configurations N --render N`), so the prediction and
the rendered rate are measured on the same frames. About 0.15 s per configuration and arm on a quiet core.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from recorder.arms import arm_label, is_urdf_arm, load_arm
from recorder.placement import check_placement
from recorder.visibility import DetectionLimits

ARMS = ("sturm2", "sturm4", "sturm6", "sturm7", "kuka_iiwa", "pybullet_data:franka_panda/panda.urdf",
        "pybullet_data:xarm/xarm6_robot.urdf", "tests/data/so100.urdf", "tests/data/ur5_robotiq.urdf",
        "pybullet_data:kuka_iiwa/model.urdf", "benchmarks/data/positioner.urdf")
#: the done criterion: prediction and rendered rate within this many percentage points for every part
AGREEMENT_PP = 15.0


def measure(arm_name: str, configurations: int, seed: int) -> tuple[dict[str, Any], float]:
    """`recorder placement`'s report with every configuration rendered, and the CPU seconds of placing the cubes."""
    with tempfile.TemporaryDirectory() as tmp:
        started = time.process_time()
        arm = load_arm(arm_name, fiducials="auto" if is_urdf_arm(arm_name) else None, workdir=Path(tmp))
        placing = time.process_time() - started
        return check_placement(arm, Path(tmp), configurations=configurations, seed=seed, render=configurations,
                               per_frame=True), placing


def label(arm_name: str) -> str:
    if not is_urdf_arm(arm_name):
        return arm_name
    path = Path(arm_name.split(":", 1)[-1])
    return f"{path.parent.name if path.stem == 'model' else arm_label(arm_name)} (auto)"


def sweep(reports: list[dict[str, Any]], grid: list[DetectionLimits]) -> list[tuple[DetectionLimits, float]]:
    """The largest |predicted - rendered| (pp) over every part of `reports` with each of the `grid`'s limits."""
    parts = [([f[p["part"]]["markers"] for f in r["frames"]], np.mean([f[p["part"]]["posed"] for f in r["frames"]]))
             for r in reports for p in r["parts"]]
    out = []
    for limits in grid:
        worst = max(abs(np.mean([limits.part_chance(v) for v in views]) - rendered) for views, rendered in parts)
        out.append((limits, 100 * float(worst)))
    return out


CALIBRATION_GRID = [DetectionLimits(min_side_px=lo, sure_side_px=hi, marker_rate=rate, max_angle_deg=angle)
                    for lo in (6.0, 7.0, 8.0, 9.0, 10.0) for hi in (12.0, 14.0, 16.0, 20.0) for rate in (0.8, 0.85, 0.9, 0.95, 1.0)
                    for angle in (60.0, 70.0, 80.0) if hi > lo]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configurations", type=int, default=100, help="configurations per arm, all rendered")
    ap.add_argument("--arms", default=",".join(ARMS), help="comma-separated arms (built-in names or URDFs)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="also write the result (docs/results/placement.json)")
    args = ap.parse_args()
    rows: list[list[object]] = []
    worst = 0.0
    worst_old = 0.0
    costs: dict[str, float] = {}
    reports = []
    for arm_name in args.arms.split(","):
        report, placing = measure(arm_name, args.configurations, args.seed)
        reports.append(report)
        name = label(arm_name)
        auto = f"; auto placement {placing:.1f} s CPU" if is_urdf_arm(arm_name) else ""
        if is_urdf_arm(arm_name):
            costs[name] = round(placing, 1)
        print(f"{name}: {report['rendered_frames']} configurations rendered in {report['render_seconds']:.1f} s{auto}")
        for p in report["parts"]:
            diff = 100 * (p["visible"] - p["rendered"])
            worst = max(worst, abs(diff))
            worst_old = max(worst_old, abs(100 * (p["in_view"] - p["rendered"])))
            print(f"  {p['part']:26s} cube {p['marker_size'] * 1e3:4.0f} mm  ray test {p['in_view']:5.0%}  "
                  f"predicted {p['visible']:5.0%}  rendered {p['rendered']:5.0%}  ({diff:+.0f} pp)")
            rows.append([name, p["part"], round(p["marker_size"] * 1e3), round(100 * p["in_view"]),
                         round(100 * p["visible"]), round(100 * p["rendered"]), round(diff)])
    limits = reports[0]["limits"]
    swept = sorted(sweep(reports, CALIBRATION_GRID), key=lambda r: r[1])
    print(f"calibration over {len(CALIBRATION_GRID)} limits (min side px, sure side px, marker rate, max angle deg: "
          "largest disagreement), the best five: "
          + "; ".join(f"({c.min_side_px:g}, {c.sure_side_px:g}, {c.marker_rate:g}, {c.max_angle_deg:g}): {w:.0f} pp"
                      for c, w in swept[:5]))
    best = swept[0]
    verdict = "within" if worst <= AGREEMENT_PP else "NOT within"
    print(f"max |predicted - rendered| {worst:.0f} pp ({verdict} {AGREEMENT_PP:.0f}); the bare ray test's: {worst_old:.0f} pp")
    if args.json:
        import os

        from pipeline.io.benchmarks import write_benchmark

        write_benchmark(
            args.json, name="placement", title="Placement check: predicted against rendered visibility",
            script="benchmarks/bench_placement.py",
            columns=["arm", "part", "marker (mm)", "ray test (%)", "predicted (%)", "rendered and posed (%)",
                     "predicted - rendered (pp)"],
            rows=rows,
            notes=[f"{args.configurations} collision-free random configurations per arm (seed {args.seed}), every one "
                   "rendered (640x480 TinyRenderer, the arm's camera) and perceived by the pipeline's ImageDetector",
                   f"largest disagreement of the prediction: {worst:.0f} pp; of the bare ray test (in the image, facing "
                   f"within 75 degrees, not hidden by the arm): {worst_old:.0f} pp",
                   "URDF arms carry `--fiducials auto` cubes; CPU seconds to place them (ray scoring and rendered "
                   "validation): " + ", ".join(f"{k} {v}" for k, v in costs.items()),
                   f"calibration of `recorder.visibility.DetectionLimits` over {len(CALIBRATION_GRID)} settings on "
                   f"these frames: the largest disagreement is least, {best[1]:.0f} pp, with min_side_px "
                   f"{best[0].min_side_px:g}, sure_side_px {best[0].sure_side_px:g}, marker_rate "
                   f"{best[0].marker_rate:g}, max_angle_deg {best[0].max_angle_deg:g} (the defaults: "
                   + ", ".join(f"{k} {v:g}" for k, v in limits.items()) + ")",
                   f"measured on {os.cpu_count()} cores"],
            figures={"max_disagreement_pp": round(worst, 1), "ray_test_max_disagreement_pp": round(worst_old, 1),
                     "auto_placement_cpu_seconds": costs, "configurations": args.configurations})
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
