"""``pipeline``: the offline stages, from a babbling log to the body schema and its reports."""
from __future__ import annotations

import json
import math
from pathlib import Path

import click

from . import __version__
from . import logs as L
from .clitools import run


@click.group(help="Learn a robot's body schema from logs of its own motor babbling.")
@click.version_option(__version__, prog_name="pipeline")
def cli() -> None:
    pass


@cli.command("inspect", help="Summarise a log: topics, message counts, recording metadata.")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
def inspect_command(log: Path, as_json: bool) -> None:
    reader = L.open_log(log)
    header = reader.header()
    topics = reader.topics()
    summary = {"log": str(log), "truncated": reader.truncated, "recording": header.recording(),
               "attachments": sorted(header.attachments),
               "topics": {t: {"type": typ, "messages": n} for t, (typ, n) in sorted(topics.items())}}
    if as_json:
        click.echo(json.dumps(summary, indent=1))
        return
    rec = header.recording()
    if rec:
        click.echo(f"{log}: arm {rec.get('arm')}, scenario {rec.get('scenario')}, {rec.get('steps')} steps, "
                   f"observe {rec.get('observe')}, seed {rec.get('seed')}")
    for t, (typ, n) in sorted(topics.items()):
        click.echo(f"  {t:28s} {typ:34s} {n:6d}")
    if not topics:
        click.echo(f"{log}: no complete messages" + (" (truncated before its first complete chunk)"
                                                    if reader.truncated else ""))
    commands = topics.get(L.TOPIC_COMMAND, ("", 0))[1]
    if rec and str(rec.get("steps", "")).isdigit() and 0 < commands < int(rec["steps"]):
        click.echo(f"  (only {commands} of the {rec['steps']} steps recorded are in the file: it ends early)")
    if reader.truncated:
        click.echo("  (the file is truncated: read up to its last complete chunk)")


PARAMS_OPTION = click.option("--params", "params_file", type=click.Path(dir_okay=False, path_type=Path),
                             default="params.yaml", show_default=True,
                             help="Parameter file; its block for this stage sets the defaults (if the file exists).")


@cli.command("extract", help="Extract self-observations (part poses) and actions from a log into Parquet tables.")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output directory (default: datasets/extracted/<log name>).")
@click.option("--image-topic", default=None, help=f"Images (default {L.TOPIC_IMAGE}).")
@click.option("--camera-info-topic", default=None, help=f"Intrinsics (default {L.TOPIC_CAMERA_INFO}).")
@click.option("--command-topic", default=None, help=f"Requested joint angles (default {L.TOPIC_COMMAND}).")
@click.option("--observed-topic", default=None,
              help=f"Pre-computed part poses (tf2_msgs/TFMessage); used instead of images when present "
                   f"(default {L.TOPIC_OBSERVED}).")
@click.option("--settle-ms", default=None, type=float,
              help="Pair each frame with the latest command sent at least this long before it (default 0).")
@click.option("--layout", "layout_file", default=None, help="fiducials.json for logs that carry no layout attachment.")
@click.option("--dictionary", default=None, help="ArUco dictionary to use instead of the layout's (e.g. DICT_4X4_50).")
@PARAMS_OPTION
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
def extract_command(log: Path, out_dir: Path | None, image_topic: str | None, camera_info_topic: str | None,
                    command_topic: str | None, observed_topic: str | None, settle_ms: float | None,
                    layout_file: str | None, dictionary: str | None, params_file: Path, as_json: bool) -> None:
    import sys

    from .extract import ExtractParams, extract, write_outputs
    from .params import stage_params

    out_dir = out_dir or Path("datasets/extracted") / log.stem
    params = stage_params(ExtractParams, "extract", params_file, {
        "image_topic": image_topic, "camera_info_topic": camera_info_topic, "command_topic": command_topic,
        "observed_topic": observed_topic, "settle_ms": settle_ms, "layout_file": layout_file,
        "dictionary": dictionary})
    topics = L.open_log(log).topics()
    frames = topics.get(params.observed_topic, topics.get(params.image_topic, ("", 0)))[1]
    with click.progressbar(length=max(frames, 1), label=f"extracting {log.name}", file=sys.stderr) as bar:
        result = extract(log, params, progress=bar.update)
    write_outputs(result, out_dir)
    s = result.summary
    if s["truncated"]:
        click.echo(f"pipeline: warning: {log} is truncated; kept its {s['steps']} complete steps", err=True)
    rates = ", ".join(f"{p} {r:.0%}" for p, r in s["detection_rate"].items())
    click.echo(f"wrote {out_dir}/observations.parquet ({result.observations.num_rows} rows), actions.parquet "
               f"({s['steps']} steps, {len(s['joints'])} joints), summary.json; detection per part: {rates}", err=True)
    if "error_vs_ground_truth" in s:
        e = s["error_vs_ground_truth"]
        click.echo(f"  against ground truth: translation median {e['translation_mm']['median']:.1f} mm "
                   f"(p95 {e['translation_mm']['p95']:.1f}), rotation median {e['rotation_deg']['median']:.2f} deg "
                   f"(p95 {e['rotation_deg']['p95']:.2f})", err=True)
    if as_json:
        click.echo(json.dumps(s, indent=1))


@cli.command("import-measurements",
             help="Import real measurements (industrial_calibration YAML: joints + camera-to-target pose) as extract tables.")
@click.argument("measurements", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option("--part", default="target", show_default=True, help="Name of the observed body part.")
@click.option("--joint-names", default=None, help="Comma-separated joint names (default joint_1, joint_2, ...).")
def import_measurements_command(measurements: Path, out_dir: Path, part: str, joint_names: str | None) -> None:
    from .extract import write_outputs
    from .importers import import_measurements

    names = [n.strip() for n in joint_names.split(",")] if joint_names else None
    result = import_measurements(measurements, part=part, joint_names=names)
    write_outputs(result, out_dir)
    click.echo(f"wrote {out_dir}: {result.summary['steps']} steps of {len(result.summary['joints'])} joints "
               f"observing '{part}'", err=True)


@cli.command("fit", help="Fit every candidate local model (GP regression) on an extraction's tables.")
@click.argument("extract_dir", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option("--max-complexity", type=int, default=None, help="Largest action subset per model (default 2).")
@click.option("--theta-t", type=float, default=None, help="Validity threshold, translation (m; default 0.15).")
@click.option("--theta-r-deg", type=float, default=None, help="Validity threshold, rotation (deg; default 45).")
@click.option("--theta", "theta_mode", type=click.Choice(["params", "auto"]), default=None,
              help="auto: estimate the thresholds as 3 sigma of the observation noise from the data.")
@click.option("--test-every", type=int, default=None, help="Hold out every k-th step (default 5).")
@click.option("--first", "first_steps", type=int, default=None, help="Learn from the first N steps only.")
@PARAMS_OPTION
@click.option("--json", "as_json", is_flag=True, help="Print the machine summary on stdout.")
def fit_command(extract_dir: Path, out_dir: Path, max_complexity: int | None, theta_t: float | None,
                theta_r_deg: float | None, theta_mode: str | None, test_every: int | None, first_steps: int | None,
                params_file: Path, as_json: bool) -> None:
    from .fit import FitParams, run_fit
    from .params import stage_params

    params = stage_params(FitParams, "fit", params_file, {
        "max_complexity": max_complexity, "theta_t": theta_t, "theta_r_deg": theta_r_deg,
        "theta_auto": None if theta_mode is None else theta_mode == "auto", "test_every": test_every,
        "first_steps": first_steps})
    info = run_fit(extract_dir, out_dir, params)
    click.echo(f"fitted {info['n_candidates']} candidates ({info['n_valid']} valid) over {len(info['parts'])} parts and "
               f"{len(info['joints'])} joints in {info['fit_seconds']:.2f} s; thresholds "
               f"{info['theta_t_m'] * 1e3:.0f} mm / {info['theta_r_rad'] * 57.29578:.1f} deg ({info['theta_source']})",
               err=True)
    n = info["noise_estimate"]
    click.echo(f"  estimated noise (3D RMS of relative poses): {n['translation_rms_3d_m'] * 1e3:.1f} mm, "
               f"{n['rotation_rms_3d_rad'] * 57.29578:.2f} deg", err=True)
    if info["theta_source"] == "params" and info["theta_t_m"] > 2 * 3 * n["translation_rms_3d_m"]:
        click.echo(f"pipeline: warning: the threshold {info['theta_t_m'] * 1e3:.0f} mm is over twice 3 sigma of the "
                   f"estimated noise ({3 * n['translation_rms_3d_m'] * 1e3:.0f} mm): wrong, simpler models may pass as "
                   "valid; consider --theta auto", err=True)
    if info["diagnostics"]["joints_not_excited"]:
        click.echo(f"  never excited (constant command): {', '.join(info['diagnostics']['joints_not_excited'])}",
                   err=True)
    if as_json:
        click.echo(json.dumps(info, indent=1))


@cli.command("select", help="Select the body schema (spanning tree of valid local models) from fitted candidates.")
@click.argument("model_dir", type=click.Path(path_type=Path))
@click.option("--part", "end_effector", default=None, help="The end-effector part (default: most actions to the root).")
@click.option("--root", default=None, help=f"Root part of the tree (default {L.CAMERA_FRAME}).")
@PARAMS_OPTION
@click.option("--json", "as_json", is_flag=True, help="Print schema.json on stdout.")
def select_command(model_dir: Path, end_effector: str | None, root: str | None, params_file: Path,
                   as_json: bool) -> None:
    from .params import SelectParams, stage_params
    from .select import run_select

    params = stage_params(SelectParams, "select", params_file, {"root": root, "end_effector": end_effector})
    doc = run_select(model_dir, root=params.root, end_effector=params.end_effector)
    click.echo(f"body schema: {len(doc['edges'])} local models, complexity layer {doc['layer']}, "
               f"end-effector {doc['end_effector']}", err=True)
    for line in doc["structure"]:
        click.echo(f"  {line}", err=True)
    if as_json:
        click.echo(json.dumps(doc, indent=1))


@cli.command("detect", help="Replay logs with failure detection and adaptation; write events, timeline and summary.")
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output directory (default reports/<log name>; with several logs, one sub-directory each).")
@click.option("--initial", type=click.Path(path_type=Path), default=None,
              help="Start from this schema (a `pipeline select` directory) instead of learning from scratch.")
@click.option("--state", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Restore the monitor from this directory if it holds a state, and save it there at the end.")
@click.option("--d-train", type=int, default=None, help="Training samples of a new local model (default 30).")
@click.option("--d-test", type=int, default=None, help="Test window, and steps without a valid tree before acting (15).")
@click.option("--theta-t", type=float, default=None, help="Validity threshold, translation (m; default 0.15).")
@click.option("--theta-r-deg", type=float, default=None, help="Validity threshold, rotation (deg; default 45).")
@click.option("--learn-steps", type=int, default=None, help="From scratch: steps to learn the initial schema (100).")
@click.option("--speculate/--no-speculate", default=None, help="Train replacements as soon as an edge fails.")
@click.option("--theta", "theta_mode", type=click.Choice(["params", "auto"]), default=None,
              help="auto: from scratch, thresholds = 3 sigma of the noise estimated while learning (rendered logs).")
@click.option("--trim", type=float, default=None,
              help="Leave this fraction of a window's largest errors out of its mean (default 0, the paper's mean).")
@click.option("--cache", "cache_root", type=click.Path(file_okay=False, path_type=Path),
              default=Path("datasets/extracted"), show_default=True, help="Where extractions are kept and reused.")
@click.option("--jobs", type=int, default=1, show_default=True, help="Logs processed in parallel.")
@click.option("--fail-on-detection", is_flag=True, help="Exit 1 when any change was detected.")
@click.option("--report/--no-report", default=True, show_default=True,
              help="Write report.html into the output directory (`pipeline report` makes it separately).")
@PARAMS_OPTION
@click.option("--json", "as_json", is_flag=True, help="Print the summary (a list with several logs) on stdout.")
def detect_command(logs: tuple[Path, ...], out_dir: Path | None, initial: Path | None, state: Path | None,
                   d_train: int | None, d_test: int | None, theta_t: float | None, theta_r_deg: float | None,
                   learn_steps: int | None, speculate: bool | None, theta_mode: str | None, trim: float | None,
                   cache_root: Path, jobs: int,
                   fail_on_detection: bool, report: bool, params_file: Path, as_json: bool) -> None:
    import sys

    from .detect import describe, run_detect
    from .errors import ConfigError
    from .monitor import MonitorParams
    from .params import stage_params

    params = stage_params(MonitorParams, "detect", params_file, {
        "d_train": d_train, "d_test": d_test, "theta_t": theta_t, "theta_r_deg": theta_r_deg,
        "learn_steps": learn_steps, "speculate": speculate,
        "theta_auto": None if theta_mode is None else theta_mode == "auto", "trim": trim})
    if jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {jobs}")
    if state is not None and len(logs) > 1:
        raise ConfigError("--state carries one robot's memory from log to log: give one log at a time")

    def target(log: Path) -> Path:
        name = log.stem if log.suffix else log.name
        if out_dir is None:
            return Path("reports") / name
        return out_dir / name if len(logs) > 1 else out_dir

    if jobs > 1 and len(logs) > 1:
        from joblib import Parallel, delayed

        summaries = Parallel(n_jobs=jobs)(delayed(run_detect)(log, target(log), params, cache_root=cache_root,
                                                              initial=initial, state=state, report=report)
                                          for log in logs)
    else:
        summaries = [run_detect(log, target(log), params, cache_root=cache_root, initial=initial, state=state,
                                report=report) for log in logs]
    for log, s in zip(logs, summaries):
        for line in describe(s):
            click.echo(line, err=True)
        click.echo(f"  wrote {target(log)}/events.json, timeline.parquet, trees.json, summary.json"
                   + (", report.html" if report else ""), err=True)
    if len(logs) > 1:
        click.echo(f"{'log':40s} {'steps':>6s} {'events':>6s} {'valid tree':>10s}", err=True)
        for log, s in zip(logs, summaries):
            click.echo(f"{str(log)[-40:]:40s} {s['steps']:6d} {s['n_events']:6d} {s['valid_tree_fraction']:10.0%}",
                       err=True)
    if as_json:
        click.echo(json.dumps(summaries[0] if len(summaries) == 1 else summaries, indent=1))
    if fail_on_detection and any(s["n_events"] for s in summaries):
        sys.exit(1)


@cli.command("metrics", help="Headline figures of a detect run (metrics.json) and its curves as CSV, for dvc metrics/plots.")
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
@click.option("--json", "as_json", is_flag=True, help="Print the metrics on stdout.")
def metrics_command(run_dir: Path, log: Path, model_dir: Path, extract_dir: Path, output: Path | None,
                    plots_dir: Path | None, as_json: bool) -> None:
    from .metrics import run_metrics

    m = run_metrics(run_dir, log=log, model_dir=model_dir, extract_dir=extract_dir, output=output,
                    plots_dir=plots_dir)
    s, p, d = m["structure"], m["prediction"], m["detection"]
    found = {True: "found", False: "NOT found", None: "unknown (no ground truth)"}[s["found"]]
    err = "-" if p["error_mm"] is None else f"{p['error_mm']:.1f} mm"
    click.echo(f"{run_dir}: structure {found}; end-effector prediction error {err} on held-out healthy steps; "
               f"{d['false_detections']} false detection(s)", err=True)
    if as_json:
        click.echo(json.dumps(m, indent=1))


@cli.command("benchmark-skipped", help="Write the result of a benchmark that was not run (a pipeline stage turned off).")
@click.argument("name")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True)
@click.option("--title", required=True, help="What the benchmark reproduces.")
@click.option("--command", "bench_command", required=True, help="How to run it.")
@click.option("--flag", required=True, help="The parameter that turns it on (e.g. benchmarks.table1.run).")
def benchmark_skipped_command(name: str, output: Path, title: str, bench_command: str, flag: str) -> None:
    from . import tables as T
    from .metrics import skipped_benchmark

    T.write_json(output, skipped_benchmark(name, title=title, command=bench_command, flag=flag))
    click.echo(f"{name}: not run ({flag} is false); wrote {output}", err=True)


@cli.command("report", help="Write a self-contained HTML report of a `pipeline detect` run directory.")
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The HTML file (default RUN_DIR/report.html).")
@click.option("--benchmarks", "bench_dir", type=click.Path(path_type=Path), default=None,
              help="A directory of benchmark result files (*.json; format in the README) to show beside the paper's.")
def report_command(run_dir: Path, out_file: Path | None, bench_dir: Path | None) -> None:
    from .report import write_report

    info = write_report(run_dir, out_file or run_dir / "report.html", benchmarks=bench_dir)
    click.echo(f"wrote {info.path} ({info.bytes / 1e3:.0f} kB) in {info.seconds:.1f} s", err=True)


@cli.command("analytic", help="Build the engineered (analytic) body schema from a log's URDF, for --initial.")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True)
def analytic_command(log: Path, out_dir: Path) -> None:
    from .analytic import write_analytic

    doc = write_analytic(log, out_dir)
    click.echo(f"wrote {out_dir}/schema.json: {len(doc['edges'])} analytic local models, end-effector "
               f"{doc['end_effector']}", err=True)


@cli.command("control", help="Joint angles that bring a part to a target, by IK on a learned body schema.")
@click.argument("schema_dir", type=click.Path(path_type=Path))
@click.option("--target", type=float, nargs=3, required=True, help="Target position X Y Z (m).")
@click.option("--orientation", type=float, nargs=4, default=None,
              help="Also reach this orientation, quaternion QX QY QZ QW (a full-pose target).")
@click.option("--part", default=None, help="The part to steer (default: the schema's end-effector).")
@click.option("--frame", default=None, help="The frame the target is given in (default: the camera).")
@click.option("--start", "start_values", multiple=True, metavar="JOINT=RAD",
              help="Current angle of a joint (repeatable; default: the middle of its trained range).")
@click.option("--json", "as_json", is_flag=True, help="Print the solution as JSON on stdout.")
def control_command(schema_dir: Path, target: tuple[float, float, float], orientation: tuple[float, ...] | None,
                    part: str | None, frame: str | None, start_values: tuple[str, ...], as_json: bool) -> None:
    from .control import load_schema
    from .errors import ConfigError
    from .transforms import matrix_from_pose

    start = {}
    for item in start_values:
        name, sep, value = item.partition("=")
        try:
            start[name] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise ConfigError(f"--start {item!r}: expected JOINT=RADIANS, e.g. --start elbow_pitch=0.5")
    if orientation is not None and not (all(math.isfinite(v) for v in orientation)
                                        and math.sqrt(sum(v * v for v in orientation)) > 1e-9):
        raise ConfigError(f"--orientation {' '.join(map(str, orientation))}: expected a finite, non-zero "
                          "quaternion QX QY QZ QW (it is normalised)")
    bad = [f"{j}={v}" for j, v in start.items() if not math.isfinite(v)]
    if bad:
        raise ConfigError(f"--start {bad[0]}: expected a finite angle in radians")
    schema = load_schema(schema_dir)
    goal = matrix_from_pose(target, orientation) if orientation is not None else list(target)
    result = schema.solve_ik(goal, part=part, frame=frame, start=start or None)
    if as_json:
        click.echo(json.dumps(result.to_dict(), indent=1))
        return
    verdict = "reached" if result.converged else "NOT reached (closest pose found)"
    click.echo(f"{result.part} in {result.frame}: target {verdict}, predicted miss {result.error_t * 1e3:.1f} mm, "
               f"model uncertainty {result.predicted_std_m * 1e3:.1f} mm, {result.iterations} iterations"
               + (f", at limit: {', '.join(result.at_limit)}" if result.at_limit else ""), err=True)
    for j, v in result.actions.items():
        click.echo(f"{j} {v:.6f}")


@cli.command("control-error", help="Score a following log (recorder follow): where the part went against the targets.")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the per-waypoint errors as JSON on stdout.")
def control_error_command(log: Path, as_json: bool) -> None:
    from .control import control_error
    from .errors import InputFileError

    if not log.exists():
        raise InputFileError(f"{log}: no such file")
    r = control_error(log)
    if as_json:
        click.echo(json.dumps(r, indent=1))
        return
    click.echo(f"{log}: {r['part']} over {r['waypoints']} waypoints: control error {r['mean_m'] * 1e3:.2f} +- "
               f"{2 * r['std_m'] * 1e3:.2f} mm (mean +- 2 std), median {r['median_m'] * 1e3:.2f} mm, "
               f"max {r['max_m'] * 1e3:.2f} mm; IK converged at {r['converged']} of {r['waypoints']}")


def main() -> None:
    run(cli, "pipeline")


if __name__ == "__main__":
    main()
