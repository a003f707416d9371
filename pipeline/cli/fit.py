"""``pipeline fit EXTRACT_DIR -o MODEL_DIR`` and ``pipeline select MODEL_DIR``: the candidates and the schema."""
from __future__ import annotations

import math
from pathlib import Path

import click

from pipeline.cli.common import (
    FiniteFloat,
    defaults_from,
    emit_json,
    force_option,
    json_option,
    params_option,
    positive_int,
    renamed_option,
    warn,
)
from pipeline.params import RARE_PART_FRACTION, FitParams, SelectParams

D = defaults_from(FitParams)


def theta_options(defaults: dict[str, object]):  # type: ignore[no-untyped-def]
    """The validity thresholds, shared by fit and detect: fixed (``--theta-t``, ``--theta-r-deg``) or
    estimated from the data (``--theta auto``); both at once is a usage error."""
    def decorate(f):  # type: ignore[no-untyped-def]
        f = click.option("--theta", "theta", type=click.Choice(["params", "auto"]),
                         default="auto" if defaults["theta_auto"] else "params", show_default=True,
                         help="auto: thresholds = 3 sigma of the observation noise estimated from the data; "
                              "params: --theta-t and --theta-r-deg.")(f)
        f = click.option("--theta-r-deg", type=FiniteFloat(positive=True), default=defaults["theta_r_deg"],
                         show_default=True, help="Validity threshold, rotation (deg).")(f)
        f = click.option("--theta-t", type=FiniteFloat(positive=True), default=defaults["theta_t"],
                         show_default=True, help="Validity threshold, translation (m).")(f)
        return f
    return decorate


def theta_keys(defaults: dict[str, object]) -> list[str]:
    """A params block's keys for a stage whose dataclass has ``theta_auto``: the option's name,
    ``theta`` (auto or params), in its place (``theta_auto`` is read as its old name)."""
    return sorted({*defaults, "theta"} - {"theta_auto"})


def check_theta(ctx: click.Context, theta: str) -> None:
    """--theta auto with an explicit threshold is a contradiction."""
    given = [p for p in ("theta_t", "theta_r_deg")
             if ctx.get_parameter_source(p) == click.core.ParameterSource.COMMANDLINE]
    if theta == "auto" and given:
        raise click.UsageError(f"--theta auto estimates the thresholds; do not give --{given[0].replace('_', '-')} "
                               "as well (use --theta params)")


@click.command("fit", help="Fit every candidate local model (GP regression) on an extraction's tables.")
@click.argument("extract_dir", type=click.Path(path_type=Path))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Output directory: candidates.parquet, fit.json and the models (select adds schema.json).")
@click.option("--max-complexity", type=click.IntRange(min=0), default=D["max_complexity"], show_default=True,
              help="Largest action subset per model.")
@theta_options(D)
@click.option("--test-every", type=positive_int(2), default=D["test_every"], show_default=True,
              help="Hold out every k-th step.")
@click.option("--learn-steps", type=positive_int(), default=D["learn_steps"],
              help="Learn from the first N steps only (default: all), as detect --learn-steps does.")
@renamed_option("--first", "--learn-steps", "learn_steps", type=positive_int())
@click.option("--kinds", type=click.Choice(["auto", "gp", "kinematic"]), default=D["kinds"], show_default=True,
              help="Local model kinds: auto (joint models and GPs, the better per candidate), gp (the paper's), "
                   "kinematic (joint models only).")
@click.option("--folds", type=click.IntRange(min=0), default=D["folds"], show_default=True,
              help="k >= 2: choose among the candidates by k-fold held-out errors, then refit the chosen models on "
                   "every step (for small, precious data sets); 0: hold out every --test-every-th step.")
@click.option("--max-chain", type=click.IntRange(min=0), default=D["max_chain"], show_default=True,
              help="A part that every smaller candidate misses (moved by more than --max-complexity actions) also "
                   "gets a serial chain of the actions that move it, up to this many joints; 0: none.")
@params_option("fit", known=lambda: theta_keys(D))
@force_option
@json_option
@click.pass_context
def fit_command(ctx: click.Context, extract_dir: Path, out_dir: Path, max_complexity: int, theta: str,
                theta_t: float, theta_r_deg: float, test_every: int, learn_steps: int | None, kinds: str, folds: int,
                max_chain: int, params_file: Path | None, force: bool, as_json: bool) -> None:
    from pipeline.stages.fit import run_fit

    check_theta(ctx, theta)
    block = ctx.default_map or {}
    params = FitParams(max_complexity=max_complexity, theta_t=theta_t, theta_r_deg=theta_r_deg,
                       theta_auto=theta == "auto", test_every=test_every, learn_steps=learn_steps, kinds=kinds,
                       folds=folds, max_chain=max_chain,
                       **{k: block[k] for k in ("min_samples", "excite_threshold", "robust", "prefer_simpler")
                          if k in block})
    info = run_fit(extract_dir, out_dir, params, force=force)
    click.echo(f"fitted {info.n_candidates} candidates ({info.n_valid} valid) over {len(info.parts)} parts and "
               f"{len(info.joints)} joints in {info.fit_seconds or 0.0:.2f} s; thresholds "
               f"{_mm(info.theta_t_m)} / {_deg(info.theta_r_rad)} ({info.theta_source})", err=True)
    n = info.noise_estimate
    rotation = "no orientation observed" if n.rotation_rms_3d_rad is None else _deg(n.rotation_rms_3d_rad)
    click.echo(f"  estimated noise (3D RMS of relative poses): {_mm(n.translation_rms_3d_m)}, {rotation}", err=True)
    if n.left_out:
        warn(f"{', '.join(n.left_out)} seen in under {100 * RARE_PART_FRACTION:.0f} % of the steps "
             "the median part is: left out of the noise estimate (a mostly hidden part's poses and models "
             "say little of the noise); its models are judged against the others' thresholds")
    if n.weak_left_out:
        warn(f"{', '.join(n.weak_left_out)} left out of the noise estimate: no candidate "
             "explains it (moved by more actions than any candidate has), so its best error is a weak model's, "
             "not the noise")
    if info.position_only:
        click.echo(f"  seen as positions only (translation-only models, leaves of the tree): "
                   f"{', '.join(info.position_only)}", err=True)
    if info.theta_source == "params" and info.theta_t_m > 2 * 3 * n.translation_rms_3d_m:
        warn(f"the threshold {info.theta_t_m * 1e3:.0f} mm is over twice 3 sigma of the "
             f"estimated noise ({3 * n.translation_rms_3d_m * 1e3:.0f} mm): wrong, simpler models may pass as "
             "valid; consider --theta auto")
    for part, movers in info.diagnostics.needs_more_actions.items():
        from pipeline.learn.structure import more_actions_hint

        warn(f"{more_actions_hint(part, movers, max_complexity)}")
    if info.diagnostics.joints_not_excited:
        click.echo(f"  never excited (constant command): {', '.join(info.diagnostics.joints_not_excited)}", err=True)
    if as_json:
        emit_json(info)


def _mm(m: float) -> str:
    """Millimetres with one decimal, or the digits a smaller value needs."""
    return f"{m * 1e3:.1f} mm" if m >= 1e-3 or m == 0 else f"{m * 1e3:.2g} mm"


def _deg(rad: float) -> str:
    d = math.degrees(rad)
    return f"{d:.2f} deg" if d >= 0.01 or d == 0 else f"{d:.2g} deg"


S = defaults_from(SelectParams)


@click.command("select", help="Select the body schema (spanning tree of valid local models) from fitted candidates.")
@click.argument("model_dir", type=click.Path(path_type=Path))
@click.option("--end-effector", "end_effector", default=S["end_effector"],
              help="The end-effector part (default: the part with the most actions to the root).")
@renamed_option("--part", "--end-effector", "end_effector")
@click.option("--root", default=S["root"], show_default=True, help="Root part of the tree.")
@params_option("select", known=lambda: sorted(S))
@json_option
def select_command(model_dir: Path, end_effector: str | None, root: str, params_file: Path | None,
                   as_json: bool) -> None:
    from pipeline.stages.select import run_select

    params = SelectParams(root=root, end_effector=end_effector)
    doc = run_select(model_dir, params)
    if params.refine and doc.refinement is None and any(getattr(e.model, "kind", None) == "kinematic" for e in doc.edges):
        from pipeline.io.schemas import read_fit_info
        from pipeline.stages.select import fit_extraction

        info = read_fit_info(model_dir)
        if fit_extraction(info, model_dir) is None:
            warn(f"did not refine the tree's joint models together: the extraction fit read "
                 f"({info.provenance.input}) is not found from here with the tables fit used; run select "
                 "from the directory fit ran in")
    click.echo(f"body schema: {len(doc.edges)} local models, complexity layer {doc.layer}, "
               f"end-effector {doc.end_effector}", err=True)
    if doc.diagnostics is not None and doc.diagnostics.needs_more_actions:
        from pipeline.learn.structure import more_actions_hint

        top = max(len(e.actions) for e in doc.edges) if doc.edges else 0
        for part, movers in doc.diagnostics.needs_more_actions.items():
            edge = next((e for e in doc.edges if e.child == part), None)
            used = f"; the tree's model of it uses [{', '.join(edge.actions)}] only" if edge is not None else ""
            warn(f"the schema is likely wrong{used}: "
                 f"{more_actions_hint(part, movers, max(top, doc.layer or 0))}")
    for line in doc.structure:
        click.echo(f"  {line}", err=True)
    if as_json:
        emit_json(doc)
