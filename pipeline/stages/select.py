"""Stage `select`: the body schema (the spanning tree of valid local models) from fitted candidates,
then every kinematic edge refined jointly against the observations (`pipeline.learn.schema.refine_schema`)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputFileError
from pipeline.io import contracts as C
from pipeline.io.extracted import read_extracted
from pipeline.io.files import replaced_directory, write_document
from pipeline.io.schemas import (
    REFINED_DIR,
    SCHEMA_FILE,
    load_batches,
    read_candidate_rows,
    read_fit_info,
    save_kinematic,
    set_digests,
)
from pipeline.learn import kinematic as kin
from pipeline.learn.dataset import first_steps, split_steps
from pipeline.learn.schema import BodySchema, LearnedModels, ModelKind, describe_tree, refine_schema
from pipeline.learn.structure import Tree, candidates_from_rows, select_tree
from pipeline.params import SelectParams  # noqa: F401 (re-exported: the parameters of select)

REFINED_PREFIX = f"{REFINED_DIR}/edge_"


def joint_docs(fit: LearnedModels, index: int, actions: tuple[str, ...]) -> list[C.JointDoc] | None:
    """The joints of a kinematic (or corrected) model for schema.json."""
    base = fit.kinematic if isinstance(fit, kin.CorrectedFit) else fit
    if not isinstance(base, kin.KinematicFit) or not base.n_actions:
        return [] if isinstance(base, kin.KinematicFit) else None
    info = kin.describe(base, index)
    return [C.JointDoc(kind=j["kind"], action=actions[int(j["action"])], axis=tuple(j["axis_in_a"]),
                       point=tuple(j["point_in_a"]) if j["kind"] == "revolute" else None, scale=float(j["scale"]))
            for j in info["joints"]]


def schema_document(tree: Tree, rows: list[dict[str, Any]], fit_info: C.FitInfo, *, end_effector: str | None,
                    models: dict[str, tuple[LearnedModels, tuple[str, ...]]] | None = None) -> C.SchemaDoc:
    edges = []
    for e in tree.edges:
        r = rows[e.candidate.index]
        kind = r.get("kind") or "gp"
        joints = None
        if models is not None and kind != "gp":
            fit, actions = models[r["model_file"]]
            if r["model_index"] >= fit.n_models:
                raise InputFileError(f"candidate {r['part_a']} - {r['part_b']}: model {r['model_index']} of "
                                     f"{r['model_file']}, which holds {fit.n_models}")
            joints = joint_docs(fit, int(r["model_index"]), actions)
        edges.append(C.SchemaEdgeDoc(
            parent=e.parent, child=e.child, actions=list(e.candidate.actions), error_t=r["error_t"],
            error_r=None if r.get("translation_only") else r["error_r"], error_eq6=r["error_eq6"], log_q=r["log_q"], complexity=r["complexity"],
            n_train=r["n_train"], n_test=r["n_test"], translation_only=bool(r.get("translation_only")),
            model=C.ModelRef(kind=kind, file=r["model_file"], index=r["model_index"], inverted=e.inverted,  # type: ignore[arg-type]
                             fitted_as=(r["part_a"], r["part_b"]), joints=joints)))
    return C.SchemaDoc(root=tree.root, layer=tree.layer, joints=fit_info.joints, valid=True,
                       thresholds=C.Thresholds(theta_t_m=fit_info.theta_t_m, theta_r_rad=fit_info.theta_r_rad),
                       edges=edges, structure=describe_tree(tree), end_effector=end_effector,
                       joint_ranges=fit_info.joint_ranges, diagnostics=fit_info.diagnostics)


def fit_extraction(fit_info: C.FitInfo, model_dir: Path) -> Path | None:
    """The extraction a fit read, to refine on: the path fit was given (relative to where it ran),
    or that path under one of the fit directory's ancestors (select run from elsewhere), whichever
    holds the tables of the digest fit recorded; None if none does."""
    from pipeline.errors import BodySchemaError
    from pipeline.io.extracted import SUMMARY, read_summary
    from pipeline.stages.fit import extraction_digest

    given = Path(fit_info.provenance.input)
    places = [given] if given.is_absolute() else [given, *(a / given for a in Path(model_dir).resolve().parents)]
    for place in places:
        if not (place / SUMMARY).is_file():
            continue
        try:
            if extraction_digest(read_summary(place)) == fit_info.provenance.input_sha256:
                return place
        except BodySchemaError:
            continue
    return None


def _refine(doc: C.SchemaDoc, schema: BodySchema, fit_info: C.FitInfo, model_dir: Path) -> C.SchemaDoc:
    """Refine the schema's kinematic edges on the fit's training steps; write the refined models and
    point the document's edges at them."""
    if not any(e.kind is ModelKind.KINEMATIC for e in schema.edges):
        return doc
    extraction = fit_extraction(fit_info, model_dir)
    if extraction is None:
        return doc
    ds, _ = read_extracted(extraction)
    if ds.position_only is not None:
        return doc  # whole-tree refinement fits 6D observations; positions alone are not refined (yet)
    fp = fit_info.provenance.params
    learned_on = fp.get("learn_steps", fp.get("first_steps"))  # (first_steps: a fit.json of an older release)
    if learned_on:
        ds = first_steps(ds, int(learned_on))
    n = len(ds.steps)
    rows = np.arange(n) if fp.get("folds") else np.flatnonzero(~split_steps(n, int(fp.get("test_every", 5))))
    per_axis = 1.0 / math.sqrt(3)
    noise = fit_info.noise_estimate
    assert noise.rotation_rms_3d_rad is not None  # every part's orientation is observed here
    # noise-free observations (a synthetic log without noise) estimate 0: the floor keeps the loss defined
    result = refine_schema(schema, ds, rows, sigma_t=max(noise.translation_rms_3d_m * per_axis, 1e-6),
                           sigma_r=max(noise.rotation_rms_3d_rad * per_axis, 1e-6), robust=bool(fp.get("robust", True)))
    rep = result.report
    index = {p: i for i, p in enumerate(result.parts)}
    edges = []
    for k, (e_doc, e) in enumerate(zip(doc.edges, result.schema.edges)):
        if e.child not in result.refined_edges:
            edges.append(e_doc)
            continue
        assert e.kinematic is not None and isinstance(e_doc.model, C.ModelRef)
        name = f"{REFINED_PREFIX}{k:02d}.npz"
        fitted_as = e_doc.model.fitted_as or (e.parent, e.child)
        save_kinematic(model_dir / name, e.kinematic, actions=e.actions, pairs=[fitted_as])
        p = index[e.child]
        refined = C.RefinedErrors(before_t=float(rep.before.translation_median[p]),
                                  before_r=float(rep.before.rotation_median[p]),
                                  after_t=float(rep.after.translation_median[p]),
                                  after_r=float(rep.after.rotation_median[p]))
        model = e_doc.model.model_copy(update={"kind": "kinematic", "file": name, "index": 0,
                                               "joints": joint_docs(e.kinematic, 0, e.actions)})
        edges.append(e_doc.model_copy(update={"model": model, "refined": refined}))
    refinement = C.RefinementDoc(
        n_parameters=rep.n_parameters, iterations=rep.iterations, converged=rep.converged,
        translation_median_before=rep.before.overall_translation_median,
        translation_median_after=rep.after.overall_translation_median,
        rotation_median_before=rep.before.overall_rotation_median,
        rotation_median_after=rep.after.overall_rotation_median)
    return doc.model_copy(update={"edges": edges, "refinement": refinement})


def run_select(model_dir: Path, params: SelectParams = SelectParams()) -> C.SchemaDoc:
    """Select the schema among a fit directory's candidates; writes ``schema.json`` beside them."""
    model_dir = Path(model_dir)
    rows = read_candidate_rows(model_dir)
    fit_info = read_fit_info(model_dir)
    tree = select_tree(candidates_from_rows(rows), fit_info.parts, root=params.root, theta_t=fit_info.theta_t_m,
                       theta_r=fit_info.theta_r_rad, leaves=fit_info.position_only)
    models = load_batches(model_dir, [rows[e.candidate.index]["model_file"] for e in tree.edges])
    doc = schema_document(tree, rows, fit_info, end_effector=params.end_effector, models=models)
    schema = BodySchema.from_document(doc, models)
    if params.end_effector is not None and params.end_effector not in schema.parts:
        raise InputFileError(f"--part {params.end_effector!r} is not a body part ({', '.join(schema.parts)})")
    # the fit's files and this schema with its refined models change in one step (a killed run leaves the old)
    with replaced_directory(model_dir, update=(REFINED_DIR, SCHEMA_FILE)) as tmp:
        (tmp / REFINED_DIR).mkdir()  # always there (an empty directory when nothing is refined)
        if params.refine:
            doc = _refine(doc, schema, fit_info, tmp)
        doc = doc.model_copy(update={
            "end_effector": schema.end_effector,
            "provenance": C.Provenance(stage="select", input=str(model_dir / "candidates.parquet"),
                                       input_sha256=fit_info.provenance.input_sha256,
                                       params={"root": params.root, "end_effector": params.end_effector,
                                               "refine": params.refine},
                                       upstream=[fit_info.provenance])})
        used = {e.model.file for e in doc.edges if isinstance(e.model, C.ModelRef)}
        used |= {str(p.relative_to(tmp)) for p in (tmp / REFINED_DIR).glob("*.npz")}
        doc = doc.model_copy(update={"files": set_digests(tmp, sorted(used))})  # read back only as one set
        write_document(tmp / SCHEMA_FILE, doc)
    return doc
