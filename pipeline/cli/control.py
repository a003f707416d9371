"""``pipeline analytic``, ``pipeline control`` and ``pipeline control-error``: the engineered schema,
steering with a schema, and scoring a following log."""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import click

from pipeline.cli.common import FiniteFloat, emit_json, json_option


@click.command("analytic", help="Build the engineered (analytic) body schema from a log's URDF, for --initial.")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Output directory for schema.json (the engineered schema).")
@json_option
def analytic_command(log: Path, out_dir: Path, as_json: bool) -> None:
    from pipeline.stages.analytic import run_analytic

    doc = run_analytic(log, out_dir)
    click.echo(f"wrote {out_dir}/schema.json: {len(doc.edges)} analytic local models, end-effector "
               f"{doc.end_effector}", err=True)
    if as_json:
        emit_json(doc)


class JointValue(click.ParamType):
    """``JOINT=RADIANS``."""

    name = "JOINT=RAD"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> tuple[str, float]:
        if isinstance(value, tuple):
            return value
        name, sep, number = str(value).partition("=")
        try:
            v = float(number)
        except ValueError:
            sep = ""
        if not sep or not name:
            self.fail(f"{value!r}: expected JOINT=RADIANS, e.g. elbow_pitch=0.5", param, ctx)
        if not math.isfinite(v):
            self.fail(f"{value!r}: expected a finite angle in radians", param, ctx)
        return name, v


@click.command("control", help="Joint angles that bring a part to a target, by IK on a learned body schema.")
@click.argument("schema_dir", type=click.Path(path_type=Path))
@click.option("--target", type=FiniteFloat(), nargs=3, required=True, help="Target position X Y Z (m).")
@click.option("--orientation", type=FiniteFloat(), nargs=4, default=None,
              help="Also reach this orientation, quaternion QX QY QZ QW (a full-pose target; it is normalised).")
@click.option("--part", default=None, help="The part to steer (default: the schema's end-effector).")
@click.option("--frame", default=None, help="The frame the target is given in (default: the camera).")
@click.option("--start", "start_values", multiple=True, type=JointValue(),
              help="Current angle of a joint (repeatable; default: the middle of its trained range).")
@click.option("--allow-miss", is_flag=True,
              help="Exit 0 when the target is not reached (the closest pose found is printed either way; "
                   "without this flag a missed target exits 1).")
@json_option
def control_command(schema_dir: Path, target: tuple[float, float, float], orientation: tuple[float, ...] | None,
                    part: str | None, frame: str | None, start_values: tuple[tuple[str, float], ...],
                    allow_miss: bool, as_json: bool) -> None:
    from pipeline.control.ik import solve_ik
    from pipeline.stages.control import load_control_schema
    from pipeline.transforms import matrix_from_pose

    if orientation is not None and math.sqrt(sum(v * v for v in orientation)) < 1e-9:
        raise click.BadParameter(f"{' '.join(map(str, orientation))}: expected a non-zero quaternion QX QY QZ QW",
                                 param_hint="--orientation")
    start = dict(start_values)
    schema = load_control_schema(schema_dir)
    goal = matrix_from_pose(target, orientation) if orientation is not None else list(target)
    result = solve_ik(schema, goal, part=part, frame=frame, start=start or None)
    if as_json:
        emit_json(result.to_dict())
    else:
        verdict = "reached" if result.converged else "NOT reached (closest pose found)"
        click.echo(f"{result.part} in {result.frame}: target {verdict}, predicted miss {result.error_t * 1e3:.1f} mm, "
                   f"model uncertainty {result.predicted_std_m * 1e3:.1f} mm, {result.iterations} iterations"
                   + (f", at limit: {', '.join(result.at_limit)}" if result.at_limit else ""), err=True)
        for j, v in result.actions.items():
            click.echo(f"{j} {v:.6f}")
    if not result.converged and not allow_miss:
        click.echo("pipeline: target not reached: exit 1 (pass --allow-miss to exit 0 with the closest pose)",
                   err=True)
        sys.exit(1)


@click.command("control-error", help="Score a following log (recorder follow): where the part went against the "
                                     "targets.")
@click.argument("log", type=click.Path(path_type=Path))
@json_option
def control_error_command(log: Path, as_json: bool) -> None:
    from pipeline.errors import InputFileError
    from pipeline.stages.control import control_error

    if not log.exists():
        raise InputFileError(f"{log}: no such file")
    r = control_error(log)
    if as_json:
        emit_json(r)
        return
    click.echo(f"{log}: {r['part']} over {r['waypoints']} waypoints: control error {r['mean_m'] * 1e3:.2f} +- "
               f"{2 * r['std_m'] * 1e3:.2f} mm (mean +- 2 std), median {r['median_m'] * 1e3:.2f} mm, "
               f"max {r['max_m'] * 1e3:.2f} mm; IK converged at {r['converged']} of {r['waypoints']}")
