"""The stages chained by their files: each log's frames go through perception once (in extract),
and the later stages read files (the report decodes a few frames to draw on, detecting nothing)."""
from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.learn.candidates import FitParams
from pipeline.monitor import MonitorParams
from pipeline.perception import images, markers
from pipeline.stages.detect import run_detect
from pipeline.stages.extract import run_extract
from pipeline.stages.fit import run_fit
from pipeline.stages.metrics import run_metrics
from pipeline.stages.report import write_report
from pipeline.stages.select import run_select
from recorder.babble import ObserveMode
from tests.helpers import record_log


@pytest.mark.sim
def test_each_frame_is_detected_once_along_the_chain(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    log = tmp_path / "log.mcap"
    steps = 60
    record_log(log, arm="sturm2", steps=steps, seed=3, observe=ObserveMode.CAMERA, teleport=True)
    calls = {"detect": 0, "decode_for_drawing": 0}
    detect_frame = markers.ImageDetector.detect_frame
    bgr_from_message = images.bgr_from_message

    def counting_detect(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        calls["detect"] += 1
        return detect_frame(self, *args, **kwargs)

    def counting_decode(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["decode_for_drawing"] += 1
        return bgr_from_message(*args, **kwargs)

    monkeypatch.setattr(markers.ImageDetector, "detect_frame", counting_detect)
    monkeypatch.setattr("pipeline.stages.report.bgr_from_message", counting_decode)
    ex = tmp_path / "extracted"
    run_extract(log, ex)
    assert calls["detect"] == steps
    run_fit(ex, tmp_path / "models", FitParams(theta_auto=True))
    run_select(tmp_path / "models")
    run_detect(ex, tmp_path / "run", MonitorParams(theta_auto=True, learn_steps=30), cache_root=tmp_path / "cache")
    run_metrics(tmp_path / "run", log=log, model_dir=tmp_path / "models", extract_dir=ex)
    write_report(tmp_path / "run", tmp_path / "run" / "report.html")
    assert calls["detect"] == steps  # nothing after extract ran perception again
    assert 0 < calls["decode_for_drawing"] <= 4  # the report's few annotated frames
    html = (tmp_path / "run" / "report.html").read_text()
    assert "Camera frames with what perception found" in html
