"""`pipeline detect` on a log whose arm never stops: its frames are replayed as the arm moves."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.helpers import run_main

SCENARIO = """description: the end-effector joint blocked while the arm passes targets 20-29
events:
  - {step: 20, fault: blocked, kind: block-joint, joint: end-effector}
  - {step: 30, repair: blocked}
"""


@pytest.mark.slow
def test_a_blocked_joint_in_a_continuous_log_is_found_on_its_joint(tmp_path: Path) -> None:
    scenario = tmp_path / "blocked.yaml"
    scenario.write_text(SCENARIO)
    log = tmp_path / "moving.mcap"
    # 120 s of motion at 10 frames a second (about 2.6 s a target on sturm2), a camera 40 ms late
    out = run_main(["record", "--arm", "sturm2", "--scenario", str(scenario), "--motion", "continuous",
                    "--duration-s", "120", "--fps", "10", "--rate-hz", "50", "--camera-latency-ms", "40", "--seed", "0",
                    "--observe", "synthetic", "--noise-mm", "5", "--noise-deg", "2", "-o", str(log)], program="recorder")
    assert out.exit_code == 0, out.output
    run = tmp_path / "run"
    out = run_main(["detect", str(log), "-o", str(run), "--theta", "auto", "--no-report", "--cache", str(tmp_path / "c")])
    assert out.exit_code == 0, out.output
    assert "continuous motion:" in out.stderr and "frames replayed" in out.stderr
    summary = json.loads((run / "summary.json").read_text())
    used = summary["provenance"]["params"]
    assert used["min_motion"] == 0.05 and used["frames"] > 3 * used["steps_replayed"] >= 300
    fault, repair = summary["ground_truth"]["matched"]
    assert fault["detected"] and fault["delay"] <= 30  # frames: 3 s of motion, about 8 replayed steps
    assert fault["localised"] == ["upper_arm -> lower_arm"]  # the edge the blocked elbow moves
    assert repair["detected"] and repair["recovery_time"] is not None
    assert summary["ground_truth"]["false_detections"] == 0
    # every frame replayed on request; a fraction out of range is a usage error
    out = run_main(["detect", str(log), "-o", str(tmp_path / "all"), "--theta", "auto", "--no-report", "--cache",
                    str(tmp_path / "c"), "--min-motion", "0"])
    assert out.exit_code == 0 and "continuous motion:" not in out.stderr
    assert json.loads((tmp_path / "all" / "summary.json").read_text())["steps"] == used["frames"]
    out = run_main(["detect", str(log), "-o", str(tmp_path / "bad"), "--min-motion", "2"])
    assert out.exit_code == 2 and "--min-motion" in out.output and not (tmp_path / "bad").exists()
