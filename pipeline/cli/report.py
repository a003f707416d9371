"""``pipeline metrics``, ``pipeline report`` and ``pipeline benchmark-skipped``: what a run shows."""
from __future__ import annotations

from pathlib import Path

import click

from pipeline.cli.common import emit_json, json_option


@click.command("metrics", help="Headline figures of a detect run (metrics.json) and its curves as CSV, for dvc "
                               "metrics/plots.")
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--log", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="The log replayed (its ground truth is the reference; never used for learning).")
@click.option("--model", "model_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="The selected body schema (a `pipeline select` directory).")
@click.option("--extracted", "extract_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="The extraction the schema was learned from.")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Metrics file (default RUN_DIR/metrics.json).")
@click.option("--plots", "plots_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Directory of the plot CSVs (default RUN_DIR/plots).")
@json_option
def metrics_command(run_dir: Path, log: Path, model_dir: Path, extract_dir: Path, output: Path | None,
                    plots_dir: Path | None, as_json: bool) -> None:
    from pipeline.stages.metrics import run_metrics

    m = run_metrics(run_dir, log=log, model_dir=model_dir, extract_dir=extract_dir, output=output,
                    plots_dir=plots_dir)
    s, p, d = m["structure"], m["prediction"], m["detection"]
    found = {True: "found", False: "NOT found", None: "unknown (no ground truth)"}[s["found"]]
    err = "-" if p["error_mm"] is None else f"{p['error_mm']:.1f} mm"
    click.echo(f"{run_dir}: structure {found}; end-effector prediction error {err} on held-out healthy steps; "
               f"{d['false_detections']} false detection(s)", err=True)
    if as_json:
        emit_json(m)


@click.command("report", help="Write a self-contained HTML report of a `pipeline detect` run directory.")
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The HTML file (default RUN_DIR/report.html).")
@click.option("--benchmarks", "bench_dir", type=click.Path(path_type=Path), default=None,
              help="A directory of benchmark result files (*.json, docs/reference/contracts.md) to show beside the "
                   "paper's.")
@json_option
def report_command(run_dir: Path, out_file: Path | None, bench_dir: Path | None, as_json: bool) -> None:
    from pipeline.stages.report import write_report

    info = write_report(run_dir, out_file or run_dir / "report.html", benchmarks=bench_dir)
    click.echo(f"wrote {info.path} ({info.bytes / 1e3:.0f} kB) in {info.seconds:.1f} s", err=True)
    if as_json:
        emit_json({"path": str(info.path), "bytes": info.bytes, "seconds": info.seconds})


@click.command("benchmark-skipped", help="Write the result of a benchmark that was not run (a pipeline stage turned "
                                         "off).")
@click.argument("name")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="The result file to write (JSON).")
@click.option("--title", required=True, help="What the benchmark reproduces.")
@click.option("--command", "bench_command", required=True, help="How to run it.")
@click.option("--flag", required=True, help="The parameter that turns it on (e.g. benchmarks.table1.run).")
@json_option
def benchmark_skipped_command(name: str, output: Path, title: str, bench_command: str, flag: str,
                              as_json: bool) -> None:
    from pipeline.io.files import write_json
    from pipeline.stages.metrics import skipped_benchmark

    doc = skipped_benchmark(name, title=title, command=bench_command, flag=flag)
    write_json(output, doc)
    click.echo(f"{name}: not run ({flag} is false); wrote {output}", err=True)
    if as_json:
        emit_json(doc)
