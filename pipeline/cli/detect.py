"""``pipeline detect LOG_OR_EXTRACTION...``: replay with failure detection and adaptation."""
from __future__ import annotations

import sys
from pathlib import Path

import click

from pipeline.cli.common import (
    FiniteFloat,
    defaults_from,
    emit_json,
    force_option,
    json_option,
    params_option,
    strict_option,
)
from pipeline.cli.fit import THETA_KEYS, check_theta, theta_options
from pipeline.monitor import MonitorParams

D = defaults_from(MonitorParams)


@click.command("detect", help="Replay logs (or extractions) with failure detection and adaptation; write events, "
                              "timeline, trees and summary (and the report).")
@click.argument("sources", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output directory (default reports/<name>; with several inputs, one sub-directory each).")
@click.option("--initial", type=click.Path(path_type=Path), default=None,
              help="Start from this schema (a `pipeline select` or `pipeline analytic` directory) instead of "
                   "learning from scratch.")
@click.option("--state", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Restore the monitor from this directory if it holds a state, and save it there at the end.")
@click.option("--d-train", type=click.IntRange(min=2), default=D["d_train"], show_default=True,
              help="Training samples of a new local model.")
@click.option("--d-test", type=click.IntRange(min=1), default=D["d_test"], show_default=True,
              help="Test window, and steps without a valid tree before acting.")
@theta_options(D)
@click.option("--learn-steps", type=click.IntRange(min=10), default=D["learn_steps"], show_default=True,
              help="From scratch: steps to learn the initial schema.")
@click.option("--speculate/--no-speculate", default=D["speculate"], show_default=True,
              help="Train replacements as soon as an edge fails.")
@click.option("--trim", type=FiniteFloat(non_negative=True), default=D["trim"], show_default=True,
              help="Leave this fraction of a window's largest errors out of its mean (0: the paper's mean).")
@click.option("--cache", "cache_root", type=click.Path(file_okay=False, path_type=Path),
              default=Path("datasets/extracted"), show_default=True,
              help="Where the extractions of logs given as input are kept and reused.")
@click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True, help="Inputs processed in parallel.")
@click.option("--fail-on-detection", is_flag=True, help="Exit 1 when any change was detected.")
@click.option("--report/--no-report", default=True, show_default=True,
              help="Write report.html into the output directory (`pipeline report` makes it separately).")
@params_option("detect", keys={**THETA_KEYS}, known=lambda: sorted(D))
@strict_option
@force_option
@json_option
@click.pass_context
def detect_command(ctx: click.Context, sources: tuple[Path, ...], out_dir: Path | None, initial: Path | None,
                   state: Path | None, d_train: int, d_test: int, theta: str, theta_t: float, theta_r_deg: float,
                   learn_steps: int, speculate: bool, trim: float, cache_root: Path, jobs: int,
                   fail_on_detection: bool, report: bool, params_file: Path | None, strict: bool, force: bool,
                   as_json: bool) -> None:
    from pipeline.stages.detect import describe, extraction_warnings, run_detect

    check_theta(ctx, theta)
    if state is not None and len(sources) > 1:
        raise click.UsageError("--state carries one robot's memory from log to log: give one input at a time")
    if state is not None and initial is not None:
        raise click.UsageError("--state restores a monitor (or starts it from scratch); --initial starts from a "
                               "schema: give one of them")
    block = ctx.default_map or {}
    extra = {k: block[k] for k in D if k in block and k not in ctx.params and k not in THETA_KEYS}
    params = MonitorParams(d_train=d_train, d_test=d_test, theta_t=theta_t, theta_r_deg=theta_r_deg,
                           learn_steps=learn_steps, speculate=speculate, theta_auto=theta == "auto", trim=trim,
                           **extra)

    def target(source: Path) -> Path:
        name = source.stem if source.suffix else source.name
        if out_dir is None:
            return Path("reports") / name
        return out_dir / name if len(sources) > 1 else out_dir

    def one(source: Path):  # type: ignore[no-untyped-def]
        s = run_detect(source, target(source), params, cache_root=cache_root, initial=initial, state=state,
                       force=force, strict=strict)
        if report:
            from pipeline.stages.report import write_report

            write_report(target(source), target(source) / "report.html")
        return s

    if jobs > 1 and len(sources) > 1:
        from joblib import Parallel, delayed

        summaries = Parallel(n_jobs=jobs)(delayed(one)(s) for s in sources)
    else:
        summaries = [one(s) for s in sources]
    for source, s in zip(sources, summaries):
        for line in extraction_warnings(s):
            click.echo(f"pipeline: warning: {line}", err=True)
        for line in describe(s):
            click.echo(line, err=True)
        click.echo(f"  wrote {target(source)}/events.json, timeline.parquet, trees.json, summary.json"
                   + (", report.html" if report else ""), err=True)
    if len(sources) > 1:
        click.echo(f"{'input':40s} {'steps':>6s} {'events':>6s} {'valid tree':>10s}", err=True)
        for source, s in zip(sources, summaries):
            click.echo(f"{str(source)[-40:]:40s} {s.steps:6d} {s.n_events:6d} {s.valid_tree_fraction:10.0%}", err=True)
    if as_json:
        emit_json(summaries[0] if len(summaries) == 1 else [s.model_dump(mode="json") for s in summaries])
    if fail_on_detection and any(s.n_events for s in summaries):
        sys.exit(1)
