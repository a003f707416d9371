"""What the report's tests share: the options and noise of their runs, and running detect."""
from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner

from pipeline.cli.main import cli

ARGS = ["--theta-t", "0.075", "--theta-r-deg", "18"]
NOISE = {"noise_mm": 10.0, "noise_deg": 3.0, "dropout": 0.1, "teleport": True}


def detect(log: Path, out: Path, *extra: str, args: tuple[str, ...] = tuple(ARGS)) -> Path:
    """`pipeline detect LOG -o OUT` (which writes report.html too), asserting that it succeeded."""
    res = CliRunner().invoke(cli, ["detect", str(log), "-o", str(out), "--cache", str(out.parent / "cache"),
                                   *args, *extra])
    assert res.exit_code == 0, res.output
    return out
