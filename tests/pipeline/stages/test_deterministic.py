"""Stage outputs are the same bytes on every run of the same input (DVC hashes them: a timing or any
other run-to-run difference would make every `dvc repro` rewrite dvc.lock)."""
from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from pipeline.cli.main import cli
from tests.conftest import FAST_NOISE, FAST_THETA, SharedLog


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_extract_fit_select_and_detect_write_the_same_bytes_twice(shared_log: SharedLog, tmp_path: Path) -> None:
    log = shared_log(arm="sturm2", steps=130, seed=5, **FAST_NOISE)
    d = tmp_path
    runs = []
    for _ in range(2):  # the same commands twice, into the same place (paths are part of the provenance)
        for args in (["extract", str(log), "-o", str(d / "ex"), "--force"],
                     ["fit", str(d / "ex"), "-o", str(d / "model"), "--force"], ["select", str(d / "model")],
                     ["detect", str(d / "ex"), "-o", str(d / "run"), "--no-report", "--force", *FAST_THETA]):
            res = CliRunner().invoke(cli, args)
            assert res.exit_code == 0, (args, res.output)
        runs.append(_files(d))
    assert runs[0].keys() == runs[1].keys() and "model/fit.json" in runs[0] and "run/summary.json" in runs[0]
    assert [name for name in runs[0] if runs[0][name] != runs[1][name]] == []
    assert b"fit_seconds\": null" in runs[0]["model/fit.json"]
