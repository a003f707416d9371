"""Stage `select`: the body schema (the spanning tree of valid local models) from fitted candidates."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.checks import check_fields
from pipeline.errors import InputFileError
from pipeline.io import contracts as C
from pipeline.io.files import write_document
from pipeline.io.schemas import SCHEMA_FILE, load_batches, read_candidate_rows, read_fit_info
from pipeline.learn.schema import BodySchema, describe_tree
from pipeline.learn.structure import Tree, candidates_from_rows, select_tree
from pipeline.transforms import CAMERA_FRAME


@dataclass(frozen=True)
class SelectParams:
    """Block `select`: the tree's root and the end-effector (None: the part with the most actions)."""

    root: str = CAMERA_FRAME
    end_effector: str | None = None

    def __post_init__(self) -> None:
        check_fields(self, "select parameter")


def schema_document(tree: Tree, rows: list[dict[str, Any]], fit_info: C.FitInfo, *,
                    end_effector: str | None) -> C.SchemaDoc:
    edges = []
    for e in tree.edges:
        r = rows[e.candidate.index]
        edges.append(C.SchemaEdgeDoc(
            parent=e.parent, child=e.child, actions=list(e.candidate.actions), error_t=r["error_t"],
            error_r=r["error_r"], error_eq6=r["error_eq6"], log_q=r["log_q"], complexity=r["complexity"],
            n_train=r["n_train"], n_test=r["n_test"],
            model=C.GPModelRef(file=r["model_file"], index=r["model_index"], inverted=e.inverted,
                               fitted_as=(r["part_a"], r["part_b"]))))
    return C.SchemaDoc(root=tree.root, layer=tree.layer, joints=fit_info.joints, valid=True,
                       thresholds=C.Thresholds(theta_t_m=fit_info.theta_t_m, theta_r_rad=fit_info.theta_r_rad),
                       edges=edges, structure=describe_tree(tree), end_effector=end_effector,
                       joint_ranges=fit_info.joint_ranges, diagnostics=fit_info.diagnostics)


def run_select(model_dir: Path, params: SelectParams = SelectParams()) -> C.SchemaDoc:
    """Select the schema among a fit directory's candidates; writes ``schema.json`` beside them."""
    model_dir = Path(model_dir)
    rows = read_candidate_rows(model_dir)
    fit_info = read_fit_info(model_dir)
    tree = select_tree(candidates_from_rows(rows), fit_info.parts, root=params.root, theta_t=fit_info.theta_t_m,
                       theta_r=fit_info.theta_r_rad)
    doc = schema_document(tree, rows, fit_info, end_effector=params.end_effector)
    files = [e.model.file for e in doc.edges if isinstance(e.model, C.GPModelRef)]
    schema = BodySchema.from_document(doc, load_batches(model_dir, files))
    if params.end_effector is not None and params.end_effector not in schema.parts:
        raise InputFileError(f"--part {params.end_effector!r} is not a body part ({', '.join(schema.parts)})")
    doc = doc.model_copy(update={
        "end_effector": schema.end_effector,
        "provenance": C.Provenance(stage="select", input=str(model_dir / "candidates.parquet"),
                                   input_sha256=fit_info.provenance.input_sha256,
                                   params={"root": params.root, "end_effector": params.end_effector},
                                   upstream=[fit_info.provenance])})
    write_document(model_dir / SCHEMA_FILE, doc)
    return doc
