"""Stage `select`: pick the body schema (the spanning tree of local models) from the candidates."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from . import __version__
from . import tables as T
from .errors import InputFileError
from .fit import CAMERA, CANDIDATES, CandidateSet, Dataset, joint_ranges, write_candidates
from .schema import BodySchema
from .structure import Candidate, Tree, candidates_from_rows, select_tree


def read_candidates(model_dir: Path) -> tuple[list[Candidate], list[dict[str, Any]], dict[str, Any]]:
    if not (model_dir / "candidates.parquet").is_file():
        raise InputFileError(f"{model_dir} holds no candidates.parquet; run `pipeline fit EXTRACT_DIR -o {model_dir}` first")
    table = T.read_table(model_dir / "candidates.parquet", CANDIDATES)
    rows = table.to_pylist()
    fit_path = model_dir / "fit.json"
    if not fit_path.is_file():
        raise InputFileError(f"{model_dir} has no fit.json; run `pipeline fit` into it first")
    fit_info = json.loads(fit_path.read_text())
    return candidates_from_rows(rows), rows, fit_info


def describe(tree: Tree) -> list[str]:
    out = []
    for e in tree.edges:
        if e.candidate.actions:
            out.append(f"{e.child} moves with {' and '.join(e.candidate.actions)} relative to {e.parent}")
        else:
            out.append(f"{e.child} is rigidly attached to {e.parent}")
    return out


def schema_document(tree: Tree, rows: list[dict[str, Any]], fit_info: dict[str, Any], *,
                    end_effector: str | None) -> dict[str, Any]:
    edges = []
    for e in tree.edges:
        r = rows[e.candidate.index]
        edges.append({
            "parent": e.parent, "child": e.child, "actions": list(e.candidate.actions),
            "error_t": r["error_t"], "error_r": r["error_r"], "error_eq6": r["error_eq6"], "log_q": r["log_q"],
            "complexity": r["complexity"], "n_train": r["n_train"], "n_test": r["n_test"],
            "model": {"kind": "gp", "file": r["model_file"], "index": r["model_index"], "inverted": e.inverted,
                      "fitted_as": [r["part_a"], r["part_b"]]},
        })
    doc: dict[str, Any] = {
        "root": tree.root, "layer": tree.layer, "joints": fit_info["joints"], "valid": True,
        "thresholds": {"theta_t_m": fit_info["theta_t_m"], "theta_r_rad": fit_info["theta_r_rad"]},
        "edges": edges, "structure": describe(tree), "end_effector": end_effector,
        "joint_ranges": fit_info.get("joint_ranges"),
    }
    return doc


def schema_from_candidates(cs: CandidateSet, ds: Dataset, directory: Path) -> BodySchema:
    """The body schema of freshly fitted candidates, without the stage's files: the models are
    written into `directory` (the schema loads them from there). Raises `NoValidTreeError`."""
    tree = select_tree(candidates_from_rows(cs.rows), list(ds.parts), root=CAMERA, theta_t=cs.theta_t,
                       theta_r=cs.theta_r)
    rows = write_candidates(directory, cs)
    doc = schema_document(tree, rows, {"joints": list(ds.joints), "theta_t_m": cs.theta_t, "theta_r_rad": cs.theta_r,
                                       "joint_ranges": joint_ranges(ds)}, end_effector=None)
    return BodySchema.from_document(doc, directory)


def run_select(model_dir: Path, *, root: str = CAMERA, end_effector: str | None = None) -> dict[str, Any]:
    cands, rows, fit_info = read_candidates(model_dir)
    parts = fit_info["parts"]
    tree = select_tree(cands, parts, root=root, theta_t=fit_info["theta_t_m"], theta_r=fit_info["theta_r_rad"])
    doc = schema_document(tree, rows, fit_info, end_effector=end_effector)
    schema = BodySchema.from_document(doc, model_dir)
    if end_effector is not None and end_effector not in schema.parts:
        raise InputFileError(f"--part {end_effector!r} is not a body part ({', '.join(schema.parts)})")
    doc["end_effector"] = schema.end_effector
    doc["diagnostics"] = fit_info.get("diagnostics", {})
    doc["provenance"] = {"version": __version__, "stage": "select", "input": str(model_dir / "candidates.parquet"),
                         "fit_provenance": fit_info.get("provenance", {}),
                         "params": {"root": root, "end_effector": end_effector}}
    T.write_json(model_dir / "schema.json", doc)
    return doc
