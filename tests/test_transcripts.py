"""Every command transcript of README.md and docs/tutorial.md is the output of a real run
(`docs/make_transcripts.py --check`), and the run's detections are explained."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.stages.report import load_run
from tests.pipeline.report.test_detection_evidence import _check_run

ROOT = Path(__file__).resolve().parents[1]


def _make_transcripts():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location("make_transcripts", ROOT / "docs" / "make_transcripts.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("make_transcripts", module)  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_omissions_are_marked_and_shown_lines_keep_their_place() -> None:
    mt = _make_transcripts()
    actual = ["wrote a: 400 steps, 1.5 s simulated; base 100%, column 98%", "note: one", "  truth: at step 7",
              "  truth: at step 9", "  wrote run"]
    # a page that shows all of it gets all of it
    assert mt.regenerate(["old"], actual) == actual
    shown = ["wrote a: 400 steps, 2.0 s simulated; base 100%, ...", "  truth: at step 3", "  ...", "  wrote run"]
    assert mt.regenerate(shown, actual) == [
        "wrote a: 400 steps, 1.5 s simulated; base 100%, ...", "  ...", "  truth: at step 7", "  ...", "  wrote run"]
    # run-to-run figures are not compared
    assert mt.masked("fitted in 1.01 s at 212 steps/s (685 kB)") == mt.masked("fitted in 5.10 s at 45 steps/s (767 kB)")
    with pytest.raises(mt.TranscriptError, match="not in the output"):
        mt.regenerate(["gone entirely", "..."], actual)


@pytest.mark.slow
@pytest.mark.sim
def test_every_transcript_is_a_real_run_and_its_detections_are_explained(tmp_path: Path) -> None:
    diffs = _make_transcripts().run(tmp_path, check=True)
    assert not diffs, "\n".join(diffs)
    # the tutorial's detect (the default sequential test) on the rendered blocked-joint log
    run = tmp_path / "example" / "run"
    _check_run(run)
    assert np.isfinite(load_run(run).timeline["end_effector_error_t"]).any()
