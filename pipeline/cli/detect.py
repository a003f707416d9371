"""``pipeline detect LOG_OR_EXTRACTION...``: replay with failure detection and adaptation."""
from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from pipeline.cli.common import (
    FiniteFloat,
    ReplayBar,
    defaults_from,
    emit_json,
    force_option,
    json_option,
    params_option,
    strict_option,
    warn,
)
from pipeline.cli.fit import check_theta, theta_keys, theta_options
from pipeline.monitor.params import MAX_FALSE_ALARM_STEPS, MIN_FALSE_ALARM_STEPS, MonitorParams

if TYPE_CHECKING:
    from pipeline.io import contracts as C
    from pipeline.perception.extraction import ExtractParams
    from pipeline.stages.engine import Engine
    from pipeline.stages.fleet import TaskOutcome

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
@click.option("--test", "test", type=click.Choice(["cusum", "window"]), default=D["test"], show_default=True,
              help="How a tree edge is judged: cusum (a sequential test of the residuals whitened by the noise: "
                   "an alarm as soon as the evidence suffices) or window (the paper's window mean against the "
                   "thresholds, and --d-test steps without a valid tree before acting).")
@click.option("--false-alarm-steps", type=click.FloatRange(min=MIN_FALSE_ALARM_STEPS, max=MAX_FALSE_ALARM_STEPS),
              default=D["false_alarm_steps"], show_default=True,
              help="--test cusum: mean steps between false alarms per edge; sets the threshold ln(2 N).")
@click.option("--noise-t-mm", type=click.FloatRange(min=0, min_open=True), default=D["noise_t_mm"],
              help="--test cusum: per-axis position noise of one observation (mm); default: from the data.")
@click.option("--noise-r-deg", type=click.FloatRange(min=0, min_open=True), default=D["noise_r_deg"],
              help="--test cusum: per-axis orientation noise of one observation (deg); default: from the data.")
@click.option("--learn-steps", type=click.IntRange(min=10), default=D["learn_steps"], show_default=True,
              help="From scratch: steps to learn the initial schema.")
@click.option("--speculate/--no-speculate", default=D["speculate"], show_default=True,
              help="Train replacements as soon as an edge fails.")
@click.option("--trim", type=FiniteFloat(non_negative=True), default=D["trim"], show_default=True,
              help="Leave this fraction of a window's largest errors out of its mean (0: the paper's mean).")
@click.option("--cache", "cache_root", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where the extractions of logs given as input are kept and reused (default: "
                   "$XDG_CACHE_HOME/bodyschema/extracted, or ~/.cache/bodyschema/extracted: the same place "
                   "wherever the command is run).")
@click.option("--jobs", type=click.IntRange(min=1), default=None,
              help="Inputs processed in parallel on this machine (default 1).")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Run one task per input on a Dask cluster: a scheduler address (tcp://HOST:8786) or local:N "
                   "for a local cluster of N worker processes. Workers need only this package installed and "
                   "the inputs under the same paths.")
@click.option("--annotations", is_flag=True,
              help="Also write annotations.mcap into each output directory: the learned tree's predicted parts "
                   "(/tf, predicted/<part>), the events and markers on failing edges, for Foxglove.")
@click.option("--follow", is_flag=True,
              help="Watch a log while it is written: read its chunks as they are completed, print each event when "
                   "it happens (a JSON line each with --json), and stop when the log is finished.")
@click.option("--idle-timeout", type=FiniteFloat(non_negative=True), default=30.0, show_default=True,
              help="With --follow: stop when the log has not grown for this many seconds.")
@click.option("--command-topic", default=None,
              help="A log's requested joint values, as extract's --command-topic (default: extract's).")
@click.option("--joint-names", default=None,
              help="A log's joint names for a Float64MultiArray command topic, as extract's --joint-names.")
@click.option("--layout", "layout_file", default=None,
              help="A log's fiducials.json, for logs that carry none, as extract's --layout.")
@click.option("--marker-size", type=FiniteFloat(positive=True), default=None,
              help="A log's marker side (m), every marker a part of its own, as extract's --marker-size.")
@click.option("--min-motion", default="auto", show_default=True, metavar="FRACTION|auto",
              help="Replay a frame only once the commands moved this fraction of some joint's commanded span "
                   "since the last one replayed (0: every frame). auto: 0.05 for a log that moves continuously "
                   "(its median frame moves less), 0 for stop-and-go babbling. The windows and the learning "
                   "steps then count motion, not frames.")
@click.option("--fail-on-detection", is_flag=True, help="Exit 1 when any change was detected.")
@click.option("--report/--no-report", default=True, show_default=True,
              help="Write report.html into the output directory (`pipeline report` makes it separately).")
@params_option("detect", known=lambda: theta_keys(D))
@strict_option
@force_option
@json_option
@click.pass_context
def detect_command(ctx: click.Context, sources: tuple[Path, ...], out_dir: Path | None, initial: Path | None,
                   state: Path | None, d_train: int, d_test: int, theta: str, theta_t: float, theta_r_deg: float,
                   test: str, false_alarm_steps: float, noise_t_mm: float | None, noise_r_deg: float | None,
                   learn_steps: int, speculate: bool, trim: float, cache_root: Path | None, jobs: int | None,
                   scheduler: str | None, annotations: bool, follow: bool, idle_timeout: float,
                   command_topic: str | None, joint_names: str | None, layout_file: str | None,
                   marker_size: float | None, min_motion: str, fail_on_detection: bool, report: bool,
                   params_file: Path | None, strict: bool, force: bool, as_json: bool) -> None:
    from pipeline.errors import ConfigError
    from pipeline.stages.detect import run_detect
    from pipeline.stages.engine import Engine

    check_theta(ctx, theta)
    if state is not None and len(sources) > 1:
        raise click.UsageError("--state carries one robot's memory from log to log: give one input at a time")
    if jobs is not None and scheduler is not None:
        raise click.UsageError("--jobs runs the inputs on this machine and --scheduler on a Dask cluster: give one "
                               "of them")
    if state is not None and scheduler is not None:
        raise click.UsageError("--state is a directory of this machine: run it without --scheduler")
    try:
        engine = Engine.from_options(jobs=jobs, scheduler=scheduler)
    except ConfigError as exc:
        raise click.BadParameter(str(exc).split(": ", 1)[-1], param_hint="--scheduler") from None
    if state is not None and initial is not None:
        raise click.UsageError("--state restores a monitor (or starts it from scratch); --initial starts from a "
                               "schema: give one of them")
    block = ctx.default_map or {}
    extra = {k: block[k] for k in D if k in block and k not in ctx.params and k != "theta_auto"}
    try:
        params = MonitorParams(d_train=d_train, d_test=d_test, theta_t=theta_t, theta_r_deg=theta_r_deg,
                               learn_steps=learn_steps, speculate=speculate, theta_auto=theta == "auto", trim=trim,
                               test=test, false_alarm_steps=false_alarm_steps, noise_t_mm=noise_t_mm,
                               noise_r_deg=noise_r_deg, **extra)
    except ConfigError as exc:  # a parameter out of range: a usage error
        raise click.UsageError(str(exc)) from None

    motion = _min_motion(min_motion)
    if cache_root is None:
        cache_root = default_cache_root()
    extract_params = _extract_params(command_topic=command_topic, joint_names=joint_names, layout_file=layout_file,
                                     marker_size=marker_size)

    def target(source: Path) -> Path:
        name = source.stem if source.suffix else source.name
        if out_dir is None:
            return Path("reports") / name
        return out_dir / name if len(sources) > 1 else out_dir

    if follow:
        if len(sources) != 1 or jobs is not None or scheduler is not None or state is not None or annotations:
            raise click.UsageError("--follow watches one log as it is written: give one input, without --jobs, "
                                   "--scheduler, --state or --annotations")
        _follow(sources[0], target(sources[0]), params, cache_root=cache_root, initial=initial, force=force,
                idle_timeout=idle_timeout, report=report, as_json=as_json, fail_on_detection=fail_on_detection,
                extract_params=extract_params)
        return
    if len(sources) == 1 and engine.kind != "dask":  # one log here: errors stop it, a progress bar shows it
        source = sources[0]
        bar = ReplayBar(f"replaying {source.name}")
        try:
            summary = run_detect(source, target(source), params, cache_root=cache_root, initial=initial, state=state,
                                 force=force, progress=bar, annotations=annotations, strict=strict,
                                 extract_params=extract_params, min_motion=motion)
        finally:
            bar.close()
        if report:
            from pipeline.stages.report import write_report

            write_report(target(source), target(source) / "report.html")
        _print_run(summary, target(source), report, annotations)
        if as_json:
            emit_json(summary)
        if fail_on_detection and summary.n_events:
            sys.exit(1)
        return
    outcomes = _run_fleet(sources, target, engine, params, cache_root=cache_root, initial=initial, force=force,
                          report=report, annotations=annotations, strict=strict, extract_params=extract_params,
                          min_motion=motion)
    fleet_dir = out_dir if out_dir is not None else Path("reports")
    from pipeline.stages.fleet import FLEET_FILE, memory_per_worker, write_fleet

    for o in outcomes:
        if o.summary is not None:
            _print_run(o.summary, o.out_dir, report, annotations)
    write_fleet(fleet_dir / FLEET_FILE, outcomes)
    click.echo(f"{'input':40s} {'arm':8s} {'steps':>6s} {'events':>6s} {'valid tree':>10s}  status", err=True)
    for o in outcomes:
        s = o.summary
        figures = (f"{s.steps:6d} {s.n_events:6d} {s.valid_tree_fraction:10.0%}" if s is not None
                   else f"{'-':>6s} {'-':>6s} {'-':>10s}")
        click.echo(f"{str(o.source)[-40:]:40s} {(o.arm or '-')[:8]:8s} {figures}  "
                   + ("ok" if o.ok else f"failed: {o.error}"), err=True)
    memory = memory_per_worker(outcomes)
    click.echo(f"ran on {engine.describe()}; peak memory per worker: "
               + ", ".join(f"{w} {mb:.0f} MB" for w, mb in memory.items()), err=True)
    failed = [o for o in outcomes if not o.ok]
    click.echo(f"wrote {fleet_dir / FLEET_FILE}: {len(outcomes) - len(failed)} ok, {len(failed)} failed", err=True)
    if as_json:
        emit_json([o.summary.model_dump(mode="json") if o.summary is not None
                   else {"input": str(o.source), "status": "failed", "error": o.error} for o in outcomes])
    if failed or (fail_on_detection and any(o.summary.n_events for o in outcomes if o.summary is not None)):
        sys.exit(1)


def _extract_params(**given: Any) -> ExtractParams | None:
    """extract's settings for the logs among the inputs: its defaults where an option was not given
    (None: all defaults)."""
    from pipeline.cli.extract import check_layout_options
    from pipeline.perception.extraction import ExtractParams

    given = {k: v for k, v in given.items() if v is not None}
    if not given:
        return None
    check_layout_options(given.get("layout_file"), given.get("marker_size"))
    return ExtractParams(**given)


def _min_motion(text: str) -> float | None:
    """--min-motion: None for auto, else a fraction in [0, 1)."""
    if text.strip().lower() == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (0.0 <= value < 1.0):
        raise click.BadParameter(f"expected auto or a fraction of a joint's span in [0, 1), got {text!r}",
                                 param_hint="--min-motion")
    return value


def _follow(source: Path, out: Path, params: MonitorParams, *, cache_root: Path, initial: Path | None, force: bool,
            idle_timeout: float, report: bool, as_json: bool, fail_on_detection: bool,
            extract_params: ExtractParams | None = None) -> None:
    import json

    from pipeline.io.contracts import EventDoc
    from pipeline.stages.detect import describe_event
    from pipeline.stages.follow import LiveEvent, run_follow

    if source.is_dir():
        raise click.BadParameter(f"{source} is a directory; --follow reads an MCAP log as it is written",
                                 param_hint="SOURCES")

    def said(ev: LiveEvent) -> None:
        doc = EventDoc.model_validate(ev.event.to_dict())
        if as_json:
            click.echo(json.dumps({"step": ev.step, "seconds": round(ev.seconds, 3),
                                   "event": doc.model_dump(mode="json")}), nl=True)
        else:
            click.echo(f"step {ev.step} ({ev.seconds:.1f} s): {describe_event(doc)}")
        sys.stdout.flush()

    click.echo(f"following {source} (stops when the log is finished, or idle for {idle_timeout:g} s)", err=True)
    result = run_follow(source, out, params, cache_root=cache_root, initial=initial, force=force,
                        idle_timeout_s=idle_timeout, on_event=said, extract_params=extract_params)
    if not result.finished:
        warn(f"{source} was not finished: it did not grow for {idle_timeout:g} s; "
             f"{result.steps_live} steps were read")
    if report:
        from pipeline.stages.report import write_report

        write_report(out, out / "report.html")
    _print_run(result.summary, out, report, False)
    if as_json:
        click.echo(json.dumps({"summary": result.summary.model_dump(mode="json")}))
    if fail_on_detection and result.summary.n_events:
        sys.exit(1)


def default_cache_root() -> Path:
    """The user's cache directory for extractions (XDG base directories)."""
    import os

    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "bodyschema" / "extracted"


def _print_run(summary: C.DetectSummary, out: Path, report: bool, annotations: bool) -> None:
    from pipeline.stages.detect import describe, extraction_warnings

    for line in extraction_warnings(summary):
        warn(line)
    for line in describe(summary):
        click.echo(line, err=True)
    click.echo(f"  wrote {out}/events.json, timeline.parquet, trees.json, summary.json"
               + (", report.html" if report else "") + (", annotations.mcap" if annotations else ""), err=True)


def _run_fleet(sources: tuple[Path, ...], target: Callable[[Path], Path], engine: Engine, params: MonitorParams, *,
               cache_root: Path, initial: Path | None, force: bool, report: bool,
               annotations: bool, strict: bool, extract_params: ExtractParams | None = None,
               min_motion: float | None = None) -> list[TaskOutcome]:
    """One task per input on `engine`; a line on stderr as each finishes."""
    from pipeline.stages.fleet import DetectTask, run_detect_task

    tasks = [DetectTask(s, target(s), params, cache_root, initial=initial, force=force, report=report,
                        annotations=annotations, strict=strict, extract_params=extract_params,
                        min_motion=min_motion) for s in sources]
    if engine.kind == "dask":  # workers may stand in another directory: they get absolute paths
        tasks = [t.absolute() for t in tasks]
    n = len(tasks)
    finished = 0

    def done(k: int, o: TaskOutcome) -> None:
        nonlocal finished
        finished += 1
        what = f"{o.summary.steps} steps, {o.summary.n_events} event(s)" if o.summary is not None else f"failed: {o.error}"
        click.echo(f"[{finished}/{n}] {sources[k]}: {what} ({o.seconds:.1f} s on {o.worker})", err=True)

    return engine.map(run_detect_task, tasks, on_done=done)
