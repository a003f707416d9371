"""Real measurements: the two-axis positioner of industrial_calibration, through the command line.

205 real camera-to-target poses of a part positioner (data/kinematic_calibration/measurements.yaml,
see its NOTICE). Each evaluation writes the training measurements to a YAML file of the same form
and runs the pipeline as a user would: ``pipeline import-measurements`` -> ``pipeline fit --folds 5
--theta auto`` -> ``pipeline select``; then `pipeline.io.schemas.load_schema` predicts the held-out
measurements (errors: translation norm and geodesic rotation of the target's pose).

- interpolation: 5-fold (every 5th measurement in a fold), the median over all held-out poses;
- extrapolation: trained on joint 2 < 4.5 rad, tested above it (the positioner's last 90 degrees).

Printed beside the issue's targets (median <= 0.13 mm / 0.017 deg; extrapolation <= 1 mm) and the
figures measured before (a scikit-learn GP 0.128 mm interpolating and 19-118 mm extrapolating;
a two-axis least-squares model 0.38 mm / 0.45 mm).

    python benchmarks/bench_positioner.py [--measurements FILE] [--json FILE]
"""
from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from pipeline.io.benchmarks import write_benchmark
from pipeline.io.schemas import load_schema
from pipeline.transforms import matrix_from_pose, pose_errors

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "tests" / "data" / "kinematic_calibration" / "measurements.yaml"
BIN = Path(sys.executable).parent


def run(*args: str) -> None:
    res = subprocess.run([str(BIN / "pipeline"), *args], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"pipeline {' '.join(args)} failed: {res.stderr.strip()}")


def evaluate(entries: dict, train: list[str], test: list[str], work: Path) -> tuple[np.ndarray, np.ndarray, str]:
    """Errors (m, rad) on `test` of the schema learned from `train` through the CLI; the kind chosen."""
    work.mkdir(parents=True)
    (work / "train.yaml").write_text(yaml.safe_dump({k: entries[k] for k in train}))
    run("import-measurements", str(work / "train.yaml"), "-o", str(work / "ex"))
    run("fit", str(work / "ex"), "-o", str(work / "m"), "--folds", "5", "--theta", "auto")
    run("select", str(work / "m"))
    schema = load_schema(work / "m")
    q = np.array([entries[k]["target_joints"] for k in test], dtype=np.float64)
    pose = [entries[k]["pose"] for k in test]
    truth = matrix_from_pose([[p["x"], p["y"], p["z"]] for p in pose], [[p["qx"], p["qy"], p["qz"], p["qw"]] for p in pose])
    pred = schema.predict(q, ["target"])["target"]
    dt, dr = pose_errors(pred, truth)
    return dt, dr, schema.path("target")[0].kind.value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--measurements", type=Path, default=DEFAULT)
    ap.add_argument("--json", type=Path, default=None, help="Write the result (benchmark contract) here.")
    args = ap.parse_args()
    entries = yaml.safe_load(args.measurements.read_text())
    keys = sorted(entries, key=float)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        fold_t, fold_r, kinds = [], [], []
        for f in range(5):
            test = keys[f::5]
            dt, dr, kind = evaluate(entries, [k for k in keys if k not in test], test, work / f"fold{f}")
            fold_t.append(dt)
            fold_r.append(dr)
            kinds.append(kind)
        interp_t, interp_r = np.concatenate(fold_t), np.concatenate(fold_r)
        low = [k for k in keys if entries[k]["target_joints"][1] < 4.5]
        high = [k for k in keys if entries[k]["target_joints"][1] >= 4.5]
        ext_t, ext_r, ext_kind = evaluate(entries, low, high, work / "extrapolate")
    seconds = time.perf_counter() - t0
    rows = [
        ["5-fold held-out (interpolation)", f"{np.median(interp_t) * 1e3:.3f}", f"{math.degrees(np.median(interp_r)):.4f}",
         f"{np.percentile(interp_t, 95) * 1e3:.3f}", ", ".join(sorted(set(kinds))), "<= 0.13 mm / 0.017 deg",
         "0.128 mm (GP, scikit-learn); 0.38 mm (2-axis least squares)"],
        [f"trained on joint 2 < 4.5 rad ({len(low)}), tested above ({len(high)})", f"{np.median(ext_t) * 1e3:.3f}",
         f"{math.degrees(np.median(ext_r)):.4f}", f"{np.percentile(ext_t, 95) * 1e3:.3f}", ext_kind, "<= 1 mm",
         "19-118 mm (GP); 0.45 mm (2-axis least squares)"],
    ]
    columns = ["evaluation", "median (mm)", "median (deg)", "p95 (mm)", "model chosen", "target", "before"]
    print(f"positioner ({len(keys)} real measurements), pipeline CLI: import-measurements -> fit --folds 5 --theta "
          f"auto -> select, {seconds:.0f} s")
    for r in rows:
        print("  " + " | ".join(r))
    if args.json:
        write_benchmark(args.json, name="positioner", title="Real positioner data: held-out prediction through the CLI",
                        script="benchmarks/bench_positioner.py", columns=columns, rows=rows,
                        notes=["data: industrial_calibration's kinematic_calibration example (see its NOTICE)"],
                        figures={"interpolation_median_mm": float(np.median(interp_t) * 1e3),
                                 "interpolation_median_deg": float(math.degrees(np.median(interp_r))),
                                 "extrapolation_median_mm": float(np.median(ext_t) * 1e3)})


if __name__ == "__main__":
    main()
