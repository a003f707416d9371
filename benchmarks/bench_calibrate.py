"""Calibration from a nominal URDF (`pipeline calibrate`), through the command line.

1. Panda-like: PyBullet's ``franka_panda/panda.urdf`` with perturbed joint origins (zero offsets
   0.5 deg, axis tilts 0.2 deg, axis positions 1 mm, per axis and joint, drawn with a seed) is the
   true robot; PyBullet's own forward kinematics of that file at 114 random configurations (the
   board facing the camera) gives one board's pose on the flange (``panda_link8``) per pose, with
   1 mm / 0.1 deg noise per axis, written as an industrial_calibration measurements file.
   ``pipeline calibrate --urdf panda.urdf`` (the unperturbed nominal file as the prior) reports
   its 5-fold held-out median against the nominal model's (camera and board fitted, joints
   nominal). Target: within 1.5x the noise, i.e. 1.5 x 1.54 mm (1.54 mm = the median distance of an
   observation with 1 mm per-axis noise from the truth, the floor of any held-out median); the
   calibrated schema is also scored against the noise-free truth at 200 fresh configurations.
2. The real positioner (data/kinematic_calibration/, see its NOTICE; read as bench_positioner.py
   does): ``pipeline calibrate`` with the two-joint nominal URDF benchmarks/data/positioner.urdf.
   Target: 5-fold held-out median <= 0.13 mm.
3. The Panda's observations of (1) as positions only (a motion-capture CSV through
   ``import-measurements``): the camera-to-base from the points alone (no rotation used; the
   previous release failed with numpy's LinAlgError in the hand-eye step). Target as in (1).

    python benchmarks/bench_calibrate.py [--measurements FILE] [--poses 114] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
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
from pipeline.io.urdf import read_urdf, replace_origins
from pipeline.transforms import invert, matrix_from_pose, matrix_from_rotvec, pose_errors, pose_from_matrix

ROOT = Path(__file__).resolve().parents[1]
POSITIONER = ROOT / "tests" / "data" / "kinematic_calibration" / "measurements.yaml"
POSITIONER_URDF = ROOT / "benchmarks" / "data" / "positioner.urdf"
BIN = Path(sys.executable).parent
CHI3_MEDIAN = 1.5382
FLANGE = "panda_link8"
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))


def pipeline(*args: str) -> dict:
    res = subprocess.run([str(BIN / "pipeline"), *args, "--json"], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"pipeline {' '.join(args)} failed: {res.stderr.strip()}")
    return json.loads(res.stdout)


def perturbed_panda(nominal_text: str, rng: np.random.Generator) -> str:
    """The nominal URDF with each arm joint's origin moved: offset about its axis (z in this file),
    axis tilt about x and y, axis position across it."""
    from pipeline.io.urdf import parse_urdf

    robot = parse_urdf(nominal_text)
    origins = {}
    for name in ARM_JOINTS:
        j = robot.joint(name)
        assert np.allclose(j.axis, [0, 0, 1])
        rho = np.array([*rng.normal(0, 1e-3, 2), 0.0])
        phi = np.array([*rng.normal(0, math.radians(0.2), 2), rng.normal(0, math.radians(0.5))])
        origins[name] = j.origin @ matrix_from_rotvec(phi, rho)
    return replace_origins(nominal_text, origins, comment="perturbed panda: the true robot of bench_calibrate")


def absolute_meshes(text: str, directory: Path) -> str:
    """URDF text whose relative mesh file names point into `directory` (the file is written elsewhere)."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(text)
    for mesh in root.iter("mesh"):
        name = mesh.get("filename", "").removeprefix("package://")
        if name and not Path(name).is_absolute() and "://" not in name:
            mesh.set("filename", str(directory / name))
    return ET.tostring(root, encoding="unicode")


class PandaTruth:
    """PyBullet's forward kinematics of the true (perturbed) Panda."""

    def __init__(self, urdf: Path) -> None:
        import pybullet as pb

        self.pb = pb
        self.client = pb.connect(pb.DIRECT)
        self.body = pb.loadURDF(str(urdf), useFixedBase=True, physicsClientId=self.client)
        self.index = {}
        for i in range(pb.getNumJoints(self.body, physicsClientId=self.client)):
            info = pb.getJointInfo(self.body, i, physicsClientId=self.client)
            self.index[info[1].decode()] = i
            self.index["link:" + info[12].decode()] = i
        pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        ipos, iorn = pb.getDynamicsInfo(self.body, -1, physicsClientId=self.client)[3:5]
        self.world_from_root = matrix_from_pose(pos, orn) @ invert(matrix_from_pose(ipos, iorn))

    def root_from_flange(self, q: np.ndarray) -> np.ndarray:
        pb = self.pb
        for name, v in zip(ARM_JOINTS, q):
            pb.resetJointState(self.body, self.index[name], float(v), physicsClientId=self.client)
        s = pb.getLinkState(self.body, self.index["link:" + FLANGE], computeForwardKinematics=True,
                            physicsClientId=self.client)
        return invert(self.world_from_root) @ matrix_from_pose(s[4], s[5])

    def close(self) -> None:
        self.pb.disconnect(self.client)


CAM_FROM_ROOT = invert(matrix_from_pose([1.4, 0.3, 0.7], [0.0, 0.0, 0.0, 1.0]) @ np.array(
    [[0, 0, -1, 0], [1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1.0]]))  # camera 1.4 m in front, looking at the robot
FLANGE_FROM_BOARD = matrix_from_rotvec([0.0, 0.0, 0.4], [0.02, -0.01, 0.06])


def panda_poses(truth: PandaTruth, limits: list[tuple[float, float]], n: int, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray]:
    """`n` configurations whose board is in front of the camera and faces it; ``(n, 7)`` and the true
    cam_from_board ``(n, 4, 4)``."""
    qs, poses = [], []
    lo, hi = np.array(limits).T
    while len(qs) < n:
        q = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo))
        pose = CAM_FROM_ROOT @ truth.root_from_flange(q) @ FLANGE_FROM_BOARD
        t = pose[:3, 3]
        facing = -pose[:3, 2] @ t / np.linalg.norm(t)
        if t[2] > 0.4 and facing > math.cos(math.radians(70)):
            qs.append(q)
            poses.append(pose)
    return np.array(qs), np.array(poses)


def noisy(poses: np.ndarray, sigma_t: float, sigma_r: float, rng: np.random.Generator) -> np.ndarray:
    out = poses.copy()
    for k in range(len(out)):
        out[k] = out[k] @ matrix_from_rotvec(rng.normal(0, sigma_r, 3))
        out[k, :3, 3] += rng.normal(0, sigma_t, 3)
    return out


def measurements_yaml(q: np.ndarray, poses: np.ndarray) -> str:
    entries = {}
    for k, (qk, pk) in enumerate(zip(q, poses)):
        t, quat = pose_from_matrix(pk)
        entries[str(1_700_000_000 + k)] = {
            "camera_joints": [], "target_joints": [float(v) for v in qk],
            "pose": dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"), (float(v) for v in (*t, *quat))))}
    return yaml.safe_dump(entries)


def bench_panda(n_poses: int, work: Path, seed: int = 0) -> dict:
    import pybullet_data

    rng = np.random.default_rng(seed)
    nominal = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
    nominal_text = nominal.read_text()
    true_urdf = work / "panda_true.urdf"
    true_urdf.write_text(absolute_meshes(perturbed_panda(nominal_text, rng), nominal.parent))
    truth = PandaTruth(true_urdf)
    robot, _ = read_urdf(nominal)
    limits = [robot.joint(j).limits for j in ARM_JOINTS]
    q, exact = panda_poses(truth, limits, n_poses, rng)
    q_fresh, exact_fresh = panda_poses(truth, limits, 200, rng)
    truth.close()
    sigma_t, sigma_r = 1e-3, math.radians(0.1)
    (work / "panda.yaml").write_text(measurements_yaml(q, noisy(exact, sigma_t, sigma_r, rng)))
    t0 = time.perf_counter()
    out = pipeline("calibrate", str(work / "panda.yaml"), "--urdf", str(nominal), "--part", f"{FLANGE}=board",
                   "-o", str(work / "panda"))
    seconds = time.perf_counter() - t0
    schema = load_schema(work / "panda")
    dt, dr = pose_errors(schema.predict(q_fresh, ["board"])["board"], exact_fresh)
    # the same observations as positions only (a motion-capture CSV): no rotation is used
    observed = noisy(exact, sigma_t, sigma_r, np.random.default_rng(seed + 1))
    lines = [",".join([*ARM_JOINTS, "board_x", "board_y", "board_z"])]
    lines += [",".join(f"{v:.9g}" for v in (*qk, *pk[:3, 3])) for qk, pk in zip(q, observed)]
    (work / "points.csv").write_text("\n".join(lines) + "\n")
    pipeline("import-measurements", str(work / "points.csv"), "-o", str(work / "points"))
    t0 = time.perf_counter()
    positions = pipeline("calibrate", str(work / "points"), "--urdf", str(nominal), "--part", f"{FLANGE}=board",
                         "-o", str(work / "panda_points"))
    positions_seconds = time.perf_counter() - t0
    return {"poses": n_poses, "seconds": seconds, "result": out, "truth_median_mm": float(np.median(dt) * 1e3),
            "truth_median_deg": float(np.degrees(np.median(dr))), "noise_floor_mm": CHI3_MEDIAN * sigma_t * 1e3,
            "positions": {"seconds": positions_seconds, "result": positions}}


def bench_positioner(path: Path, work: Path) -> dict:
    t0 = time.perf_counter()
    out = pipeline("calibrate", str(path), "--urdf", str(POSITIONER_URDF), "--part", "table=target",
                   "-o", str(work / "positioner"))
    return {"seconds": time.perf_counter() - t0, "result": out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--measurements", type=Path, default=POSITIONER, help="the positioner's measurements.yaml")
    ap.add_argument("--poses", type=int, default=114, help="Panda poses")
    ap.add_argument("--json", type=Path, default=None, help="Write the result (benchmark contract) here.")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        panda = bench_panda(args.poses, Path(tmp))
        pos = bench_positioner(args.measurements, Path(tmp))
    rows = []
    figures = {}
    for name, r, target in (("panda (synthetic, perturbed origins)", panda, 1.5 * panda["noise_floor_mm"]),
                            ("panda, positions only", panda["positions"], 1.5 * panda["noise_floor_mm"]),
                            ("positioner (real)", pos, 0.13)):
        h = r["result"]["heldout"]
        nom, cal = h["nominal"], h["calibrated"]
        def deg(v: float | None) -> str:
            return "-" if v is None else f"{math.degrees(v):.4f}"

        rows.append([name, h["folds"], f"{nom['translation_median'] * 1e3:.3f}",
                     deg(nom["rotation_median"]), f"{cal['translation_median'] * 1e3:.3f}",
                     deg(cal["rotation_median"]), f"{cal['translation_p95'] * 1e3:.3f}",
                     f"<= {target:.2f} mm", "yes" if cal["translation_median"] * 1e3 <= target else "NO",
                     f"{r['seconds']:.0f}"])
        key = "panda" if r is panda else "panda_positions" if r is panda["positions"] else "positioner"
        figures[f"{key}_nominal_median_mm"] = nom["translation_median"] * 1e3
        figures[f"{key}_calibrated_median_mm"] = cal["translation_median"] * 1e3
        figures[f"{key}_target_mm"] = target
    figures["panda_truth_median_mm"] = panda["truth_median_mm"]
    columns = ["data", "folds", "nominal median (mm)", "nominal (deg)", "calibrated median (mm)", "calibrated (deg)",
               "calibrated p95 (mm)", "target", "met", "seconds"]
    print("pipeline calibrate: k-fold held-out errors, nominal model (camera and parts fitted) vs calibrated")
    for r in rows:
        print("  " + " | ".join(str(c) for c in r))
    print(f"  panda: noise floor (median distance of a 1 mm-per-axis observation from the truth) "
          f"{panda['noise_floor_mm']:.2f} mm; the calibrated schema against the noise-free truth at 200 fresh poses: "
          f"median {panda['truth_median_mm']:.3f} mm / {panda['truth_median_deg']:.4f} deg")
    if args.json:
        write_benchmark(args.json, name="calibrate", title="Calibration from a nominal URDF: held-out errors",
                        script="benchmarks/bench_calibrate.py", columns=columns, rows=rows,
                        notes=["panda: pybullet_data franka_panda/panda.urdf, perturbed origins as the true robot, "
                               f"{args.poses} poses, 1 mm / 0.1 deg noise per axis",
                               "positioner: industrial_calibration's kinematic_calibration example (see its NOTICE)"],
                        figures=figures)


if __name__ == "__main__":
    main()
