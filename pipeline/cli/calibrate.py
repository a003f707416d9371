"""``pipeline calibrate`` (a nominal URDF refined against measurements) and ``pipeline export-urdf``
(a body schema as a URDF)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import click

from pipeline.cli.common import FiniteFloat, emit_json, force_option, json_option, positive_int, warn


class LinkPart(click.ParamType):
    """``LINK=PART``."""

    name = "LINK=PART"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> tuple[str, str]:
        if isinstance(value, tuple):
            return value
        link, sep, part = str(value).partition("=")
        if not sep or not link or not part:
            self.fail(f"{value!r}: expected LINK=PART, e.g. panda_link8=board", param, ctx)
        return link, part


def _mm(v: float | None) -> str:
    return "n/a" if v is None else f"{v * 1e3:.3f} mm"


def _deg(v: float | None) -> str:
    return "n/a" if v is None else f"{math.degrees(v):.4f} deg"


@click.command("calibrate", help="Calibrate a robot from a nominal URDF: refine its joint origins (offsets, axes and "
                                 "their positions), the camera-to-base and the part-to-link transforms against "
                                 "measurements (an extraction directory or a measurements YAML) by robust least "
                                 "squares; k-fold held-out errors against the nominal model's. Writes a schema "
                                 "directory (schema.json for control and detect --initial, calibration.json, "
                                 "calibrated.urdf).")
@click.argument("measurements", type=click.Path(path_type=Path))
@click.option("--urdf", type=click.Path(path_type=Path), required=True, help="The nominal URDF (the prior).")
@click.option("--part", "parts", multiple=True, type=LinkPart(),
              help="The link that carries an observed part (repeatable; default: a part named like a link, or the "
                   "only leaf link).")
@click.option("--joint-names", default=None,
              help="Measurements YAML: comma-separated URDF joint names of its joint values (default: the URDF's first "
                   "movable joints, parents first).")
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Output (schema) directory.")
@click.option("--loss", type=click.Choice(["soft_l1", "huber", "linear"]), default="soft_l1", show_default=True,
              help="Robust loss of the least squares.")
@click.option("--f-scale", type=FiniteFloat(positive=True), default=2.0, show_default=True,
              help="Where the robust loss bends, in noise sigmas.")
@click.option("--noise-mm", type=FiniteFloat(positive=True), default=None,
              help="Per-axis translation noise of an observation (mm; default: estimated from the data).")
@click.option("--noise-deg", type=FiniteFloat(positive=True), default=None,
              help="Per-axis rotation noise (deg; default: estimated from the data).")
@click.option("--prior-mm", type=FiniteFloat(positive=True), default=10.0, show_default=True,
              help="Trust in the nominal joint origins: sigma of a translation correction per axis (mm).")
@click.option("--prior-deg", type=FiniteFloat(positive=True), default=2.0, show_default=True,
              help="Sigma of a joint origin's rotation correction per axis (deg).")
@click.option("--folds", type=click.IntRange(min=0), default=5, show_default=True,
              help="K-fold held-out errors (0: none).")
@click.option("--max-evaluations", type=positive_int(10), default=2000, show_default=True,
              help="Residual evaluations per least-squares fit.")
@click.option("--learn-steps", type=positive_int(), default=None,
              help="Calibrate from the first N steps only (default: all), as fit and detect learn from them: "
                   "leave out the steps of a log after a fault.")
@force_option
@json_option
def calibrate_command(measurements: Path, urdf: Path, parts: tuple[tuple[str, str], ...], joint_names: str | None,
                      out_dir: Path, loss: str, f_scale: float, noise_mm: float | None, noise_deg: float | None,
                      prior_mm: float, prior_deg: float, folds: int, max_evaluations: int, learn_steps: int | None,
                      force: bool, as_json: bool) -> None:
    from pipeline.learn.calibrate import CalibrationLoss, CalibrationParams
    from pipeline.stages.calibrate import run_calibrate

    if folds == 1:
        raise click.BadParameter("1 fold holds nothing out: use 0 (none) or at least 2", param_hint="--folds")
    names = [n.strip() for n in joint_names.split(",")] if joint_names else None
    params = CalibrationParams(loss=CalibrationLoss(loss), f_scale=f_scale,
                               sigma_t=None if noise_mm is None else noise_mm / 1e3,
                               sigma_r=None if noise_deg is None else math.radians(noise_deg),
                               prior_t=prior_mm / 1e3, prior_r=math.radians(prior_deg),
                               max_evaluations=max_evaluations)
    r = run_calibrate(measurements, urdf, out_dir, parts=parts, joint_names=names, params=params, folds=folds,
                      force=force, learn_steps=learn_steps)
    d = r.doc
    if d.held_at_zero:
        warn(f"the measurements give no value for joint(s) {', '.join(d.held_at_zero)} on the "
             "parts' chains: held at position 0, not refined")
    click.echo(f"calibrated {len(d.joints)} joint origin(s) of {d.robot} ({d.n_parameters} parameters with the camera "
               f"and {len(d.parts)} part(s)) from {d.n_observations} observations; noise {d.sigma_t_m * 1e3:.3f} mm"
               + (" per axis (positions only: no rotation observed" if d.fit.rotation_median is None else
                  f" / {math.degrees(d.sigma_r_rad):.4f} deg per axis (") + f"{'; ' if d.fit.rotation_median is None else ''}"
               f"{'estimated' if d.noise_estimated else 'given'}); "
               f"fit median {_mm(d.fit.translation_median)} / {_deg(d.fit.rotation_median)}"
               + ("" if d.converged else " (the optimiser stopped before converging)"), err=True)
    if d.heldout is not None:
        h = d.heldout
        click.echo(f"{h.folds}-fold held out, median (p95): nominal {_mm(h.nominal.translation_median)} "
                   f"({_mm(h.nominal.translation_p95)}) / {_deg(h.nominal.rotation_median)}; calibrated "
                   f"{_mm(h.calibrated.translation_median)} ({_mm(h.calibrated.translation_p95)}) / "
                   f"{_deg(h.calibrated.rotation_median)}", err=True)
    click.echo(f"wrote {out_dir}/schema.json, calibration.json, calibrated.urdf (end-effector "
               f"{r.schema.end_effector})", err=True)
    if as_json:
        emit_json(d)


@click.command("export-urdf", help="Write a body schema (pipeline select, analytic or calibrate) as a URDF: parts "
                                   "become links, edges revolute/prismatic/fixed joints, the camera frame the root "
                                   "link; an edge only a GP explains is approximated by its best joint model and "
                                   "flagged (or refused with --strict).")
@click.argument("schema_dir", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=True, path_type=Path), required=True,
              help="The URDF file to write.")
@click.option("--name", default=None, help="The robot's name (default: the schema directory's).")
@click.option("--strict", is_flag=True, help="Refuse a schema with an edge a URDF cannot say exactly.")
@force_option
@json_option
def export_urdf_command(schema_dir: Path, output: Path, name: str | None, strict: bool, force: bool,
                        as_json: bool) -> None:
    from pipeline.stages.export_urdf import run_export_urdf

    r = run_export_urdf(schema_dir, output, name=name, strict=strict, force=force)
    for a in r.approximations:
        warn(f"{a.describe()} (flagged in the file)")
    movable = [j for j in r.robot.joints if j.type.movable]
    click.echo(f"wrote {output}: {len(r.robot.links)} links, {len(movable)} movable and "
               f"{len(r.robot.joints) - len(movable)} fixed joints, root {r.robot.root}", err=True)
    if as_json:
        emit_json({"output": str(output), "robot": r.robot.name, "root": r.robot.root, "links": list(r.robot.links),
                   "joints": [{"name": j.name, "type": j.type.value, "parent": j.parent, "child": j.child,
                               "mimic": j.mimic} for j in r.robot.joints],
                   "approximated": [{"parent": a.parent, "child": a.child, "reason": a.reason,
                                     "translation_median_m": a.translation_median,
                                     "translation_max_m": a.translation_max, "rotation_median_rad": a.rotation_median,
                                     "rotation_max_rad": a.rotation_max} for a in r.approximations]})
