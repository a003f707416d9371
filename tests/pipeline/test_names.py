"""One name per concept: a params key is its option's name; the old names work for one release with
a deprecation warning, and an old name with its new one is refused."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.errors import ConfigError
from pipeline.io.params import stage_params
from pipeline.learn.candidates import FitParams
from pipeline.monitor import MonitorParams
from tests.helpers import run_main


@pytest.fixture(scope="module")
def extraction(shared_log, tmp_path_factory: pytest.TempPathFactory) -> Path:  # type: ignore[no-untyped-def]
    log = shared_log(arm="sturm2", steps=40, seed=3, teleport=True, noise_mm=2.0, noise_deg=0.5, name="s2.mcap")
    out = tmp_path_factory.mktemp("names") / "ex"
    assert run_main(["extract", str(log), "-o", str(out)]).exit_code == 0
    return out


def _fit(extraction: Path, out: Path, *args: str):  # type: ignore[no-untyped-def]
    res = run_main(["fit", str(extraction), "-o", str(out), *args])
    fit = json.loads((out / "fit.json").read_text()) if res.exit_code == 0 else None
    return res, fit


def test_fit_learn_steps_and_its_old_name(extraction: Path, tmp_path: Path) -> None:
    res, fit = _fit(extraction, tmp_path / "a", "--learn-steps", "30", "--theta", "auto")
    assert res.exit_code == 0, res.output
    assert "deprecated" not in res.stderr
    assert fit["provenance"]["params"]["learn_steps"] == 30
    res, old = _fit(extraction, tmp_path / "b", "--first", "30", "--theta", "auto")
    assert res.exit_code == 0, res.output
    assert "pipeline: warning: --first is deprecated and will be removed in the next release: use --learn-steps" \
        in res.stderr
    assert old["provenance"]["params"]["learn_steps"] == 30 and old["n_candidates"] == fit["n_candidates"]
    res = run_main(["fit", str(extraction), "-o", str(tmp_path / "c"), "--first", "30", "--learn-steps", "30"])
    assert res.exit_code == 2 and "--first is the old name of --learn-steps" in res.output


def test_params_keys_are_the_option_names_and_the_old_keys_still_read(extraction: Path, tmp_path: Path) -> None:
    new = tmp_path / "new.yaml"
    new.write_text("fit:\n  learn_steps: 30\n  theta: params\n  theta_t: 0.05\n  theta_r_deg: 5\n")
    res, fit = _fit(extraction, tmp_path / "a", "--params", str(new))
    assert res.exit_code == 0, res.output
    assert "deprecated" not in res.stderr and fit["theta_source"] == "params"
    assert fit["provenance"]["params"]["learn_steps"] == 30
    old = tmp_path / "old.yaml"
    old.write_text("fit:\n  first_steps: 30\n  theta_auto: false\n  theta_t: 0.05\n  theta_r_deg: 5\n")
    res, fit_old = _fit(extraction, tmp_path / "b", "--params", str(old))
    assert res.exit_code == 0, res.output
    assert f"{old}: fit.first_steps is deprecated and will be refused in the next release: write fit.learn_steps" \
        in res.stderr
    assert f"{old}: fit.theta_auto is deprecated" in res.stderr and "write fit.theta (auto or params)" in res.stderr
    assert fit_old["theta_source"] == "params" and fit_old["provenance"]["params"]["learn_steps"] == 30
    both = tmp_path / "both.yaml"
    both.write_text("fit:\n  first_steps: 30\n  learn_steps: 30\n")
    res, _ = _fit(extraction, tmp_path / "c", "--params", str(both))
    assert res.exit_code == 1 and "fit.first_steps is the old name of fit.learn_steps" in res.stderr


def test_select_end_effector_and_its_old_name(extraction: Path, tmp_path: Path) -> None:
    res, _ = _fit(extraction, tmp_path / "m", "--theta", "auto")
    assert res.exit_code == 0, res.output
    res = run_main(["select", str(tmp_path / "m"), "--end-effector", "upper_arm", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["end_effector"] == "upper_arm" and "deprecated" not in res.stderr
    res = run_main(["select", str(tmp_path / "m"), "--part", "upper_arm", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["end_effector"] == "upper_arm"
    assert "--part is deprecated and will be removed in the next release: use --end-effector" in res.stderr


def test_library_params_read_the_same_keys(tmp_path: Path) -> None:
    p = tmp_path / "params.yaml"
    p.write_text("fit:\n  learn_steps: 50\n  theta: params\ndetect:\n  theta: auto\n  learn_steps: 60\n")
    fit = stage_params(FitParams, "fit", p)
    assert fit.learn_steps == 50 and fit.theta_auto is False
    monitor = stage_params(MonitorParams, "detect", p)
    assert monitor.theta_auto is True and monitor.learn_steps == 60
    p.write_text("fit:\n  first_steps: 50\n  theta_auto: true\n")
    with pytest.warns(DeprecationWarning) as caught:
        fit = stage_params(FitParams, "fit", p)
    said = " ".join(str(w.message) for w in caught)
    assert "fit.first_steps is deprecated: write fit.learn_steps" in said and "fit.theta_auto is deprecated" in said
    assert fit.learn_steps == 50 and fit.theta_auto is True
    p.write_text("fit:\n  theta: sometimes\n")
    with pytest.raises(ConfigError, match="fit.theta: expected auto or params"):
        stage_params(FitParams, "fit", p)


def test_calibrate_and_detect_take_learn_steps_too() -> None:
    from click.testing import CliRunner

    from pipeline.cli.main import cli

    for command in ("fit", "detect", "calibrate"):
        res = CliRunner().invoke(cli, [command, "--help"])
        assert res.exit_code == 0 and "--learn-steps" in res.output, command
        assert "--first " not in res.output  # the old name is hidden
