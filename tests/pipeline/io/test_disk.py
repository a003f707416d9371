"""A full disk and unwritable places: one line and exit code 1 from every stage that writes, and no
partial output left behind. A full disk is a real one where the tests may mount a tiny tmpfs (as
root); elsewhere the kernel's file-size limit (RLIMIT_FSIZE: EFBIG) stands in for it."""
from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers import record_log, run_main


def _mount(target: Path, options: str) -> bool:
    target.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(target)],
                          capture_output=True).returncode == 0


def _umount(target: Path) -> None:
    subprocess.run(["umount", str(target)], capture_output=True)


@pytest.fixture
def full_disk(tmp_path: Path) -> Iterator[tuple[Path, int | None]]:
    """A directory on a 16 kB file system (and None), or a plain directory and the file-size limit
    (bytes) that the command must run under."""
    d = tmp_path / "full"
    if _mount(d, "size=16k"):
        try:
            yield d, None
        finally:
            _umount(d)
    else:
        yield d, 16 * 1024


def _limited(limit: int) -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


def _run(args: list[str], limit: int | None, program: str = "pipeline") -> subprocess.CompletedProcess[str]:
    module = "pipeline.cli.main" if program == "pipeline" else "recorder.cli"
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True,
                          preexec_fn=(lambda: _limited(limit)) if limit else None)


@pytest.fixture(scope="module")
def learned(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("disk")
    log = root / "log.mcap"
    record_log(log, arm="sturm2", steps=40, seed=2, noise_mm=5.0, noise_deg=2.0, teleport=True)
    ex, models, runs = root / "ex", root / "models", root / "run"
    for args in (["extract", str(log), "-o", str(ex)], ["fit", str(ex), "-o", str(models)], ["select", str(models)],
                 ["detect", str(ex), "--initial", str(models), "-o", str(runs), "--no-report"]):
        assert run_main(args).exit_code == 0
    return {"log": log, "extracted": ex, "models": models, "run": runs}


@pytest.mark.slow
def test_a_full_disk_is_one_line_and_leaves_nothing_half_written(learned: dict[str, Path],
                                                                  full_disk: tuple[Path, int | None]) -> None:
    """Was: OSError tracebacks from extract, fit, report and record on a full disk."""
    where, limit = full_disk
    for name, args, program in (
            ("ex", ["extract", str(learned["log"]), "-o", str(where / "ex")], "pipeline"),
            ("m", ["fit", str(learned["extracted"]), "-o", str(where / "m")], "pipeline"),
            ("report.html", ["report", str(learned["run"]), "-o", str(where / "report.html")], "pipeline"),
            ("r", ["detect", str(learned["extracted"]), "--initial", str(learned["models"]), "-o", str(where / "r"),
                   "--no-report"], "pipeline"),
            ("log.mcap", ["record", "--arm", "sturm2", "--steps", "30", "--observe", "synthetic", "--noise", "paper",
                          "--motion", "teleport", "-o", str(where / "log.mcap")], "recorder")):
        res = _run(args, limit, program)
        assert res.returncode == 1, (args, res.stderr)
        errors = [line for line in res.stderr.splitlines() if "error" in line.lower()]  # (the recorder's bar label)
        assert len(errors) == 1 and errors[0].startswith(f"{program}: error: ") and "Traceback" not in res.stderr, \
            res.stderr
        assert ("No space left on device" in res.stderr or "File too large" in res.stderr), res.stderr
        left = [p for p in where.rglob("*") if p.is_file() and p.stat().st_size > 0]
        if name in ("ex", "report.html", "log.mcap"):  # written as one set or one file: nothing half-written
            assert not (where / name).exists() and not left, left
        for p in list(where.iterdir()):
            subprocess.run(["rm", "-rf", str(p)])


def test_unwritable_output_places_are_one_line(learned: dict[str, Path], tmp_path: Path) -> None:
    """Was: detect into an unwritable output directory gave PermissionError."""
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    ro = tmp_path / "ro"
    mounted = _mount(ro, "size=64k,ro")
    targets = [blocker / "out", Path("/proc/self/nope/out")] + ([ro / "out"] if mounted else [])
    if not mounted and os.geteuid() != 0:
        ro.chmod(0o500)
        targets.append(ro / "out")
    try:
        for target in targets:
            for args in (["detect", str(learned["extracted"]), "--initial", str(learned["models"]), "-o",
                          str(target)],
                         ["extract", str(learned["log"]), "-o", str(target)],
                         ["fit", str(learned["extracted"]), "-o", str(target)],
                         ["report", str(learned["run"]), "-o", str(target / "report.html")]):
                res = run_main(args)
                assert res.exit_code == 1, (args, res.stderr)
                assert res.stderr.startswith("pipeline: error: ") and res.stderr.count("\n") == 1, res.stderr
                assert str(target) in res.stderr or str(target.parent) in res.stderr, res.stderr
    finally:
        if mounted:
            _umount(ro)


def test_unreadable_inputs_are_one_line(learned: dict[str, Path], tmp_path: Path) -> None:
    for args in (["inspect", str(tmp_path)], ["extract", str(tmp_path / "none.mcap")],
                 ["fit", str(learned["log"]), "-o", str(tmp_path / "m")],
                 ["select", str(learned["log"])], ["report", str(tmp_path / "nothing")]):
        res = run_main(args)
        assert res.exit_code == 1 and res.stderr.count("\n") == 1 and "Traceback" not in res.stderr, (args, res.stderr)
