"""A model directory: the candidates (``candidates.parquet``, ``fit.json``), the fitted local models
(``models/*.npz``: arrays, never pickle) and the body schema (``schema.json``).

`load_schema` is how a user gets a `BodySchema` from a directory written by `pipeline select` or
`pipeline analytic` (or a monitor state's current tree, `pipeline.io.state.load_monitor`).
"""
from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.errors import BodySchemaError, InputFileError
from pipeline.io import contracts as C
from pipeline.io.files import atomic_write, read_document, read_table, regular_file, write_table
from pipeline.learn import gp
from pipeline.learn.candidates import CandidateSet
from pipeline.learn.schema import BodySchema

CANDIDATES_FILE = "candidates.parquet"
FIT_FILE = "fit.json"
SCHEMA_FILE = "schema.json"
MODELS_DIR = "models"
FILES = (CANDIDATES_FILE, FIT_FILE, SCHEMA_FILE, MODELS_DIR)

_ARRAYS = ("inputs", "mask", "target_mean", "weights", "length_scale", "noise_ratio", "amplitude", "noise_variance",
           "log_marginal_likelihood")
#: a model batch is at most this big on disk and when decompressed (a 7-DOF arm at 400 steps: ~10 MB)
MAX_BATCH_BYTES = 2 << 30


def save_batch(path: Path, fit: gp.BatchFit, *, actions: tuple[str, ...], pairs: list[tuple[str, str]]) -> None:
    """One action subset's models in one ``.npz`` (written atomically)."""
    arrays: dict[str, Any] = {name: getattr(fit, name) for name in _ARRAYS}
    arrays["grid_length_scales"] = np.array(fit.grid.length_scales)
    arrays["grid_noise_ratios"] = np.array(fit.grid.noise_ratios)
    arrays["meta"] = np.array(json.dumps({"actions": list(actions), "pairs": [list(p) for p in pairs]}))

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)

    atomic_write(path, write)


def load_batch(path: Path) -> tuple[gp.BatchFit, tuple[str, ...], list[tuple[str, str]]]:
    """A batch written by `save_batch`; a damaged or foreign file is one `InputFileError` line."""
    if not Path(path).exists():
        raise InputFileError(f"{path}: no such model file")
    regular_file(path, "model file")
    try:
        with zipfile.ZipFile(path) as z:
            if sum(i.file_size for i in z.infolist()) > MAX_BATCH_BYTES:
                raise InputFileError(f"{path} decompresses to more than {MAX_BATCH_BYTES >> 30} GB: not a model file")
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: np.asarray(data[name], dtype=np.float64 if name != "mask" else bool) for name in _ARRAYS}
            grid = gp.GPGrid(tuple(data["grid_length_scales"].tolist()), tuple(data["grid_noise_ratios"].tolist()))
            meta = json.loads(str(data["meta"]))
        actions = tuple(str(a) for a in meta["actions"])
        pairs = [(str(p[0]), str(p[1])) for p in meta["pairs"]]
        m = arrays["mask"].shape[0]
        fit = gp.BatchFit(**arrays, lml_grid=np.zeros((m, 0, 0)), grid=grid)
        n = fit.inputs.shape[0]
        if fit.inputs.ndim != 2 or fit.inputs.shape[1] != len(actions) or fit.weights.shape != (m, n, 12) \
                or fit.mask.shape != (m, n) or len(pairs) != m:
            raise ValueError("array shapes do not agree")
    except InputFileError:
        raise
    except (OSError, KeyError, ValueError, TypeError, IndexError, zipfile.BadZipFile, json.JSONDecodeError,
            BodySchemaError) as exc:
        raise InputFileError(f"{path} is not a model file written by `pipeline fit` ({exc})") from None
    return fit, actions, pairs


def write_candidates(out_dir: Path, cs: CandidateSet) -> list[dict[str, Any]]:
    """Write the models (one npz per action subset) and candidates.parquet; returns the table's rows."""
    out = Path(out_dir)
    files = {}
    for k, (subset, (fit, pairs)) in enumerate(sorted(cs.fits.items(), key=lambda kv: (len(kv[0]), kv[0]))):
        name = f"{MODELS_DIR}/subset_{k:03d}.npz"
        save_batch(out / name, fit, actions=subset, pairs=pairs)
        files[",".join(subset)] = name
    rows = [dict(r, model_file=files[r["model_subset"]]) for r in cs.rows]
    table = pa.table({f.name: pa.array([r[f.name] for r in rows], type=f.type) for f in C.CANDIDATES},
                     schema=C.CANDIDATES)
    write_table(out / CANDIDATES_FILE, table, C.CANDIDATES)
    return rows


def read_candidate_rows(model_dir: Path) -> list[dict[str, Any]]:
    path = Path(model_dir) / CANDIDATES_FILE
    if not path.exists():
        raise InputFileError(f"{model_dir} holds no {CANDIDATES_FILE}; run `pipeline fit EXTRACT_DIR -o {model_dir}` "
                             "first")
    rows = read_table(path, C.CANDIDATES).to_pylist()
    for k, r in enumerate(rows):
        if any(r[c] is None for c in ("part_a", "part_b", "actions", "valid", "model_file", "model_index")):
            raise InputFileError(f"{path}: row {k} has a null where a value is required")
        try:
            C.check_relative_file(r["model_file"])
        except ValueError as exc:
            raise InputFileError(f"{path}: row {k}: {exc}") from None
        errors = [r[c] for c in ("error_t", "error_r")]
        if r["valid"] and not all(e is not None and math.isfinite(e) and e >= 0 for e in errors):
            raise InputFileError(f"{path}: row {k} ({r['part_a']}-{r['part_b']}) is valid but its errors are not "
                                 f"finite non-negative numbers ({errors[0]}, {errors[1]})")
        if r["model_index"] < 0 or (r["complexity"] is not None and r["complexity"] != len(r["actions"])):
            raise InputFileError(f"{path}: row {k}: model_index {r['model_index']} or complexity {r['complexity']} "
                                 f"does not fit its {len(r['actions'])} actions")
    return rows


def read_fit_info(model_dir: Path) -> C.FitInfo:
    return read_document(Path(model_dir) / FIT_FILE, C.FitInfo,
                         missing=f"{model_dir} has no {FIT_FILE}; run `pipeline fit` into it first")


def model_path(directory: Path, name: str) -> Path:
    """The model file `name` of a document in `directory`; an `InputFileError` if it would leave the
    directory (``..``, an absolute name, or a symbolic link out of it): nothing outside is read."""
    try:
        C.check_relative_file(name)
    except ValueError as exc:
        raise InputFileError(f"{directory}: {exc}") from None
    root = Path(directory).resolve()
    path = (root / name).resolve()
    if root not in path.parents:
        raise InputFileError(f"{directory}: model file {name} lies outside the directory")
    return path


def load_batches(directory: Path, files: Iterable[str]) -> dict[str, tuple[gp.BatchFit, tuple[str, ...]]]:
    """The model batches named (relative to `directory`, which they must not leave)."""
    out = {}
    for name in dict.fromkeys(files):
        fit, actions, _ = load_batch(model_path(directory, name))
        out[name] = (fit, actions)
    return out


def load_candidate_fits(model_dir: Path, rows: list[dict[str, Any]]
                        ) -> dict[tuple[str, ...], tuple[gp.BatchFit, list[tuple[str, str]]]]:
    """The fits of a candidate table by action subset (as `CandidateSet.fits`)."""
    out = {}
    for name in dict.fromkeys(r["model_file"] for r in rows):
        fit, actions, pairs = load_batch(model_path(model_dir, name))
        out[actions] = (fit, pairs)
    return out


def read_schema_document(directory: Path) -> C.SchemaDoc:
    d = Path(directory)
    return read_document(d / SCHEMA_FILE, C.SchemaDoc,
                         missing=f"{d} has no {SCHEMA_FILE}; run `pipeline select {d}` first")


def load_schema(directory: Path) -> BodySchema:
    """The body schema in `directory` (``schema.json`` and the model files it names)."""
    d = Path(directory)
    if not d.is_dir():
        raise InputFileError(f"{d}: no such directory; expected a schema (pipeline select, pipeline analytic)")
    doc = read_schema_document(d)
    files = [e.model.file for e in doc.edges if isinstance(e.model, C.GPModelRef)]
    try:
        return BodySchema.from_document(doc, load_batches(d, files))
    except BodySchemaError as exc:
        if isinstance(exc, InputFileError):
            raise
        raise InputFileError(f"{d / SCHEMA_FILE}: {exc}") from None
