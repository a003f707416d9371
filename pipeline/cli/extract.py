"""``pipeline extract LOG -o DIR``: self-observations (part poses) and actions of a log as tables."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from pipeline.cli.common import (
    FiniteFloat,
    defaults_from,
    emit_json,
    force_option,
    json_option,
    params_option,
    progress,
    strict_option,
    warn,
)
from pipeline.params import DEFAULT_DICTIONARY, ExtractParams

D = defaults_from(ExtractParams)


def check_layout_options(layout_file: str | None, marker_size: float | None) -> None:
    """--marker-size (every marker its own part) and --layout (a layout file) exclude each other."""
    if marker_size is not None and layout_file is not None:
        raise click.UsageError("--marker-size makes every marker a part of its own; do not give --layout as well")


@click.command("extract", help="Extract self-observations (part poses) and actions from a log into Parquet tables.")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output directory (default: datasets/extracted/<log name>).")
@click.option("--image-topic", default=D["image_topic"], show_default=True, help="Camera images.")
@click.option("--camera-info-topic", default=D["camera_info_topic"], show_default=True, help="Camera intrinsics.")
@click.option("--command-topic", default=D["command_topic"], show_default=True, help="Requested joint values.")
@click.option("--observed-topic", default=D["observed_topic"], show_default=True,
              help="Pre-computed part poses (TFMessage, PoseArray, PoseStamped); used instead of images when present.")
@click.option("--joint-names", default=None,
              help="Comma-separated joints of a Float64MultiArray command topic (ros2_control's forward "
                   "controllers), in the controller's order (default: the log's /robot_description); with "
                   "other command types, the joints to keep.")
@click.option("--camera-latency-ms", type=FiniteFloat(non_negative=True), default=None,
              help="Time from a frame's exposure to its stamp (a driver stamping frames on arrival); frames are "
                   "paired with the commands interpolated at stamp - latency. Default: estimated from the log "
                   "where its commands stream (summary.json: camera_latency_s), 0 where they are held.")
@click.option("--exposure-ms", type=FiniteFloat(non_negative=True), default=None,
              help="The camera's exposure time, if known: a pose's position uncertainty (sigma_t_m) grows by the "
                   "part's travel during the exposure, and poses smeared over more than --max-blur-mm are dropped.")
@click.option("--max-blur-mm", type=FiniteFloat(positive=True), default=D["max_blur_mm"], show_default=True,
              help="With --exposure-ms: drop poses of parts that moved farther during the exposure.")
@click.option("--settle-ms", default=D["settle_ms"], show_default=True, type=FiniteFloat(non_negative=True),
              help="Pair each frame with the latest command sent at least this long before it.")
@click.option("--layout", "layout_file", default=None, help="fiducials.json for logs that carry no layout attachment.")
@click.option("--dictionary", default=None,
              help="Marker dictionary instead of the layout's: an OpenCV name (DICT_4X4_50, DICT_APRILTAG_36h11, ...) "
                   f"or an AprilTag family (tag36h11); with --marker-size the default is {DEFAULT_DICTIONARY}.")
@click.option("--marker-size", type=FiniteFloat(positive=True), default=None,
              help="Side of the markers' black square (m): without a layout, every marker id seen becomes a part "
                   "of its own, posed in the marker's frame (named marker_<id>).")
@click.option("--marker-names", "marker_names_file", type=click.Path(dir_okay=False, path_type=str), default=None,
              help="With --marker-size: a YAML of 'id: name' (or 'id: {name: NAME, size: M}') naming (and sizing) "
                   "markers.")
@click.option("--min-visibility", type=click.FloatRange(0.0, 1.0), default=D["min_visibility"], show_default=True,
              help="A part found in the log (a marker id with --marker-size, a tag id) seen in fewer than this "
                   "fraction of the steps is left out and reported.")
@click.option("--bundles/--no-bundles", default=D["bundles"], show_default=True,
              help="Markers found in the log (--marker-size, tag detections) that move rigidly together become one "
                   "part, their layout learned from the log (written to layout.json; reuse it with --layout); "
                   "--no-bundles: every marker (tag id) is a part of its own.")
@click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Worker processes decoding and detecting camera frames (the same tables for any number).")
@params_option("extract", known=lambda: sorted(D))
@strict_option
@force_option
@json_option
def extract_command(log: Path, out_dir: Path | None, image_topic: str, camera_info_topic: str, command_topic: str,
                    observed_topic: str, joint_names: str | None, camera_latency_ms: float | None, exposure_ms: float | None,
                    max_blur_mm: float, settle_ms: float, layout_file: str | None, dictionary: str | None,
                    marker_size: float | None, marker_names_file: str | None, min_visibility: float, bundles: bool,
                    jobs: int,
                    params_file: Path | None, strict: bool, force: bool, as_json: bool) -> None:
    from pipeline.io.logs import open_log
    from pipeline.stages.extract import run_extract, warn_damage

    check_layout_options(layout_file, marker_size)
    if marker_names_file is not None and marker_size is None:
        raise click.UsageError("--marker-names names the parts of marker mode; give --marker-size as well")
    out_dir = out_dir or Path("datasets/extracted") / log.stem
    params = ExtractParams(image_topic=image_topic, camera_info_topic=camera_info_topic, command_topic=command_topic,
                           observed_topic=observed_topic, settle_ms=settle_ms, layout_file=layout_file,
                           dictionary=dictionary, marker_size=marker_size, marker_names_file=marker_names_file,
                           min_visibility=min_visibility, bundles=bundles, joint_names=joint_names,
                           camera_latency_ms=camera_latency_ms, exposure_ms=exposure_ms, max_blur_mm=max_blur_mm)
    topics = open_log(log).topics()
    frames = topics.get(params.observed_topic, topics.get(params.image_topic, ("", 0)))[1]
    if bundles and marker_size is not None:
        frames *= 2  # the frames are read twice: every marker alone, then the bundles learned from them
    with progress(frames, f"extracting {log.name}") as bar:
        result = run_extract(log, out_dir, params, force=force, progress=bar.update, strict=strict, jobs=jobs)
    s = result.summary
    if s.truncated:
        warn(f"{log} is truncated; kept its {s.steps} complete steps")
    for line in warn_damage(log, s):
        warn(line)
    if s.parts_left_out:
        rare = ", ".join(f"{p} ({r:.0%})" for p, r in list(s.parts_left_out.items())[:8])
        more = f" and {len(s.parts_left_out) - 8} more" if len(s.parts_left_out) > 8 else ""
        warn(f"left out {len(s.parts_left_out)} part(s) seen in fewer than "
             f"{min_visibility:.0%} of the steps: {rare}{more} (--min-visibility)")
    for line in [*s.bundle_warnings, *s.warnings]:
        warn(line)
    if s.blurred_poses_dropped:
        click.echo(f"pipeline: note: dropped {s.blurred_poses_dropped} pose(s) of parts that moved more than "
                   f"{max_blur_mm:g} mm during the exposure (--max-blur-mm)", err=True)
    if s.camera_latency is not None and s.camera_latency.method != "none":
        how = "estimated from the log" if s.camera_latency.method == "estimated" else "given"
        click.echo(f"camera latency {s.camera_latency_s * 1e3:.1f} ms ({how}): frames paired with the commands at "
                   "their exposure time", err=True)
    if s.bundles:
        def worst(b: Any) -> str:
            res = [v for v in b.residual_mm.values() if v is not None]
            return f"{max(res):.0f} mm" if res else "n/a"
        learned = "; ".join(f"{p} = {' + '.join(m.removeprefix('marker_') for m in b.markers)} (worst {worst(b)})"
                            for p, b in s.bundles.items())
        click.echo(f"learned {len(s.bundles)} marker bundle(s) (each marker's residual in summary.json"
                   f"{', the layout in ' + str(out_dir) + '/layout.json' if s.source == 'images' else ''}): {learned}",
                   err=True)
    rates = ", ".join(f"{p} {r:.0%}" for p, r in s.detection_rate.items())
    click.echo(f"wrote {out_dir}/observations.parquet ({result.observations.num_rows} rows), actions.parquet "
               f"({s.steps} steps, {len(s.joints)} joints), summary.json; detection per part: {rates}", err=True)
    if s.error_vs_ground_truth is not None:
        e = s.error_vs_ground_truth
        rotation = "" if e.rotation_deg is None else (f", rotation median {e.rotation_deg.median:.2f} deg "
                                                      f"(p95 {e.rotation_deg.p95:.2f})")
        click.echo(f"  against ground truth: translation median {e.translation_mm.median:.1f} mm "
                   f"(p95 {e.translation_mm.p95:.1f}){rotation}", err=True)
    if as_json:
        emit_json(s)


@click.command("import-measurements",
               help="Import real measurements as an extraction: industrial_calibration YAML (joints + camera-to-target "
                    "pose) or a plain CSV (joint columns, then x, y, z per marker: positions without orientation, "
                    "one part per marker).")
@click.argument("measurements", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Output directory: an extraction (observations.parquet, actions.parquet, summary.json).")
@click.option("--format", "file_format", type=click.Choice(["auto", "yaml", "csv"]), default="auto", show_default=True,
              help="auto: csv for a .csv (or .txt) file, yaml otherwise.")
@click.option("--part", default="target", show_default=True, help="YAML: name of the observed body part.")
@click.option("--joint-names", default=None,
              help="Comma-separated joint names (default: a CSV header's, else joint_1, joint_2, ...).")
@click.option("--joints", "n_joints", type=click.IntRange(min=1), default=None,
              help="CSV: number of joint columns before the x, y, z columns (default: from the header).")
@click.option("--parts", default=None,
              help="CSV: comma-separated marker (part) names, one per x, y, z triple (default: a header's "
                   "<name>_x prefixes, else marker_1, marker_2, ...).")
@click.option("--time-column", default=None,
              help="CSV: the column (header name or 1-based number) holding the time in seconds (default: none, "
                   "the row number).")
@click.option("--unit", type=click.Choice(["m", "cm", "mm"]), default="m", show_default=True,  # importers.CSV_UNITS
              help="CSV: the unit of the positions.")
@click.option("--delimiter", default=",", show_default=True, help="CSV: the field separator (one character).")
@force_option
@json_option
def import_measurements_command(measurements: Path, out_dir: Path, file_format: str, part: str,
                                joint_names: str | None, n_joints: int | None, parts: str | None,
                                time_column: str | None, unit: str, delimiter: str, force: bool, as_json: bool) -> None:
    from pipeline.io.extracted import check_output_directory, write_extracted
    from pipeline.io.files import file_digest
    from pipeline.io.importers import import_csv, import_measurements

    if file_format == "auto":
        file_format = "csv" if measurements.suffix.lower() in (".csv", ".txt", ".tsv") else "yaml"
    csv_only = [o for o, v in (("--joints", n_joints), ("--parts", parts), ("--time-column", time_column))
                if v is not None] + (["--unit"] if unit != "m" else []) + (["--delimiter"] if delimiter != "," else [])
    if file_format == "yaml" and csv_only:
        raise click.UsageError(f"{csv_only[0]} is an option of the CSV form; this file is read as YAML "
                               "(pass --format csv)")
    if len(delimiter) != 1:
        raise click.BadParameter(f"{delimiter!r} is not one character", param_hint="--delimiter")
    names = [n.strip() for n in joint_names.split(",")] if joint_names else None
    if file_format == "csv":
        result = import_csv(measurements, joints=n_joints, parts=[p.strip() for p in parts.split(",")] if parts else None,
                            joint_names=names, time_column=time_column, unit=unit,
                            delimiter="\t" if measurements.suffix.lower() == ".tsv" and delimiter == "," else delimiter)
    else:
        result = import_measurements(measurements, part=part, joint_names=names)
    check_output_directory(out_dir, input_sha256=file_digest(measurements), force=force)
    write_extracted(result, out_dir)
    observed = ", ".join(f"'{p}'" for p in result.summary.parts[:8])
    click.echo(f"wrote {out_dir}: {result.summary.steps} steps of {len(result.summary.joints)} joints "
               f"observing {observed}", err=True)
    if as_json:
        emit_json(result.summary)
