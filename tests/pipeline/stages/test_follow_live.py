"""`pipeline detect --follow` on a log the recorder is still writing, in two processes."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.errors import LogFormatError
from pipeline.io.follow import GrowingLog
from tests.helpers import record_log, run_main
from tests.pipeline.io import surgery as S

BIN = Path(sys.executable).parent


@pytest.mark.slow
def test_a_blocked_joint_is_reported_while_the_log_is_still_being_written(tmp_path: Path) -> None:
    log = tmp_path / "live.mcap"
    recorder = subprocess.Popen(
        [str(BIN / "recorder"), "record", "--arm", "sturm4", "--steps", "360", "--scenario", "blocked-joint",
         "--observe", "synthetic", "--noise-mm", "2", "--noise-deg", "0.5", "--motion", "teleport",
         "--chunk-steps", "5", "-o", str(log)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    follower = subprocess.Popen(
        [str(BIN / "pipeline"), "detect", str(log), "--follow", "--json", "--idle-timeout", "60", "--no-report",
         "-o", str(tmp_path / "run"), "--cache", str(tmp_path / "cache")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert follower.stdout is not None
        first = json.loads(follower.stdout.readline())
        recorder_running = recorder.poll() is None  # the event came while the recorder was still writing
        rest, err = follower.communicate(timeout=300)
        assert recorder.wait(timeout=300) == 0, recorder.stderr.read() if recorder.stderr else ""
    finally:
        recorder.kill()
        follower.kill()
    assert follower.returncode == 0, err
    assert recorder_running, "the first event was printed only after the recorder had finished"
    assert first["event"]["kind"] == "body-change" and 100 <= first["event"]["detected_step"] < 140
    assert first["step"] >= first["event"]["detected_step"]
    lines = [json.loads(line) for line in rest.splitlines() if line.strip()]
    assert "summary" in lines[-1]
    # the run directory is that of `detect` on the finished log: the same events as the live ones
    finished = run_main(["detect", str(log), "-o", str(tmp_path / "after"), "--cache", str(tmp_path / "c2"),
                         "--no-report", "--json"])
    assert finished.exit_code == 0, finished.stderr
    after = json.loads(finished.stdout)["events"]
    assert [e["detected_step"] for e in lines[-1]["summary"]["events"]] == [e["detected_step"] for e in after]
    live_first = {ev["event"]["index"]: ev["event"]["detected_step"] for ev in [first, *lines[:-1]]}
    assert sorted(live_first.values()) == [e["detected_step"] for e in after]


def test_following_a_finished_log_reads_it_whole(tmp_path: Path) -> None:
    log = tmp_path / "done.mcap"
    record_log(log, arm="sturm2", steps=20, seed=4, noise_mm=2.0, noise_deg=0.5, teleport=True)
    g = GrowingLog(log, idle_timeout_s=1.0)
    steps = sum(1 for m in g.messages() if m.topic == "/arm/joint_command")
    assert steps == 20 and g.finished and not g.idle
    assert "ground_truth.json" in g.header.attachments and g.header.metadata["recording"]["arm"] == "sturm2"


def test_a_log_cut_off_is_followed_up_to_its_last_chunk_then_idle(tmp_path: Path) -> None:
    log = tmp_path / "done.mcap"
    record_log(log, arm="sturm2", steps=20, seed=4, noise_mm=2.0, noise_deg=0.5, teleport=True)
    data = log.read_bytes()
    first = S.chunks(data)[0]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:first.offset + 9 + first.length + 5])  # the first chunk of ten steps, and a bit
    t0 = time.monotonic()
    g = GrowingLog(cut, idle_timeout_s=0.3)
    steps = sum(1 for m in g.messages() if m.topic == "/arm/joint_command")
    assert steps == 10 and g.idle and not g.finished and time.monotonic() - t0 < 5


def test_following_something_that_is_not_a_log_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        list(GrowingLog(bad, idle_timeout_s=0.2).messages())
    res = run_main(["detect", str(tmp_path / "never.mcap"), "--follow", "--idle-timeout", "0.2", "-o",
                    str(tmp_path / "r")])
    last = res.stderr.splitlines()[-1]
    assert res.exit_code == 1 and last.startswith("pipeline: error: ") and "no such file (waited 0.2 s" in last
    res = run_main(["detect", str(bad), str(bad), "--follow"])
    assert res.exit_code == 2 and "--follow watches one log" in res.stderr
