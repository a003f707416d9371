"""Benchmark visual self-perception on a rendered log: speed on one core and accuracy against ground truth.

    python benchmarks/bench_perception.py                 # records a 200-step sturm6 log first (~30 s)
    python benchmarks/bench_perception.py --log run.mcap  # or takes a rendered log
    python benchmarks/bench_perception.py --supersample 1,2,3 [--json docs/results/perception.json]
        # ours on logs rendered with the camera supersampled 1x, 2x, 3x (`recorder record --supersample`)

For every method it runs PNG decoding + marker detection + part poses over all frames on one core
and prints frames/s, the fraction of frames in which each part was posed, translation and rotation
errors against ``/fiducials/ground_truth`` and the mean signed error along the camera's z axis
(depth; positive = too far).  Methods: ours (edge-line corners, cluster PnP), OpenCV's APRILTAG
refinement with and without the offset correction, OpenCV's SUBPIX, and a naive pipeline (SUBPIX,
IPPE on the largest marker of each part, OpenCV's first solution) as the plain baseline.
"""
from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.benchmarks import write_benchmark
from pipeline.perception.images import decode_gray
from pipeline.perception.markers import (
    CornerRefinement,
    FiducialLayout,
    PartObservation,
    PerceptionParams,
    PoseMethod,
    detect_markers,
    detect_parts,
    layout_from_json,
    square_corners,
)
from pipeline.transforms import invert, poses_from_tf, rotation_angle


@dataclass
class Frame:
    png: bytes
    K: np.ndarray
    dist: np.ndarray
    truth: dict[str, np.ndarray]  # part -> cam_from_part


def gray_from_png(data: bytes) -> np.ndarray:
    gray = decode_gray(data)
    if gray is None:
        raise SystemExit("a frame of the log is not a decodable image")
    return gray


def load_frames(path: Path) -> tuple[FiducialLayout, list[Frame]]:
    reader = L.LogReader(path)
    layout = layout_from_json(reader.header().json_attachment(C.ATTACHMENT_FIDUCIALS))
    frames: list[Frame] = []
    K = dist = None
    truth: dict[int, dict[str, np.ndarray]] = {}
    for msg in reader.messages([C.TOPIC_IMAGE, C.TOPIC_CAMERA_INFO, C.TOPIC_GROUND_TRUTH]):
        if msg.topic == C.TOPIC_CAMERA_INFO:
            K = np.array(msg.message.k, dtype=np.float64).reshape(3, 3)
            dist = np.array(msg.message.d, dtype=np.float64)
        elif msg.topic == C.TOPIC_GROUND_TRUTH:
            truth[msg.log_time_ns] = poses_from_tf(msg.message)
        elif K is not None and msg.log_time_ns in truth:
            frames.append(Frame(bytes(msg.message.data), K, dist, truth.pop(msg.log_time_ns)))  # type: ignore[arg-type]
    return layout, frames


def naive_parts(gray: np.ndarray, K: np.ndarray, dist: np.ndarray, layout: FiducialLayout) -> list[PartObservation]:
    """The plain pipeline: SUBPIX corners, one IPPE pose per marker, the largest marker of each part."""
    params = PerceptionParams(refinement=CornerRefinement.SUBPIX)
    best: dict[str, tuple[float, PartObservation]] = {}
    for det in detect_markers(gray, layout, params):
        spec = layout.marker(det.marker_id)
        part = layout.part_of(det.marker_id)
        assert spec is not None and part is not None
        ok, rvec, tvec = cv2.solvePnP(square_corners(spec.size), det.corners, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok or not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
            continue
        cam_from_marker = np.eye(4)
        cam_from_marker[:3, :3] = cv2.Rodrigues(rvec)[0]
        cam_from_marker[:3, 3] = tvec.ravel()
        area = cv2.contourArea(det.corners.astype(np.float32))
        if part.name not in best or area > best[part.name][0]:
            obs = PartObservation(part.name, cam_from_marker @ invert(spec.part_from_marker), 1, 4, float("nan"),
                                  PoseMethod.SINGLE_MARKER, (det.marker_id,))
            best[part.name] = (area, obs)
    return [obs for _, obs in best.values()]


Method = Callable[[np.ndarray, np.ndarray, np.ndarray, FiducialLayout], list[PartObservation]]


def params_method(params: PerceptionParams) -> Method:
    return lambda gray, K, dist, layout: detect_parts(gray, K, dist, layout, params)


@dataclass
class Result:
    name: str
    fps: float
    ms_per_frame: float
    rate: dict[str, float]
    t_err_mm: np.ndarray
    r_err_deg: np.ndarray
    depth_err_mm: np.ndarray
    methods: np.ndarray  # PoseMethod value per observation


def run(name: str, method: Method, layout: FiducialLayout, frames: list[Frame], repeats: int) -> Result:
    out: list[list[PartObservation]] = []
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        out = [method(gray_from_png(f.png), f.K, f.dist, layout) for f in frames]
        best = min(best, time.perf_counter() - start)
    seen = {p: 0 for p in layout.part_names}
    t_err, r_err, z_err, methods = [], [], [], []
    for frame, observations in zip(frames, out):
        for obs in observations:
            seen[obs.part] += 1
            truth = frame.truth[obs.part]
            t_err.append(np.linalg.norm(obs.cam_from_part[:3, 3] - truth[:3, 3]) * 1e3)
            r_err.append(np.degrees(rotation_angle(truth[:3, :3].T @ obs.cam_from_part[:3, :3])))
            z_err.append((obs.cam_from_part[2, 3] - truth[2, 3]) * 1e3)
            methods.append(obs.method.value)
    return Result(name, len(frames) / best, best / len(frames) * 1e3, {p: n / len(frames) for p, n in seen.items()},
                  np.array(t_err), np.array(r_err), np.array(z_err), np.array(methods))


def record_default(path: Path, arm: str, steps: int, seed: int, supersample: int = 1) -> None:
    from recorder.arms import load_arm
    from recorder.babble import ObserveMode, RecordSettings, record
    from recorder.scenarios import load_scenario

    with tempfile.TemporaryDirectory() as tmp:
        model = load_arm(arm, fiducials=None, workdir=Path(tmp))
        model = dataclasses.replace(model, camera=dataclasses.replace(model.camera, supersample=supersample))
        record(model, load_scenario("babble", model), RecordSettings(steps=steps, seed=seed, observe=ObserveMode.CAMERA),
               path)


def sweep_supersampling(args: argparse.Namespace) -> None:
    """Ours on the same babbling rendered with the camera supersampled by each factor."""
    factors = [int(f) for f in args.supersample.split(",")]
    rows, figures = [], {}
    print(f"{args.arm}, {args.steps} steps (seed {args.seed}), ours (edges + cluster PnP), by camera supersampling")
    print(f"{'supersample':>11s} {'record s':>9s} {'posed':>6s} {'t med':>6s} {'t p95':>6s} {'r med':>6s} {'r p95':>6s}")
    for s in factors:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "bench.mcap"
            start = time.perf_counter()
            record_default(path, args.arm, args.steps, args.seed, s)
            seconds = time.perf_counter() - start
            layout, frames = load_frames(path)
            r = run("ours", params_method(PerceptionParams()), layout, frames, 1)
        posed = float(np.mean(list(r.rate.values())))
        t_med, t_p95 = float(np.median(r.t_err_mm)), float(np.percentile(r.t_err_mm, 95))
        r_med, r_p95 = float(np.median(r.r_err_deg)), float(np.percentile(r.r_err_deg, 95))
        print(f"{s:11d} {seconds:9.1f} {posed:6.1%} {t_med:6.2f} {t_p95:6.1f} {r_med:6.2f} {r_p95:6.2f}", flush=True)
        rows.append([f"{s}x", round(seconds, 1), f"{posed:.1%}", round(t_med, 2), round(t_p95, 1), round(r_med, 2),
                     round(r_p95, 2)])
        figures[f"p95_mm_{s}x"] = round(t_p95, 2)
    print("target (issue 11): translation p95 <= 10 mm on the default arm")
    if args.json is not None:
        write_benchmark(args.json, name="perception", script="benchmarks/bench_perception.py",
                        title=f"Extracted part poses against ground truth by camera supersampling ({args.arm}, "
                              f"{args.steps} rendered steps)",
                        columns=["supersample", "recording (s)", "posed part-frames", "translation median (mm)",
                                 "translation p95 (mm)", "rotation median (deg)", "rotation p95 (deg)"],
                        rows=rows, figures=figures,
                        notes=["1x is the renderer's own point-sampled pixels (the default); sx renders s times the "
                               "resolution and averages s x s blocks, as a sensor integrates light over a pixel",
                               "previous release (1x): translation median 2.34 mm, p95 23.6 mm",
                               "target: translation p95 <= 10 mm without losing more than 5 % of posed part-frames"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--log", type=Path, help="a rendered log (default: record one)")
    ap.add_argument("--arm", default="sturm6")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3, help="timing: best of this many passes")
    ap.add_argument("--threads", type=int, default=1, help="OpenCV and BLAS threads")
    ap.add_argument("--supersample", default=None,
                    help="comma-separated factors: record a log per factor and compare ours on them")
    ap.add_argument("--json", type=Path, default=None, help="with --supersample: write the result here")
    args = ap.parse_args()
    if args.supersample is not None:
        with threadpool_limits(args.threads):
            sweep_supersampling(args)
        return

    cv2.setNumThreads(args.threads)
    with tempfile.TemporaryDirectory() as tmp, threadpool_limits(args.threads):
        path = args.log
        if path is None:
            path = Path(tmp) / "bench.mcap"
            start = time.perf_counter()
            record_default(path, args.arm, args.steps, args.seed)
            print(f"recorded {args.steps} steps of {args.arm} (seed {args.seed}) in {time.perf_counter() - start:.0f} s")
        layout, frames = load_frames(path)
        gray = [gray_from_png(f.png) for f in frames]
        print(f"{path.name}: {len(frames)} frames {gray[0].shape[1]}x{gray[0].shape[0]}, {len(layout.parts)} parts, "
              f"{sum(len(p.markers) for p in layout.parts)} markers; {args.threads} thread(s)")
        start = time.perf_counter()
        for f in frames:
            gray_from_png(f.png)
        decode_ms = (time.perf_counter() - start) / len(frames) * 1e3
        print(f"PNG decoding alone: {decode_ms:.2f} ms/frame")

        ours = PerceptionParams()
        methods: list[tuple[str, Method]] = [
            ("ours: edges + cluster PnP", params_method(ours)),
            ("apriltag + offset fix", params_method(dataclasses.replace(ours, refinement=CornerRefinement.APRILTAG))),
            ("apriltag raw", params_method(dataclasses.replace(ours, refinement=CornerRefinement.APRILTAG,
                                                               corner_offset_px=(0.0, 0.0)))),
            ("subpix + cluster PnP", params_method(dataclasses.replace(ours, refinement=CornerRefinement.SUBPIX))),
            ("naive: subpix, largest marker", naive_parts),
        ]
        results = [run(name, m, layout, frames, args.repeats) for name, m in methods]

    print()
    print(f"{'method':31s} {'frames/s':>8s} {'ms':>6s} {'posed':>6s} {'t med':>6s} {'t p95':>6s} "
          f"{'r med':>6s} {'r p95':>6s} {'>20deg':>6s} {'depth':>6s}")
    print(f"{'':31s} {'':>8s} {'':>6s} {'':>6s} {'mm':>6s} {'mm':>6s} {'deg':>6s} {'deg':>6s} {'':>6s} {'mm':>6s}")
    for r in results:
        posed = np.mean(list(r.rate.values()))
        print(f"{r.name:31s} {r.fps:8.0f} {r.ms_per_frame:6.2f} {posed:6.1%} {np.median(r.t_err_mm):6.2f} "
              f"{np.percentile(r.t_err_mm, 95):6.1f} {np.median(r.r_err_deg):6.2f} {np.percentile(r.r_err_deg, 95):6.2f} "
              f"{np.mean(r.r_err_deg > 20):6.1%} {np.mean(r.depth_err_mm):+6.2f}")
    print()
    names = list(layout.part_names)
    print("fraction of frames in which each part was posed")
    print(f"{'method':31s} " + " ".join(f"{n[:9]:>9s}" for n in names))
    for r in results:
        print(f"{r.name:31s} " + " ".join(f"{r.rate[n]:9.1%}" for n in names))
    ref = results[0]
    print()
    print(f"{ref.name}, by how the pose was found")
    for method in PoseMethod:
        sel = ref.methods == method.value
        if sel.any():
            print(f"  {method.value:20s} {sel.mean():6.1%} of poses: translation median {np.median(ref.t_err_mm[sel]):5.2f} "
                  f"p95 {np.percentile(ref.t_err_mm[sel], 95):5.1f} mm, rotation median "
                  f"{np.median(ref.r_err_deg[sel]):4.2f} p95 {np.percentile(ref.r_err_deg[sel], 95):5.2f} deg, "
                  f">20 deg {np.mean(ref.r_err_deg[sel] > 20):5.1%}")
    base = results[-1]
    print()
    print(f"ours vs naive: translation median {np.median(base.t_err_mm) / np.median(ref.t_err_mm):.1f}x smaller, "
          f"rotation median {np.median(base.r_err_deg) / np.median(ref.r_err_deg):.1f}x smaller, "
          f"speed {ref.fps / base.fps:.2f}x")


if __name__ == "__main__":
    main()
