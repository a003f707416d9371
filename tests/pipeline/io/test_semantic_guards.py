"""Semantic guards: a bag's payload has no checksum, so a value changed in it is caught only if it
cannot be right (a command of 10^12 rad, a tag metres outside its workspace, a pose that
jumps away from two neighbours in time that agree). Such rows are dropped, counted as invalid
content in summary.json, and refused by --strict; values that could be right pass."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.perception.extraction import ExtractCounts, _implausible
from tests.helpers import run_main
from tests.userlogs import write_tag_array_bag

JOINTS = ["j1", "j2"]


def _arm(q: np.ndarray) -> dict[int, np.ndarray]:
    """camera-from-tag of a base tag and of a tag 0.3 m out on two joints, about 1 m in front."""
    base = np.eye(4)
    base[:3, 3] = (0.0, 0.1, 1.0)
    c1, s1, c2, s2 = np.cos(q[0]), np.sin(q[0]), np.cos(q[1]), np.sin(q[1])
    rz = np.array([[c1, -s1, 0], [s1, c1, 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, c2, -s2], [0, s2, c2]])
    hand = np.eye(4)
    hand[:3, :3] = rz @ rx
    hand[:3, 3] = base[:3, 3] + rz @ rx @ np.array([0.3, 0.0, 0.0])
    return {0: base, 1: hand}


def _bag(path: Path, *, steps: int = 60, period_ns: int = 500_000_000,
         damage: dict[int, tuple[str, float]] | None = None) -> Path:
    rng = np.random.default_rng(3)
    qs = rng.uniform(-1.0, 1.0, size=(steps, 2))
    commands, tags = [], {}
    for k, q in enumerate(qs):
        t_ns = 10**9 + k * period_ns
        poses = _arm(q)
        command = q.copy()
        what, value = (damage or {}).get(k, ("", 0.0))
        if what == "command":
            command[1] = value
        elif what == "z":
            poses[1] = poses[1].copy()
            poses[1][2, 3] = value
        commands.append((t_ns, JOINTS, command))
        tags[t_ns] = poses
    write_tag_array_bag(path, commands, tags, size=0.05)
    return path


def _extract(log: Path, out: Path, *extra: str) -> tuple[int, dict, str]:  # type: ignore[type-arg]
    res = run_main(["extract", str(log), "-o", str(out), "--command-topic", "/joint_command",
                    "--observed-topic", "/tag_detections", *extra])
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else {}
    return res.exit_code, summary, res.stderr


def test_values_no_arm_can_give_are_dropped_counted_and_refused_by_strict(tmp_path: Path) -> None:
    # an exponent bit flipped in a command (10^12 rad), in a tag's z (1 m -> 8 m: 100 m is refused as
    # a pose by itself), a sign bit (-1 m)
    log = _bag(tmp_path / "damaged", damage={20: ("command", 1e12), 30: ("z", 8.0), 40: ("z", -1.0)})
    code, summary, stderr = _extract(log, tmp_path / "ex")
    assert code == 0
    assert summary["damage"]["invalid"] == {"implausible_command": 1, "implausible_pose": 2}
    assert summary["steps"] == 59 and summary["damage"]["steps_lost"] == 1
    reasons = " ".join(summary["damage"]["reasons"])
    assert "beyond 1000 rad or m" in reasons and reasons.count("workspace") == 2
    assert "implausible" in stderr
    import pyarrow.parquet as pq

    obs = pq.read_table(tmp_path / "ex" / "observations.parquet").to_pandas()
    assert 20 not in set(obs.step) and 30 not in set(obs[obs.part == "tag_1"].step)
    assert 40 not in set(obs[obs.part == "tag_1"].step) and 30 in set(obs[obs.part == "tag_0"].step)
    assert float(obs.tz.max()) < 2.0
    code, _, stderr = _extract(log, tmp_path / "strict", "--strict")
    assert code == 1 and "implausible" in stderr


def test_a_clean_bag_and_values_an_arm_could_give_pass(tmp_path: Path) -> None:
    code, summary, _ = _extract(_bag(tmp_path / "clean"), tmp_path / "ex")
    assert code == 0 and summary["damage"]["invalid"] == {} and summary["steps"] == 60
    # a z halved (1 m -> 0.5 m, a flipped exponent bit) lies inside what the tag could do: not caught
    code, summary, _ = _extract(_bag(tmp_path / "halved", damage={30: ("z", 0.5)}), tmp_path / "ex2")
    assert code == 0 and summary["damage"]["invalid"] == {}


def _rows(p: np.ndarray, t_s: np.ndarray) -> dict[str, list]:  # type: ignore[type-arg]
    n = len(p)
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    rows: dict[str, list] = {"step": list(range(n)), "t_ns": list((t_s * 1e9).astype(np.int64)),  # type: ignore[type-arg]
                             "part": ["hand"] * n}
    for i, k in enumerate(("tx", "ty", "tz")):
        rows[k] = list(p[:, i])
    for i, k in enumerate(("qx", "qy", "qz", "qw")):
        rows[k] = list(q[:, i])
    return rows


def test_a_spike_between_two_frames_that_agree_is_dropped_and_smooth_motion_is_not() -> None:
    # 30 Hz continuous motion at up to 0.5 m/s, 1 mm of noise
    t = np.arange(300) / 30.0
    rng = np.random.default_rng(5)
    p = np.column_stack([0.3 * np.sin(t), 0.2 * np.cos(0.7 * t), 1.0 + 0.1 * np.sin(1.3 * t)])
    p += rng.normal(0, 0.001, p.shape)
    actions = [(k, int(t[k] * 1e9), np.array([t[k]])) for k in range(len(t))]
    counts = ExtractCounts(per_part={"hand": len(t)})
    _, rows = _implausible(actions, _rows(p, t), counts, log="run.bag")
    assert counts.invalid == {} and len(rows["part"]) == len(t)
    bad = p.copy()
    bad[100, 2] += 0.3  # one frame 0.3 m off: 9 m/s for a thirtieth of a second, and back
    counts = ExtractCounts(per_part={"hand": len(t)})
    _, rows = _implausible(actions, _rows(bad, t), counts, log="run.bag")
    assert counts.invalid == {"implausible_pose": 1} and 100 not in rows["step"] and len(rows["part"]) == len(t) - 1
    assert "jumps 0.297 m away from both its neighbours in time" in counts.reasons[0]
    # stop-and-go steps a second apart: neighbours in time say nothing about each other
    slow = t * 30.0
    counts = ExtractCounts(per_part={"hand": len(t)})
    _implausible(actions, _rows(bad, slow), counts, log="run.bag")
    assert counts.invalid == {}


@pytest.mark.parametrize("scenario", ["blocked-joint", "deformed-limb"])
def test_the_recorders_faults_are_not_taken_for_implausible_values(shared_log, scenario: str,  # type: ignore[no-untyped-def]
                                                                   tmp_path: Path) -> None:
    from tests.conftest import FAST_NOISE

    log = shared_log(arm="sturm4", scenario=scenario, steps=230, seed=1, name=f"{scenario}.mcap", **FAST_NOISE)
    res = run_main(["extract", str(log), "-o", str(tmp_path / "ex"), "--strict"])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "ex" / "summary.json").read_text())["damage"]["invalid"] == {}
