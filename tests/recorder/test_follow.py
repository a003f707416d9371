"""Closed-loop following in the simulator, scored against ground truth from the log."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.control.ik import solve_ik
from pipeline.errors import BodySchemaError, ConfigError, InputFileError, LogFormatError
from pipeline.io.schemas import load_schema
from pipeline.monitor import Monitor
from pipeline.stages.analytic import run_analytic
from pipeline.stages.control import control_error
from recorder.arms import load_arm
from recorder.babble import ObserveMode, RecordSettings
from recorder.follow import FollowSettings, Trajectory, follow, load_trajectory, make_trajectory
from recorder.scenarios import load_scenario
from tests.helpers import record_log

BENT_NOW = """description: bent from the first step
events:
  - {step: 0, fault: bent, kind: deform-link, link: middle, bend_deg: 45}
"""


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    tmp = tmp_path_factory.mktemp("follow")
    log = tmp / "healthy.mcap"
    record_log(log, arm="sturm4", steps=5, seed=1, teleport=True)
    run_analytic(log, tmp / "eng")
    arm = load_arm("sturm4", fiducials=None, workdir=tmp)
    (tmp / "bent.yaml").write_text(BENT_NOW)
    return tmp, arm, load_schema(tmp / "eng"), make_trajectory(arm, 8, seed=2)


def fast(seed: int = 0) -> RecordSettings:
    return RecordSettings(steps=1, seed=seed, observe=ObserveMode.SYNTHETIC, noise_mm=1.0, noise_deg=0.3, teleport=True)


def test_trajectory_is_reachable_by_construction(world) -> None:  # type: ignore[no-untyped-def]
    _, _, exact, traj = world
    assert traj.points.shape == (8, 3) and traj.part == exact.end_effector
    assert np.all(np.linalg.norm(np.diff(traj.points, axis=0), axis=1) > 0)  # it moves
    start = None
    for p in traj.points:
        r = solve_ik(exact, p, start=start)
        assert r.converged
        start = r.actions


def test_exact_schema_follows_closely_and_a_bend_throws_it_off(world) -> None:  # type: ignore[no-untyped-def]
    tmp, arm, exact, traj = world
    healthy = follow(arm, load_scenario("babble", arm), exact, traj, FollowSettings(record=fast()), tmp / "a.mcap")
    scored = control_error(tmp / "a.mcap")
    assert scored["waypoints"] == 8 and scored["converged"] == 8
    assert scored["mean_m"] == pytest.approx(float(np.mean(healthy.errors_m)))
    assert scored["mean_m"] < 0.02  # only the physics' settling error remains
    bent = load_scenario(str(tmp / "bent.yaml"), arm)
    follow(arm, bent, exact, traj, FollowSettings(record=fast()), tmp / "b.mcap")
    assert control_error(tmp / "b.mcap")["mean_m"] > 0.08


@pytest.mark.slow
def test_adaptation_repairs_control_after_a_bend(world) -> None:  # type: ignore[no-untyped-def]
    tmp, arm, exact, traj = world
    bent = load_scenario(str(tmp / "bent.yaml"), arm)
    monitor = Monitor(exact)
    out = follow(arm, bent, monitor, traj, FollowSettings(record=fast(), adapt_steps=80), tmp / "c.mcap")
    assert out.adapt_steps >= 80 and monitor.events, "the bend was never detected"
    assert monitor.current_schema().valid
    assert control_error(tmp / "c.mcap")["mean_m"] < 0.04  # the static schema misses by > 80 mm (test above)


@pytest.mark.slow
def test_visual_corrections_reduce_the_miss(world) -> None:  # type: ignore[no-untyped-def]
    tmp, arm, exact, traj = world
    bent = load_scenario(str(tmp / "bent.yaml"), arm)
    follow(arm, bent, exact, traj, FollowSettings(record=fast(), corrections=3), tmp / "d.mcap")
    scored = control_error(tmp / "d.mcap")
    assert all(r["attempts"] == 4 for r in scored["rows"])
    assert scored["mean_m"] < 0.03  # re-aiming by the observed miss undoes most of the bend


def test_adaptation_needs_a_monitor(world) -> None:  # type: ignore[no-untyped-def]
    tmp, arm, exact, traj = world
    with pytest.raises(ConfigError, match="needs a monitor"):
        follow(arm, load_scenario("babble", arm), exact, traj, FollowSettings(record=fast(), adapt_steps=5),
               tmp / "x.mcap")
    assert not (tmp / "x.mcap").exists()


def test_trajectory_files(tmp_path: Path) -> None:
    t = Trajectory(np.array([[0.1, 0.2, 1.0], [0.0, 0.1, 1.1]]), "hand")
    (tmp_path / "t.json").write_text(json.dumps(t.to_json()))
    assert np.allclose(load_trajectory(tmp_path / "t.json").points, t.points)
    (tmp_path / "t.csv").write_text("x,y,z\n0.1,0.2,1.0\n0.0,0.1,1.1\n")
    assert load_trajectory(tmp_path / "t.csv", "hand").part == "hand"
    with pytest.raises(ConfigError, match="pass --part"):
        load_trajectory(tmp_path / "t.csv")
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(InputFileError, match="columns x, y, z"):
        load_trajectory(tmp_path / "bad.csv", "hand")
    with pytest.raises(InputFileError, match="no such trajectory"):
        load_trajectory(tmp_path / "none.json")
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(InputFileError, match="not a trajectory"):
        load_trajectory(tmp_path / "other.json")


def test_control_error_of_a_babbling_log_says_what_is_wrong(world) -> None:  # type: ignore[no-untyped-def]
    tmp, *_ = world
    with pytest.raises(LogFormatError, match="not a following log"):
        control_error(tmp / "healthy.mcap")
    assert issubclass(LogFormatError, BodySchemaError)


@pytest.mark.slow
def test_follow_cli_end_to_end(world, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    tmp, *_ = world
    bin_dir = Path(sys.executable).parent
    traj = tmp_path / "traj.json"
    res = subprocess.run([str(bin_dir / "recorder"), "trajectory", "--arm", "sturm4", "--waypoints", "4",
                          "-o", str(traj)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    log = tmp_path / "f.mcap"
    res = subprocess.run([str(bin_dir / "recorder"), "follow", "--arm", "sturm4", "--schema", str(tmp / "eng"),
                          "--trajectory", str(traj), "--observe", "synthetic", "--motion", "teleport",
                          "-o", str(log), "--json"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["waypoints"] == 4
    res = subprocess.run([str(bin_dir / "pipeline"), "control-error", str(log), "--json"], capture_output=True,
                         text=True)
    assert res.returncode == 0 and json.loads(res.stdout)["waypoints"] == 4
    res = subprocess.run([str(bin_dir / "recorder"), "follow", "--arm", "sturm4", "--schema", str(tmp / "eng"),
                          "--trajectory", str(tmp_path / "missing.json"), "--observe", "synthetic",
                          "-o", str(tmp_path / "g.mcap")], capture_output=True, text=True)
    assert res.returncode == 1 and res.stderr.strip().count("\n") == 0 and "no such trajectory" in res.stderr
    assert not (tmp_path / "g.mcap").exists()


def test_a_schema_of_another_arm_is_refused(world) -> None:  # type: ignore[no-untyped-def]
    tmp, _, exact, traj = world
    other = load_arm("sturm2", fiducials=None, workdir=tmp)
    bad = Trajectory(traj.points, other.fiducials[-1].part)
    with pytest.raises(ConfigError, match="are not arm sturm2's joints"):
        follow(other, load_scenario("babble", other), exact, bad, FollowSettings(record=fast()), tmp / "y.mcap")
    assert not (tmp / "y.mcap").exists()
    with pytest.raises(ConfigError, match="--anchors 1"):
        make_trajectory(other, 5, seed=0, anchors=1)
