"""Long serial chains learned from scratch (no URDF), through the command line.

One observed part behind seven joints: pybullet_data's ``franka_panda/panda.urdf`` (the true robot,
PyBullet's own forward kinematics), a board on the flange (``panda_link8``), 150 random
configurations inside 80 % of each joint's range with the board facing a camera 1.6 m away, 1 mm /
0.1 deg noise per axis (seed 0). Each of 5 folds (pose index mod 5) runs the plain command line on
the other 120 poses, nothing tuned::

    pipeline import-measurements train.yaml -o ex --part board --joint-names panda_joint1,...
    pipeline fit ex -o fit --theta auto
    pipeline select fit

and the selected schema predicts the held-out poses (`BodySchema.predict`); the figure is the
median distance from the held-out observations (its floor: 1.54 mm, the median distance of an
observation with 1 mm per-axis noise from the truth; target 1.5x that, 2.3 mm). The same with the
board's positions only (a motion-capture CSV: ``import-measurements train.csv``). Structure: the
selected edge from the camera to the board holds the seven arm joints, in chain order.

Each fold's schema also goes through ``pipeline export-urdf``: the URDF's forward kinematics
(yourdfpy) against `BodySchema.predict` at 100 random configurations (target: 0.1 mm, nothing
approximated).

Two hands behind a torso: ``tests/data/torso_two_arms.urdf`` (a waist yaw and pitch, then two
five-joint arms: 12 joints, 7 behind each hand), 500 random configurations inside 80 % of each
range, each hand's marker position only (a motion-capture CSV), 1 mm noise per axis, through the
same plain command line; the schema predicts 200 further configurations. Target: each hand's chain
(its 7 joints, none of the other arm's) to <= 5 mm held out, fit and select in under a minute.

Beside: the figures of the previous release on the same data (the issue that asked for this:
594 mm, a rigid model selected because --theta auto took the noise from a weak model), and the
library's cost of one 7-joint chain from 150 poses (`pipeline.learn.kinematic.chain.fit_chain`).

    python benchmarks/bench_chain.py [--poses 150] [--folds 5] [--torso-poses 500] [--only panda|torso]
                                     [--json docs/results/chain.json]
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_calibrate import ARM_JOINTS, FLANGE_FROM_BOARD, PandaTruth, measurements_yaml, noisy  # noqa: E402

from pipeline.io.benchmarks import write_benchmark  # noqa: E402
from pipeline.io.schemas import load_schema  # noqa: E402
from pipeline.transforms import invert, matrix_from_pose  # noqa: E402

BIN = Path(sys.executable).parent
CHI3_MEDIAN = 1.5382
#: the previous release on this data set (plain CLI, 5-fold held-out median), and the target
PREVIOUS_MM = 594.0
TARGET_FACTOR = 1.5
#: the camera 1.6 m in front of the robot's base, at 0.7 m height, looking at it
CAM_FROM_ROOT = invert(matrix_from_pose([1.6, 0.0, 0.7], [0.0, 0.0, 0.0, 1.0]) @ np.array(
    [[0, 0, -1, 0], [1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1.0]]))


def pipeline(*args: str) -> tuple[dict, str]:
    res = subprocess.run([str(BIN / "pipeline"), *args, "--json"], capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"pipeline {' '.join(args)} failed: {res.stderr.strip()}")
    return json.loads(res.stdout), res.stderr


def panda_set(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` configurations ``(n, 7)``, the true cam_from_board ``(n, 4, 4)`` and the noisy observations."""
    import pybullet_data

    from pipeline.io.urdf import read_urdf

    rng = np.random.default_rng(seed)
    urdf = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
    robot, _ = read_urdf(urdf)
    lo, hi = np.array([robot.joint(j).limits for j in ARM_JOINTS]).T
    truth = PandaTruth(urdf)
    qs, poses = [], []
    while len(qs) < n:
        q = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo))
        pose = CAM_FROM_ROOT @ truth.root_from_flange(q) @ FLANGE_FROM_BOARD
        t = pose[:3, 3]
        if t[2] > 0.4 and -pose[:3, 2] @ t / np.linalg.norm(t) > math.cos(math.radians(70)):
            qs.append(q)
            poses.append(pose)
    truth.close()
    exact = np.array(poses)
    return np.array(qs), exact, noisy(exact, 1e-3, math.radians(0.1), rng)


def positions_csv(q: np.ndarray, poses: np.ndarray) -> str:
    lines = [",".join([*ARM_JOINTS, "board_x", "board_y", "board_z"])]
    lines += [",".join(f"{v:.9g}" for v in (*qk, *pk[:3, 3])) for qk, pk in zip(q, poses)]
    return "\n".join(lines) + "\n"


def run_fold(work: Path, q: np.ndarray, obs: np.ndarray, test: np.ndarray, *, positions: bool) -> dict:
    """The plain command line on the training poses; held-out distances of the selected schema."""
    train = ~test
    work.mkdir(parents=True)
    if positions:
        src = work / "train.csv"
        src.write_text(positions_csv(q[train], obs[train]))
        args = ["import-measurements", str(src), "-o", str(work / "ex")]
    else:
        src = work / "train.yaml"
        src.write_text(measurements_yaml(q[train], obs[train]))
        args = ["import-measurements", str(src), "-o", str(work / "ex"), "--part", "board", "--joint-names",
                ",".join(ARM_JOINTS)]
    pipeline(*args)
    t0 = time.perf_counter()
    fit, _ = pipeline("fit", str(work / "ex"), "-o", str(work / "fit"), "--theta", "auto")
    selected, _ = pipeline("select", str(work / "fit"))
    seconds = time.perf_counter() - t0
    schema = load_schema(work / "fit")
    pred = schema.predict(q[test], ["board"])["board"]
    dist = np.linalg.norm(pred[:, :3, 3] - obs[test][:, :3, 3], axis=1)
    edge = next(e for e in selected["edges"] if e["child"] == "board")
    chain = [j["action"] for j in edge["model"].get("joints", [])] if edge["model"]["kind"] != "gp" else []
    export = export_deviation(work / "fit", work / "robot.urdf", schema)
    return {"distances": dist.tolist(), "seconds": seconds, "actions": edge["actions"], "chain": chain,
            "kind": edge["model"]["kind"], "theta_t_m": fit["theta_t_m"], "export": export}


def export_deviation(schema_dir: Path, urdf: Path, schema) -> dict:  # type: ignore[no-untyped-def]
    """``pipeline export-urdf`` of the schema: what it approximated, and the largest distance of the
    board between the URDF's forward kinematics (yourdfpy) and `BodySchema.predict` at 100 random
    configurations inside the joint ranges."""
    import yourdfpy

    out, _ = pipeline("export-urdf", str(schema_dir), "-o", str(urdf))
    robot = yourdfpy.URDF.load(str(urdf))
    rng = np.random.default_rng(1)
    ranges = schema.joint_ranges or {}
    lo = np.array([ranges[j][0] for j in schema.joints])
    hi = np.array([ranges[j][1] for j in schema.joints])
    q = rng.uniform(lo, hi, (100, len(schema.joints)))
    pred = schema.predict(q)
    worst = 0.0
    for part in schema.parts[1:]:
        for row, want in zip(q, pred[part]):
            robot.update_cfg({j: float(row[schema.joints.index(j.split("__")[0])]) for j in robot.actuated_joint_names})
            got = robot.get_transform(frame_to=part, frame_from=schema.root)
            worst = max(worst, float(np.linalg.norm(got[:3, 3] - want[:3, 3])))
    return {"approximated": len(out["approximated"]), "max_mm": worst * 1e3}


def bench_cli(q: np.ndarray, obs: np.ndarray, folds: int, work: Path, *, positions: bool) -> dict:
    runs = []
    for f in range(folds):
        test = np.arange(len(q)) % folds == f
        runs.append(run_fold(work / f"{'pos' if positions else 'pose'}_{f}", q, obs, test, positions=positions))
    dist = np.concatenate([r["distances"] for r in runs])
    exact = sum(r["actions"] == list(ARM_JOINTS) and r["chain"] == list(ARM_JOINTS) for r in runs)
    return {"export_max_mm": max(r["export"]["max_mm"] for r in runs),
            "export_approximated": sum(r["export"]["approximated"] for r in runs),
            "median_mm": float(np.median(dist) * 1e3), "p95_mm": float(np.percentile(dist, 95) * 1e3),
            "structure_exact": int(exact), "folds": folds, "seconds_per_fold": float(np.mean([r["seconds"] for r in runs])),
            "theta_t_mm": float(np.median([r["theta_t_m"] for r in runs]) * 1e3),
            "kinds": sorted({r["kind"] for r in runs})}


def bench_one_chain(q: np.ndarray, obs: np.ndarray, repeat: int = 3) -> dict:
    """`fit_chain` of the seven joints on all poses: best wall-clock time of `repeat`."""
    from pipeline.learn.kinematic import chain

    best = math.inf
    fit = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        fit = chain.fit_chain(q, obs[None], kinds=["revolute"] * 7, sigma_t=1e-3, sigma_r=math.radians(0.1))
        best = min(best, time.perf_counter() - t0)
    assert fit is not None
    return {"seconds": best, "usable": bool(fit.fit.usable[0]), "order": fit.fit.order[0].tolist(),
            "residual_sigma_mm": float(fit.fit.residual_sigma_t[0] * 1e3)}


TORSO_URDF = Path(__file__).resolve().parents[1] / "tests" / "data" / "torso_two_arms.urdf"
TORSO_HANDS = {"lhand": "l_hand_marker", "rhand": "r_hand_marker"}
#: the torso's targets: held-out median per hand (mm) and fit + select (s)
TORSO_TARGET_MM, TORSO_TARGET_S = 5.0, 60.0
#: the previous release on the torso set: fit --theta auto refused (every hand's chain held all
#: 12 joints, and the other arm's five cannot be unit-scale joints of it)
TORSO_PREVIOUS = "refused"


def torso_set(n: int, seed: int) -> tuple[list[str], np.ndarray, dict[str, np.ndarray]]:
    """Joint names, ``n`` configurations and each hand's noisy marker positions ``(n, 3)`` in a
    motion-capture frame."""
    from pipeline.io.urdf import read_urdf

    robot, _ = read_urdf(TORSO_URDF)
    names = list(robot.movable_joints)
    lo, hi = np.array([robot.joint(j).limits for j in names]).T
    rng = np.random.default_rng(seed)
    q = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), (n, len(names)))
    fk = robot.forward({j: q[:, i] for i, j in enumerate(names)}, list(TORSO_HANDS.values()))
    mocap_from_base = matrix_from_pose([2.0, 0.3, -1.0], [0.0, 0.0, 0.38268343, 0.92387953])
    hands = {h: (mocap_from_base @ fk[link])[:, :3, 3] + rng.normal(0.0, 1e-3, (n, 3))
             for h, link in TORSO_HANDS.items()}
    return names, q, hands


def bench_torso(n: int, seed: int, work: Path) -> dict:
    """The plain command line on `torso_set`; held-out distances per hand on 200 other configurations."""
    names, q, hands = torso_set(n, seed)
    _, q_test, hands_test = torso_set(200, seed + 1000)
    lines = [",".join([*names, *(f"{h}_{c}" for h in hands for c in "xyz")])]
    lines += [",".join(f"{v:.9g}" for v in (*q[i], *(v for h in hands for v in hands[h][i]))) for i in range(n)]
    work.mkdir(parents=True)
    (work / "train.csv").write_text("\n".join(lines) + "\n")
    pipeline("import-measurements", str(work / "train.csv"), "-o", str(work / "ex"))
    t0 = time.perf_counter()
    pipeline("fit", str(work / "ex"), "-o", str(work / "fit"), "--theta", "auto")
    selected, _ = pipeline("select", str(work / "fit"))
    seconds = time.perf_counter() - t0
    schema = load_schema(work / "fit")
    cols = [schema.joints.index(j) for j in names] if set(schema.joints) == set(names) else None
    per: dict[str, dict] = {}
    for hand in hands:
        edge = next(e for e in selected["edges"] if e["child"] == hand)
        side = hand[0]
        want = [j for j in names if j.startswith("torso_") or j.startswith(side + "_")]
        row: dict = {"actions": edge["actions"], "exact": sorted(edge["actions"]) == sorted(want)}
        if cols is not None:
            x = np.zeros((len(q_test), len(schema.joints)))
            x[:, cols] = q_test
            pred = schema.predict(x, [hand])[hand]
            row["median_mm"] = float(np.median(np.linalg.norm(pred[:, :3, 3] - hands_test[hand], axis=1)) * 1e3)
        per[hand] = row
    return {"hands": per, "seconds": seconds, "joints": len(names)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=150)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="Write the result (benchmark contract) here.")
    ap.add_argument("--torso-poses", type=int, default=500)
    ap.add_argument("--only", choices=["panda", "torso"], default=None,
                    help="Run one of the two data sets (a JSON needs both).")
    args = ap.parse_args()
    if args.json and args.only:
        raise SystemExit("bench_chain: --json needs both data sets (drop --only)")
    if args.only != "panda":
        with tempfile.TemporaryDirectory() as tmp:
            torso = bench_torso(args.torso_poses, args.seed, Path(tmp) / "torso")
        print(f"two hands behind a torso ({torso['joints']} joints, {args.torso_poses} configurations, positions "
              "only, 1 mm noise), plain CLI, 200 held-out configurations")
        print("  hand | previous release | actions of its edge | its 7 joints, none of the other arm's | "
              f"held-out median (mm) | target | fit+select (s, target < {TORSO_TARGET_S:.0f})")
        for hand, r in torso["hands"].items():
            print(f"  {hand} | {TORSO_PREVIOUS} | {','.join(r['actions'])} | {'yes' if r['exact'] else 'NO'} | "
                  f"{r.get('median_mm', math.nan):.2f} | <= {TORSO_TARGET_MM:.1f} | {torso['seconds']:.1f}")
        if args.only == "torso":
            return
    q, exact, obs = panda_set(args.poses, args.seed)
    floor = CHI3_MEDIAN * 1.0
    target = TARGET_FACTOR * floor
    with tempfile.TemporaryDirectory() as tmp:
        pose = bench_cli(q, obs, args.folds, Path(tmp), positions=False)
        pos = bench_cli(q, obs, args.folds, Path(tmp), positions=True)
    one = bench_one_chain(q, obs)
    rows = []
    for name, r in (("Panda flange, 6D poses", pose), ("Panda flange, positions only", pos)):
        rows.append([name, args.poses, r["folds"], f"{PREVIOUS_MM:.0f}" if r is pose else "-", f"{r['median_mm']:.2f}",
                     f"{r['p95_mm']:.2f}", f"<= {target:.2f}", "yes" if r["median_mm"] <= target else "NO",
                     f"{r['structure_exact']}/{r['folds']}", ",".join(r["kinds"]), f"{r['theta_t_mm']:.1f}",
                     f"{r['seconds_per_fold']:.1f}", f"{r['export_max_mm']:.4f} ({r['export_approximated']})"])
    columns = ["data", "poses", "folds", "previous release median (mm)", "held-out median (mm)", "p95 (mm)",
               "target", "met", "7 joints in order", "model kind", "theta_t auto (mm)", "fit+select s/fold",
               "export-urdf vs predict, max mm (edges approximated)"]
    print("plain CLI (import-measurements -> fit --theta auto -> select), held-out distance from the observations")
    print("  " + " | ".join(columns))
    for r in rows:
        print("  " + " | ".join(str(c) for c in r))
    print(f"  noise floor {floor:.2f} mm (1 mm per axis); the previous release selected a rigid model "
          f"({PREVIOUS_MM:.0f} mm): its --theta auto took the noise from the best weak model")
    print(f"  one 7-joint chain from {args.poses} poses (fit_chain): {one['seconds']:.2f} s, usable {one['usable']}, "
          f"order {one['order']}, residual sigma {one['residual_sigma_mm']:.2f} mm per axis")
    figures = {"pose_median_mm": pose["median_mm"], "position_median_mm": pos["median_mm"], "target_mm": target,
               "previous_median_mm": PREVIOUS_MM, "pose_structure_exact": pose["structure_exact"],
               "position_structure_exact": pos["structure_exact"], "folds": args.folds,
               "one_chain_seconds": one["seconds"], "one_chain_residual_sigma_mm": one["residual_sigma_mm"],
               "pose_export_max_mm": pose["export_max_mm"], "position_export_max_mm": pos["export_max_mm"]}
    if args.only is None:
        for hand, r in torso["hands"].items():
            rows.append([f"torso, {hand} (positions only)", args.torso_poses, "200 held out", TORSO_PREVIOUS,
                         f"{r.get('median_mm', math.nan):.2f}", "-", f"<= {TORSO_TARGET_MM:.1f}",
                         "yes" if r.get("median_mm", math.inf) <= TORSO_TARGET_MM else "NO",
                         "its 7 joints" if r["exact"] else "NO: " + ",".join(r["actions"]), "kinematic", "-",
                         f"{torso['seconds']:.1f}", "-"])
            figures[f"torso_{hand}_median_mm"] = r.get("median_mm", math.nan)
            figures[f"torso_{hand}_exact"] = bool(r["exact"])
        figures["torso_seconds"] = torso["seconds"]
    if args.json:
        write_benchmark(args.json, name="chain", title="Long chains from scratch: a Panda flange through the CLI",
                        script="benchmarks/bench_chain.py", columns=columns, rows=rows, figures=figures,
                        notes=[f"pybullet_data franka_panda/panda.urdf, {args.poses} random configurations inside 80 % "
                               "of each range, board on panda_link8 facing a camera 1.6 m away, 1 mm / 0.1 deg noise "
                               f"per axis, seed {args.seed}; fold = pose index mod {args.folds}",
                               f"target: {TARGET_FACTOR}x the noise floor ({floor:.2f} mm)",
                               f"one 7-joint chain from {args.poses} poses: {one['seconds']:.2f} s (best of 3)",
                               f"torso: tests/data/torso_two_arms.urdf (12 joints, 7 behind each hand), "
                               f"{args.torso_poses} random configurations inside 80 % of each range, each hand's "
                               "marker position only, 1 mm noise per axis; 200 further configurations held out; "
                               "the previous release's fit --theta auto refused (each hand's chain held all 12 "
                               "joints)"])


if __name__ == "__main__":
    main()
