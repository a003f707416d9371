from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from html import escape
from importlib import resources
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from pipeline.cli.main import cli, main
from tests.conftest import SharedLog
from tests.helpers import record_log
from tests.pipeline.report.runs import ARGS, NOISE, detect

BENCHMARKS = Path(__file__).parents[2] / "data" / "benchmarks"
HOSTILE_PART = "<script>alert(1)</script>"
HOSTILE_ARM = "<img src=x onerror=alert(1)>"
CHROMIUM = Path("/usr/bin/chromium")


@pytest.mark.slow
def test_detect_writes_a_report_with_every_section(blocked_run: Path) -> None:
    html = (blocked_run / "report.html").read_text()
    events = json.loads((blocked_run / "events.json").read_text())["events"]
    truth = json.loads((blocked_run / "summary.json").read_text())["ground_truth"]["matched"]
    assert events and truth[0]["detected"]
    for anchor in ("log", "schema", "local-models", "timeline", "benchmarks", "provenance"):
        assert f'<section id="{anchor}">' in html
    # the verdict at the top summarises every event: detected step, edge, replacement, recovery, truth, delay
    top = html[:html.index('<section id="log">')]
    assert f"{len(events)} change(s) detected" in top
    first = events[0]
    cells = re.findall(r"<td>(.*?)</td>", top)
    assert str(first["detected_step"]) in cells and str(first["recovered_step"]) in cells
    edge = first["mismatching"][0]["label"].replace(">", "&gt;")
    assert edge in top and f"#{first['replacements'][0]['edge']['model_id']}" in top
    assert f"fault block-joint at step {truth[0]['step']}" in top and str(truth[0]["delay"]) in cells
    # the log at a glance
    assert "sturm4" in html and "blocked-joint" in html and "fast mode" in html and "10.0 mm" in html
    for part in json.loads((blocked_run / "summary.json").read_text())["visibility"]:
        assert f"<td>{part}</td>" in html
    # figures: the network, one per event, two local models, the timeline, and the evidence of the
    # detections (one figure of panels); all inline SVG
    assert html.count("<svg") == 1 + len(events) + 2 + 1 + 1
    assert "Why each change was detected" in html
    assert "Figs. 8 and 9" in html and "Figs. 16-21" in html
    assert "mismatching (failed)" in html and "pair with only invalid candidates" in html
    # no benchmarks given: the section says how to make them
    assert "No benchmark results were given" in html and "--benchmarks DIR" in html
    # self-contained: no scripts, nothing fetched
    assert "<script" not in html and not re.search(r'(src|href)="(https?:)?//', html)
    assert len(html.encode()) < 3_000_000


@pytest.mark.slow
def test_report_command_with_benchmarks_beside_the_paper(blocked_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "with-benchmarks.html"
    res = CliRunner().invoke(cli, ["report", str(blocked_run), "-o", str(out), "--benchmarks", str(BENCHMARKS)])
    assert res.exit_code == 0, res.output
    assert f"wrote {out}" in res.stderr
    html = out.read_text()
    section = html[html.index('<section id="benchmarks">'):html.index('<section id="provenance">')]
    sample = json.loads((BENCHMARKS / "table1.json").read_text())
    assert escape(sample["title"]) in section and all(f"<td>{c}</td>" in section for c in sample["rows"][0][2:])
    assert "16.50 ± 1.20" in section and "189.35" not in section  # the paper's Table 1; no Table 2 result given
    assert "about 10 observations" in section  # the paper's Fig. 15 claims
    assert section.count("<svg") == 1  # fig15.json's curves
    assert "python benchmarks/table1_detect.py" in section


def test_benchmark_file_breaking_the_contract(blocked_run: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bench"
    bad.mkdir()
    (bad / "table9.json").write_text(json.dumps({"name": "table9", "title": "t", "command": "c",
                                                 "columns": ["a", "b"], "rows": [["1"]]}))
    res = CliRunner().invoke(cli, ["report", str(blocked_run), "-o", str(tmp_path / "r.html"), "--benchmarks",
                                   str(bad)], standalone_mode=False)
    assert "table9.json: row 0 has 1 cells for 2 columns" in str(res.exception)


@pytest.mark.slow
def test_babble_run_says_nothing_was_wrong(shared_log: SharedLog, tmp_path: Path) -> None:
    log = shared_log(arm="sturm4", steps=160, seed=2, **NOISE)
    run = detect(log, tmp_path / "run")
    html = (run / "report.html").read_text()
    top = html[:html.index('<section id="log">')]
    assert "Nothing was wrong" in top and "change(s) detected" not in html
    assert "How it changed at each event" not in html


@pytest.mark.slow
def test_hostile_names_appear_only_escaped(tmp_path: Path) -> None:
    spec = yaml.safe_load((resources.files("recorder") / "builtin_arms" / "sturm4.yaml").read_text())
    spec["name"] = HOSTILE_ARM
    hand = next(f for f in spec["fiducials"] if f["part"] == "hand")
    hand["part"] = HOSTILE_PART
    arm = tmp_path / "hostile.yaml"
    arm.write_text(yaml.safe_dump(spec))
    log = tmp_path / "hostile.mcap"
    record_log(log, arm=str(arm), scenario="blocked-joint", steps=230, seed=1, **NOISE)
    run = detect(log, tmp_path / "run")
    assert HOSTILE_PART in (run / "summary.json").read_text()  # the name made it into the run's files
    html = (run / "report.html").read_text()
    assert "<script" not in html and "<img src=x" not in html
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html and "&lt;img src=x onerror=alert(1)&gt;" in html


def test_missing_run_dir_is_one_line_and_exit_1(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    res = invoke_main(monkeypatch, ["report", str(tmp_path / "nope")])
    assert res.exit_code == 1 and res.stderr.strip().count("\n") == 0
    assert res.stderr.startswith("pipeline: error: ") and "nope: no such directory" in res.stderr


def test_dir_without_summary_is_one_line_and_exit_1(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "events.json").write_text("{}")
    res = invoke_main(monkeypatch, ["report", str(tmp_path)])
    assert res.exit_code == 1 and res.stderr.strip().count("\n") == 0 and "Traceback" not in res.stderr
    assert "has no summary.json: not a `pipeline detect` output directory" in res.stderr


def invoke_main(monkeypatch: pytest.MonkeyPatch, args: list[str]):  # type: ignore[no-untyped-def]
    """Run the program's entry point (`pipeline.cli.main`, which turns our errors into one line and
    exit code 1) under CliRunner's captured streams."""
    import click

    @click.command(context_settings={"ignore_unknown_options": True})
    @click.argument("argv", nargs=-1, type=click.UNPROCESSED)
    def entry(argv: tuple[str, ...]) -> None:
        monkeypatch.setattr(sys, "argv", ["pipeline", *argv])
        main()

    return CliRunner().invoke(entry, args)


@pytest.mark.browser
@pytest.mark.skipif(not CHROMIUM.exists(), reason="no /usr/bin/chromium (.ci/install-browser installs it)")
def test_report_renders_in_a_headless_browser(blocked_run: Path, tmp_path: Path) -> None:
    report = blocked_run / "report.html"
    png = tmp_path / "report.png"
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}", "--enable-logging=stderr", "--v=0"]
    shot = subprocess.run([str(CHROMIUM), *flags, f"--screenshot={png}", "--window-size=1200,3000",
                           report.resolve().as_uri()], capture_output=True, text=True, timeout=120)
    assert png.is_file(), shot.stderr[-2000:]
    console = [line for line in shot.stderr.splitlines() if "CONSOLE" in line or "Uncaught" in line]
    assert not console, console
    import cv2
    import numpy as np

    image = cv2.imread(str(png))
    assert image is not None and image.shape[:2] == (3000, 1200)
    colours = np.unique(image.reshape(-1, 3) // 8, axis=0)
    assert len(colours) > 200  # text, tables and figures, not a blank page
    assert (image < 200).any(axis=2).mean() > 0.02
    dom = subprocess.run([str(CHROMIUM), *flags, "--dump-dom", report.resolve().as_uri()], capture_output=True,
                         text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert dom.stdout.count("<svg") >= 4 and "<text" in dom.stdout and "<path" in dom.stdout
    assert "change(s) detected" in dom.stdout
    assert not [line for line in dom.stderr.splitlines() if "CONSOLE" in line or "Uncaught" in line]


@pytest.mark.slow
def test_report_without_the_extraction_or_log_still_builds(blocked_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "moved"
    shutil.copytree(blocked_run, run)
    summary = json.loads((run / "summary.json").read_text())
    summary["inputs"]["log"] = str(tmp_path / "gone.mcap")
    summary["inputs"]["extraction"] = str(tmp_path / "gone")
    (run / "summary.json").write_text(json.dumps(summary))
    res = CliRunner().invoke(cli, ["report", str(run)])
    assert res.exit_code == 0, res.output
    html = (run / "report.html").read_text()
    assert "is no longer there" in html and "change(s) detected" in html
    assert html.count("<svg") >= 2  # the network and the timeline come from the run's own files


@pytest.mark.slow
def test_report_built_from_another_directory_finds_the_log(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # detect run with relative paths, as `dvc repro` does, then the report built from elsewhere
    (tmp_path / "project").mkdir()
    monkeypatch.chdir(tmp_path / "project")
    record_log(Path("blocked.mcap"), arm="sturm4", scenario="blocked-joint", steps=150, seed=2, **NOISE)
    res = CliRunner().invoke(cli, ["detect", "blocked.mcap", "-o", "run", "--cache", "cache", "--no-report", *ARGS])
    assert res.exit_code == 0, res.output
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(cli, ["report", "project/run"])
    assert res.exit_code == 0, res.output
    html = (tmp_path / "project" / "run" / "report.html").read_text()
    assert "is no longer there" not in html and "sturm4" in html
