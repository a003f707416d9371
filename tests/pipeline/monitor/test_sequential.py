"""The sequential test: its false-alarm bound, its delay, its acceptance of a replacement, and its
parameters' errors (one line, exit 2 on the command line)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.monitor import MonitorParams
from pipeline.monitor.sequential import CusumDesign
from tests.helpers import run_main


def _run_lengths(design: CusumDesign, q: np.ndarray) -> list[int]:
    """Steps between alarms of a CUSUM restarted after each alarm, over residuals `q`."""
    s, since, out = 0.0, 0, []
    for value in q:
        s = design.step(s, float(value))
        since += 1
        if s >= design.threshold:
            out.append(since)
            s, since = 0.0, 0
    return out


def test_the_threshold_keeps_false_alarms_rarer_than_asked() -> None:
    # chi-square(3) residuals are what an edge whose noise model is right produces without a change;
    # Lorden's bound says one statistic alarms at most once per 2 N steps (two share the rate N). The
    # bound is conservative: at N = 10 the statistic alarms about once per 6,000 steps
    design = CusumDesign(false_alarm_steps=10.0, shift=2.0, min_alarm_steps=3)
    assert design.threshold == pytest.approx(math.log(20.0))
    q = np.random.default_rng(3).chisquare(3, 40_000)
    runs = _run_lengths(design, q)
    assert len(runs) >= 2, "a threshold this low must alarm at times over 40,000 steps"
    assert len(q) / len(runs) >= 2 * 10.0


def test_a_scale_change_is_found_within_a_few_steps_and_one_outlier_never_alarms() -> None:
    design = CusumDesign(false_alarm_steps=1e5, shift=2.0, min_alarm_steps=3)
    rng = np.random.default_rng(4)
    assert _run_lengths(design, 25.0 * rng.chisquare(3, 50))[0] <= 4  # residuals five times the noise
    assert _run_lengths(design, 9.0 * rng.chisquare(3, 50))[0] <= 8  # three times
    wild = np.concatenate([rng.chisquare(3, 20), [1e6], rng.chisquare(3, 20)])  # a flipped pose
    assert _run_lengths(design, wild) == []
    assert design.increment(1e6) == pytest.approx(design.threshold / 3)


def test_a_replacement_is_accepted_on_residuals_of_the_noise_only() -> None:
    design = CusumDesign(false_alarm_steps=1e5, shift=2.0, min_alarm_steps=3)
    rng = np.random.default_rng(5)
    assert design.consistent(list(rng.chisquare(3, 5)))
    assert not design.consistent(list(16.0 * rng.chisquare(3, 5)))  # four times the noise
    assert not design.consistent([])


@pytest.mark.parametrize(("field", "value", "message"), [
    ("false_alarm_steps", 5.0, r"false_alarm_steps \(mean steps between false alarms per edge\) must be between 10"),
    ("false_alarm_steps", 1e13, "must be between 10 and 1e\\+12"),
    ("noise_t_mm", 0.0, "noise_t_mm must be a positive noise"),
    ("noise_r_deg", -1.0, "noise_r_deg must be a positive noise"),
    ("cusum_shift", 1.0, "cusum_shift must be above 1"),
    ("test", "glr", "test must be cusum or window"),
])
def test_bad_parameters_are_named(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        MonitorParams(**{field: value})  # type: ignore[arg-type]


@pytest.mark.parametrize(("args", "message"), [
    (["--false-alarm-steps", "1"], "--false-alarm-steps"),
    (["--noise-t-mm", "0"], "--noise-t-mm"),
    (["--test", "glr"], "--test"),
])
def test_bad_options_are_one_line_and_exit_2(tmp_path: Path, args: list[str], message: str) -> None:
    r = run_main(["detect", str(tmp_path / "nowhere.mcap"), "-o", str(tmp_path / "out"), *args])
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("block", "message"), [
    ("false_alarm_steps: 1", "false_alarm_steps"),
    ("noise_r_deg: 0", "noise_r_deg"),
])
def test_bad_params_file_values_are_one_line_naming_the_file(tmp_path: Path, block: str, message: str) -> None:
    # a parameter file is input: exit 1 with the file and key named, as for every stage's block
    params = tmp_path / "params.yaml"
    params.write_text(f"detect:\n  {block}\n")
    r = run_main(["detect", str(tmp_path / "nowhere.mcap"), "-o", str(tmp_path / "out"), "--params", str(params)])
    assert r.exit_code == 1, r.output
    assert f"{params}: detect.{message}" in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1, r.output
