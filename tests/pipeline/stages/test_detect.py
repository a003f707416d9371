from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from pipeline.cli.main import cli
from pipeline.io.contracts import TIMELINE
from tests.conftest import FAST_NOISE, SharedLog
from tests.helpers import record_log

ARGS = ["--theta-t", "0.075", "--theta-r-deg", "18"]


@pytest.fixture(scope="module")
def blocked_log(sturm4_blocked_log: Path) -> Path:
    return sturm4_blocked_log


@pytest.mark.slow
def test_detect_cli_writes_events_timeline_and_matches_ground_truth(blocked_log: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "report"
    res = runner.invoke(cli, ["detect", str(blocked_log), "-o", str(out), "--cache", str(tmp_path / "cache"),
                              "--json", *ARGS])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    events = json.loads((out / "events.json").read_text())["events"]
    assert events and isinstance(events[0]["detected_step"], int)
    first = summary["ground_truth"]["matched"][0]
    assert first["step"] == 100 and first["detected"] and 0 <= first["delay"] <= 15 + 10
    assert first["recovery_time"] is not None and first["recovery_time"] > 0
    assert summary["ground_truth"]["false_detections"] == 0
    timeline = pq.read_table(out / "timeline.parquet")
    assert timeline.schema.equals(TIMELINE) and timeline.num_rows == 230
    assert not all(timeline.column("tree_valid").to_pylist()[100:140])  # the fault shows in the timeline
    assert summary["inputs"]["extraction_reused"] is False
    # a second run reuses the extraction (keyed on the log's content) and exits 1 when asked to
    res = runner.invoke(cli, ["detect", str(blocked_log), "-o", str(out), "--cache", str(tmp_path / "cache"),
                              "--fail-on-detection", "--json", *ARGS])
    assert res.exit_code == 1 and json.loads(res.stdout)["inputs"]["extraction_reused"] is True


@pytest.mark.slow
def test_fault_free_log_exits_zero_even_with_fail_on_detection(shared_log: SharedLog, tmp_path: Path) -> None:
    log = shared_log(arm="sturm4", steps=160, seed=2, **FAST_NOISE)
    res = CliRunner().invoke(cli, ["detect", str(log), "-o", str(tmp_path / "r"), "--cache", str(tmp_path / "c"),
                                   "--fail-on-detection", *ARGS])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "r" / "events.json").read_text())["events"] == []


def test_log_too_short_for_the_windows(tmp_path: Path) -> None:
    log = tmp_path / "short.mcap"
    record_log(log, arm="sturm2", steps=30, seed=2, teleport=True)
    res = CliRunner().invoke(cli, ["detect", str(log), "-o", str(tmp_path / "r"), "--cache", str(tmp_path / "c")],
                             standalone_mode=False)
    assert "30 steps are too short for the windows; need at least 120" in str(res.exception)


def test_trim_must_be_a_fraction() -> None:
    from pipeline.errors import ConfigError
    from pipeline.monitor import MonitorParams

    with pytest.raises(ConfigError, match=r"trim must be a fraction in \[0, 0.5\)"):
        MonitorParams(trim=0.7)
    assert MonitorParams(trim=0.2).trim == 0.2


@pytest.mark.slow
def test_state_carries_the_models_to_the_next_log(blocked_log: Path, shared_log: SharedLog, tmp_path: Path) -> None:
    runner = CliRunner()
    state = tmp_path / "robot"
    first = runner.invoke(cli, ["detect", str(blocked_log), "-o", str(tmp_path / "a"), "--cache", str(tmp_path / "c"),
                                "--state", str(state), "--json", *ARGS])
    assert first.exit_code == 0, first.output
    assert json.loads(first.stdout)["start"] == "scratch" and (state / "monitor.json").is_file()
    second_log = shared_log(arm="sturm4", steps=40, seed=9, name="next.mcap", **FAST_NOISE)
    second = runner.invoke(cli, ["detect", str(second_log), "-o", str(tmp_path / "b"), "--cache", str(tmp_path / "c"),
                                 "--state", str(state), "--json", *ARGS])
    assert second.exit_code == 0, second.output
    summary = json.loads(second.stdout)
    # no relearning: the 40-step log is too short to learn from scratch, yet the saved models run it
    assert summary["start"] == "state" and summary["valid_tree_fraction"] > 0.8


@pytest.mark.slow
def test_several_logs_in_parallel(blocked_log: Path, shared_log: SharedLog, tmp_path: Path) -> None:
    other = shared_log(arm="sturm4", steps=130, seed=3, **FAST_NOISE)
    res = CliRunner().invoke(cli, ["detect", str(blocked_log), str(other), "-o", str(tmp_path / "r"), "--cache",
                                   str(tmp_path / "c"), "--jobs", "2", "--json", *ARGS])
    assert res.exit_code == 0, res.output
    summaries = json.loads(res.stdout)
    assert [s["steps"] for s in summaries] == [230, 130]
    assert (tmp_path / "r" / "blocked" / "events.json").is_file() and (tmp_path / "r" / "babble" / "events.json").is_file()
    assert "valid tree" in res.stderr  # the summary table over all logs


@pytest.mark.slow
def test_progress_bar_on_a_terminal(blocked_log: Path, tmp_path: Path) -> None:
    """On a TTY, detect shows the steps replayed and the events so far (run under a real pseudo-terminal)."""
    import os
    import pty
    import subprocess
    import sys

    primary, secondary = pty.openpty()
    cmd = [str(Path(sys.executable).parent / "pipeline"), "detect", str(blocked_log), "-o", str(tmp_path / "r"),
           "--cache", str(tmp_path / "c"), "--no-report", *ARGS]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=secondary)
    os.close(secondary)
    chunks = []
    while True:
        try:
            data = os.read(primary, 65536)
        except OSError:  # the terminal closed: the command exited
            break
        if not data:
            break
        chunks.append(data)
    assert proc.wait(timeout=300) == 0
    os.close(primary)
    screen = b"".join(chunks).decode(errors="replace")
    assert "replaying blocked.mcap" in screen and "100%" in screen
    assert "0 event(s)" in screen and "1 event(s)" in screen  # the count goes up when the block is detected


@pytest.mark.slow
def test_learning_waits_while_no_part_is_seen_often_enough(tmp_path: Path) -> None:
    """Three parts in four unseen and ten learning steps: the monitor keeps buffering until parts
    are seen often enough (it once crashed in the candidate fit with no pair to fit) and the verdict
    says the run is unreliable."""
    log = tmp_path / "sparse.mcap"
    record_log(log, arm="sturm4", steps=160, seed=1, noise_mm=10.0, noise_deg=3.0, dropout=0.75, teleport=True)
    out = CliRunner().invoke(cli, ["detect", str(log), "-o", str(tmp_path / "run"), "--theta", "auto",
                                   "--learn-steps", "10"])
    assert out.exit_code == 0, out.output
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["learned_on_steps"][1] > 10 and summary["verdict"]["reliable"] is False


def test_a_log_is_extracted_into_the_user_cache_wherever_detect_runs(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    log = tmp_path / "short.mcap"
    record_log(log, arm="sturm2", steps=30, seed=2, teleport=True)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache-home"))
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(cli, ["detect", str(log), "-o", str(tmp_path / "r")], standalone_mode=False)
    assert "too short for the windows" in str(res.exception)  # after the extraction
    assert [p.name.split("-")[0] for p in (tmp_path / "cache-home" / "bodyschema" / "extracted").iterdir()] == ["short"]
    assert not (tmp_path / "datasets").exists()
