from __future__ import annotations

import json
import os
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from pipeline.cli.main import cli
from pipeline.io.contracts import FLEET
from pipeline.stages.engine import Engine, parse_scheduler
from tests.conftest import FAST_NOISE, SharedLog

#: the whole module is slow (real logs recorded and replayed, clusters started): make test runs it, test-quick not
pytestmark = pytest.mark.slow

ARGS = ["--theta-t", "0.075", "--theta-r-deg", "18", "--no-report"]


@pytest.fixture(scope="module")
def fleet_logs(sturm4_blocked_log: Path, shared_log: SharedLog, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Four fast-mode logs: a blocked joint, two fault-free ones and a corrupt one (100 bytes)."""
    d = tmp_path_factory.mktemp("fleet")
    logs = [d / "blocked.mcap", d / "babble-a.mcap", d / "babble-b.mcap"]
    os.link(sturm4_blocked_log, logs[0])  # the shared logs under this test's names
    for seed, log in enumerate(logs[1:], start=2):
        os.link(shared_log(arm="sturm4", steps=130, seed=seed, **FAST_NOISE), log)
    corrupt = d / "corrupt.mcap"
    corrupt.write_bytes(logs[1].read_bytes()[:100])
    return [logs[0], logs[1], corrupt, logs[2]]


def events_of(run: Path) -> list[dict]:
    return json.loads((run / "events.json").read_text())["events"]


@pytest.mark.slow
def test_local_cluster_gives_the_sequential_events_and_a_fleet_row_per_log(fleet_logs: list[Path],
                                                                           tmp_path: Path) -> None:
    runner = CliRunner()
    sequential = {}
    for log in fleet_logs:
        if log.name == "corrupt.mcap":
            continue
        out = tmp_path / "seq" / log.stem
        res = runner.invoke(cli, ["detect", str(log), "-o", str(out), "--cache", str(tmp_path / "c1"), *ARGS])
        assert res.exit_code == 0, res.output
        sequential[log.stem] = events_of(out)
    assert sequential["blocked"], "the blocked joint must be detected for the comparison to mean anything"

    out = tmp_path / "fleet"
    res = runner.invoke(cli, ["detect", *map(str, fleet_logs), "-o", str(out), "--cache", str(tmp_path / "c2"),
                              "--scheduler", "local:2", *ARGS])
    # one bad log does not stop the others, and makes the exit code 1
    assert res.exit_code == 1, res.output
    for name, events in sequential.items():
        assert events_of(out / name) == events
    table = pq.read_table(out / "fleet.parquet")
    assert table.schema.equals(FLEET)
    rows = {Path(r["input"]).stem: r for r in table.to_pylist()}
    assert [Path(r["input"]).name for r in table.to_pylist()] == [p.name for p in fleet_logs]
    bad = rows["corrupt"]
    assert bad["status"] == "failed" and "corrupt.mcap" in bad["error"] and bad["steps"] is None
    assert not (out / "corrupt" / "events.json").exists()
    good = rows["blocked"]
    assert good["status"] == "ok" and good["error"] is None and good["arm"] == "sturm4" and good["steps"] == 230
    assert good["detections"] == len(sequential["blocked"]) and good["delays"] and good["delays"][0] >= 0
    assert good["detected_steps"] == [e["detected_step"] for e in sequential["blocked"]]
    assert rows["babble-a"]["detections"] == 0 and rows["babble-b"]["detections"] == 0
    assert all(r["peak_rss_mb"] > 0 for r in rows.values())
    # the tasks ran on the cluster's workers, not here
    assert all(r["worker"].startswith("tcp://127.0.0.1:") for r in rows.values())
    assert "failed: " in res.stderr and "peak memory per worker" in res.stderr


def test_jobs_with_a_bad_log_writes_the_fleet_table_too(fleet_logs: list[Path], tmp_path: Path) -> None:
    logs = [fleet_logs[2], fleet_logs[1]]  # corrupt, then a good one
    res = CliRunner().invoke(cli, ["detect", *map(str, logs), "-o", str(tmp_path / "r"), "--cache",
                                   str(tmp_path / "c"), "--jobs", "1", "--json", *ARGS])
    assert res.exit_code == 1, res.output
    rows = pq.read_table(tmp_path / "r" / "fleet.parquet").to_pylist()
    assert [r["status"] for r in rows] == ["failed", "ok"]
    assert json.loads(res.stdout)[0] == {"input": str(logs[0]), "status": "failed", "error": rows[0]["error"]}


def test_jobs_and_scheduler_together_are_a_usage_error(fleet_logs: list[Path], tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["detect", str(fleet_logs[0]), "--jobs", "2", "--scheduler", "local:2"])
    assert res.exit_code == 2 and "give one of them" in res.output


@pytest.mark.parametrize("value", ["local:0", "local:x", "nowhere", "tcp://host"])
def test_a_malformed_scheduler_is_a_usage_error(value: str, fleet_logs: list[Path]) -> None:
    res = CliRunner().invoke(cli, ["detect", str(fleet_logs[0]), "--scheduler", value])
    assert res.exit_code == 2 and "--scheduler" in res.output


def test_scheduler_addresses() -> None:
    assert parse_scheduler("local:3") == Engine("dask", local_workers=3)
    assert parse_scheduler("10.0.0.5:8786").address == "tcp://10.0.0.5:8786"
    assert parse_scheduler("tls://sched:8786").address == "tls://sched:8786"
    assert Engine.from_options(jobs=1) == Engine() and Engine.from_options(jobs=3).kind == "joblib"


def test_an_unreachable_scheduler_is_one_line(fleet_logs: list[Path], tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["detect", str(fleet_logs[1]), "-o", str(tmp_path / "r"), "--scheduler",
                                   "tcp://127.0.0.1:9", *ARGS], standalone_mode=False)
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in str(res.exception)


def test_relative_paths_reach_workers_started_in_another_directory(fleet_logs: list[Path], tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    from distributed import LocalCluster

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # the workers start here ...
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=40) as cluster:
        monkeypatch.chdir(fleet_logs[1].parent)  # ... and the paths are given relative to here
        res = CliRunner().invoke(cli, ["detect", fleet_logs[1].name, fleet_logs[3].name, "-o", "runs",
                                       "--cache", "cache", "--scheduler", cluster.scheduler_address, *ARGS])
    assert res.exit_code == 0, res.output
    assert (fleet_logs[1].parent / "runs" / "babble-a" / "events.json").is_file()
    assert not (elsewhere / "runs").exists()
