"""`pipeline extract` killed mid-run, also while it replaces an earlier run's outputs, leaves the old
set or the new set, never a mix; what a killed run left behind is removed by the next."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.io.extracted import read_extracted_tables
from tests.helpers import record_log, run_main
from tests.pipeline.io.fuzz import table_digest


def _set_digest(out: Path) -> tuple[str, str]:
    obs, actions, summary = read_extracted_tables(out)
    return summary.provenance.input, table_digest([obs, actions])


@pytest.mark.slow
def test_extract_killed_while_replacing_an_earlier_run_leaves_one_whole_set(small_log: Path, tmp_path: Path) -> None:
    other = tmp_path / "other.mcap"
    record_log(other, arm="sturm6", steps=40, seed=5, noise_mm=5.0, teleport=True)
    out = tmp_path / "out"
    sets = {}
    for log in (other, small_log):
        assert run_main(["extract", str(log), "-o", str(tmp_path / log.stem)]).exit_code == 0
        sets[str(log)] = _set_digest(tmp_path / log.stem)[1]
    assert run_main(["extract", str(small_log), "-o", str(out)]).exit_code == 0  # the old set
    seen = set()
    for attempt, delay in enumerate((0.0, 0.0, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1)):
        source = other if attempt % 2 == 0 else small_log
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli.main", "extract", str(source), "-o", str(out),
                                 "--force"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 60
        while proc.poll() is None and time.time() < deadline:  # until it starts writing its new set
            if any(p.name.startswith(".out.") for p in tmp_path.iterdir()):
                break
            time.sleep(0.0005)
        time.sleep(delay)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        source_now, digest = _set_digest(out)  # readable, and its tables belong to its summary
        assert sets[source_now] == digest, f"attempt {attempt}: a mixed set"
        seen.add(proc.returncode == -signal.SIGKILL)
    assert True in seen  # at least one run was killed while it wrote
    assert run_main(["extract", str(small_log), "-o", str(out), "--force"]).exit_code == 0
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".out.")] == []  # leftovers removed
    assert _set_digest(out) == (str(small_log), sets[str(small_log)])


def test_a_run_killed_between_two_renames_is_repaired_by_the_next(tmp_path: Path) -> None:
    """Where the system cannot exchange two directories in one step, the old set is moved aside and
    the new one renamed into place: a kill between the two leaves no directory, and the next run puts
    the old set back before it starts."""
    from pipeline.io.files import replaced_directory

    target = tmp_path / "set"
    target.mkdir()
    (target / "a").write_text("old")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    aside = tmp_path / f".set.old-{int(dead.stdout)}"  # as a killed run left it
    os.replace(target, aside)
    stale = tmp_path / f".set.{int(dead.stdout)}.abcd.tmp"
    stale.mkdir()
    (stale / "a").write_text("half")
    try:
        with replaced_directory(target):
            assert (target / "a").read_text() == "old" and not aside.exists() and not stale.exists()
            raise KeyboardInterrupt  # this run fails too: the old set stays
    except KeyboardInterrupt:
        pass
    assert (target / "a").read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["set"]
