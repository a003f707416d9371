"""Which camera makes the default arm's poses sharp: resolution, supersampling, bigger markers, a narrower view.

Each variant records the same rendered sturm6 babbling (`--motion teleport`, `--steps`, `--seed`),
extracts it (`pipeline extract`) and prints the translation error against the ground truth (median,
p95), the fraction of the ground-truth part poses that were posed, and the CPU time of one render
(the median of `--renders` renders of random configurations, all variants interleaved in one
process). The project's rule is markers at least 30 px across; the paper's camera was 1280x960.

    python benchmarks/bench_camera.py [--steps 100] [--seed 5] [--variants 640x480,1280x960,...] [--json FILE]

Targets (issue): p95 <= 10 mm, median <= 3 mm, at least 80 % of the part poses posed.
"""
from __future__ import annotations

import argparse
import dataclasses
import re
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io.benchmarks import write_benchmark
from pipeline.stages.extract import extract
from recorder.arms import ArmModel, load_arm
from recorder.babble import ObserveMode, RecordSettings, record
from recorder.scenarios import load_scenario
from recorder.sim import Simulation

#: variant -> (camera changes, marker scale)
VARIANTS: dict[str, tuple[dict[str, Any], float]] = {
    "640x480": ({"width": 640, "height": 480}, 1.0),
    "1280x960": ({"width": 1280, "height": 960}, 1.0),
    "960x720": ({"width": 960, "height": 720}, 1.0),
    "640x480 supersampled 2x": ({"width": 640, "height": 480, "supersample": 2}, 1.0),
    "640x480 markers 1.33x": ({"width": 640, "height": 480}, 1.33),
    "640x480 fov 50 deg": ({"width": 640, "height": 480, "fov_deg": 50.0}, 1.0),
}


def variant_arm(name: str, workdir: Path) -> ArmModel:
    camera, scale = VARIANTS[name]
    from importlib import resources

    source = Path(str(resources.files("recorder") / "builtin_arms" / "sturm6.yaml"))
    if scale != 1.0:
        text = re.sub(r"marker_size: (\d*\.\d+)", lambda m: f"marker_size: {float(m.group(1)) * scale:.4f}",
                      source.read_text())
        source = workdir / f"sturm6-{scale:g}.yaml"
        source.write_text(text)
    arm = load_arm(str(source), fiducials=None, workdir=workdir)
    return dataclasses.replace(arm, camera=dataclasses.replace(arm.camera, **camera))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--renders", type=int, default=12)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    names = args.variants.split(",")
    rows: list[list[Any]] = []
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        arms = {n: variant_arm(n, tmp) for n in names}
        sims = {n: Simulation(a, tmp, render=True) for n, a in arms.items()}
        cpu: dict[str, list[float]] = {n: [] for n in names}
        rng = np.random.default_rng(0)
        joints = arms[names[0]].commanded_joints
        for _ in range(args.renders):
            q = {j: float(rng.uniform(-1.0, 1.0)) for j in joints}
            for n, sim in sims.items():
                sim.place(q)
                t0 = time.process_time()
                sim.render()
                cpu[n].append(time.process_time() - t0)
        for sim in sims.values():
            sim.close()
        base_ms = float(np.median(cpu[names[0]])) * 1e3
        print(f"rendered sturm6, {args.steps} steps (--motion teleport, seed {args.seed}); targets: median <= 3 mm, "
              "p95 <= 10 mm, posed >= 80 %")
        for n in names:
            log = tmp / f"{len(rows)}.mcap"
            record(arms[n], load_scenario("babble", arms[n]), RecordSettings(steps=args.steps, seed=args.seed,
                                                                            observe=ObserveMode.CAMERA, teleport=True), log)
            s = extract(log).summary
            e = s.error_vs_ground_truth
            assert e is not None
            posed = float(np.mean(list(s.detection_rate.values()))) * len(s.detection_rate) / len(arms[n].fiducials)
            ms = float(np.median(cpu[n])) * 1e3
            print(f"  {n:26s} median {e.translation_mm.median:4.1f} mm  p95 {e.translation_mm.p95:5.1f} mm  posed "
                  f"{posed:5.1%}  render {ms:5.0f} ms CPU ({ms / base_ms:.1f}x)", flush=True)
            rows.append([n, round(e.translation_mm.median, 1), round(e.translation_mm.p95, 1), f"{posed:.1%}",
                         round(ms), f"{ms / base_ms:.1f}x"])
            figures[n] = {"median_mm": e.translation_mm.median, "p95_mm": e.translation_mm.p95, "posed": posed,
                          "render_ms": ms}
    if args.json:
        write_benchmark(args.json, name="camera", title="The default camera: resolution, supersampling, bigger "
                        "markers (sturm6, rendered)", script="benchmarks/bench_camera.py",
                        columns=["camera", "median mm", "p95 mm", "part poses posed", "render ms CPU",
                                 f"render cost vs {names[0]}"], rows=rows,
                        notes=["targets: median <= 3 mm, p95 <= 10 mm, >= 80 % of the ground-truth part poses posed",
                               "markers 1.33x: the same cubes, bigger, at the same places (no new placement)"],
                        figures=figures)


if __name__ == "__main__":
    main()
