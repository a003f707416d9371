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
from pipeline.learn import kinematic as kin
from pipeline.learn.candidates import CandidateSet
from pipeline.learn.schema import BodySchema, LearnedModels, kind_of

CANDIDATES_FILE = "candidates.parquet"
FIT_FILE = "fit.json"
SCHEMA_FILE = "schema.json"
MODELS_DIR = "models"
REFINED_DIR = "refined"  # the refined models select writes
FILES = (CANDIDATES_FILE, FIT_FILE, SCHEMA_FILE, MODELS_DIR, REFINED_DIR)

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


def save_kinematic(path: Path, fit: kin.KinematicFit | kin.CorrectedFit, *, actions: tuple[str, ...],
                   pairs: list[tuple[str, str]]) -> None:
    """One action subset's kinematic (or corrected) models in one ``.npz``: the kinematic arrays
    (`pipeline.learn.kinematic.to_arrays`) under ``kin.``, a correction's GP arrays under ``gp.``."""
    base = fit.kinematic if isinstance(fit, kin.CorrectedFit) else fit
    arrays: dict[str, Any] = {f"kin.{k}": v for k, v in kin.to_arrays(base).items()}
    kind = "kinematic"
    if isinstance(fit, kin.CorrectedFit):
        kind = "corrected"
        g = fit.correction
        arrays.update({f"gp.{name}": getattr(g, name) for name in _ARRAYS})
        arrays["gp.grid_length_scales"] = np.array(g.grid.length_scales)
        arrays["gp.grid_noise_ratios"] = np.array(g.grid.noise_ratios)
    arrays["meta"] = np.array(json.dumps({"kind": kind, "actions": list(actions), "pairs": [list(p) for p in pairs]}))

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)

    atomic_write(path, write)


def _gp_from(arrays: Any, prefix: str = "") -> gp.BatchFit:
    values = {name: np.asarray(arrays[prefix + name], dtype=np.float64 if name != "mask" else bool) for name in _ARRAYS}
    grid = gp.GPGrid(tuple(arrays[prefix + "grid_length_scales"].tolist()),
                     tuple(arrays[prefix + "grid_noise_ratios"].tolist()))
    m = values["mask"].shape[0]
    fit = gp.BatchFit(**values, lml_grid=np.zeros((m, 0, 0)), grid=grid)
    n = fit.inputs.shape[0]
    if fit.inputs.ndim != 2 or fit.weights.shape != (m, n, 12) or fit.mask.shape != (m, n):
        raise ValueError("array shapes do not agree")
    return fit


def load_model_file(path: Path) -> tuple[LearnedModels, tuple[str, ...], list[tuple[str, str]]]:
    """The models of a file written by `save_batch` or `save_kinematic`, their actions and pairs; a
    damaged or foreign file is one `InputFileError` line."""
    if not Path(path).exists():
        raise InputFileError(f"{path}: no such model file")
    regular_file(path, "model file")
    try:
        with zipfile.ZipFile(path) as z:
            if sum(i.file_size for i in z.infolist()) > MAX_BATCH_BYTES:
                raise InputFileError(f"{path} decompresses to more than {MAX_BATCH_BYTES >> 30} GB: not a model file")
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        meta = json.loads(str(arrays["meta"]))
        actions = tuple(str(a) for a in meta["actions"])
        pairs = [(str(p[0]), str(p[1])) for p in meta["pairs"]]
        kind = meta.get("kind", "gp")
        fit: LearnedModels
        if kind == "gp":
            fit = _gp_from(arrays)
            if fit.inputs.shape[1] != len(actions):
                raise ValueError("the inputs do not match the actions")
        else:
            base = kin.from_arrays({k[4:]: v for k, v in arrays.items() if k.startswith("kin.")})
            if base.n_actions != len(actions):
                raise ValueError("the models do not match the actions")
            fit = base if kind == "kinematic" else kin.CorrectedFit(base, _gp_from(arrays, "gp."))
        if fit.n_models != len(pairs):
            raise ValueError("the models do not match the pairs")
    except InputFileError:
        raise
    except (OSError, KeyError, ValueError, TypeError, IndexError, zipfile.BadZipFile, json.JSONDecodeError,
            BodySchemaError) as exc:
        raise InputFileError(f"{path} is not a model file written by `pipeline fit` ({exc})") from None
    return fit, actions, pairs


def load_batch(path: Path) -> tuple[gp.BatchFit, tuple[str, ...], list[tuple[str, str]]]:
    """A GP batch written by `save_batch`."""
    fit, actions, pairs = load_model_file(path)
    if not isinstance(fit, gp.BatchFit):
        raise InputFileError(f"{path} holds {kind_of(fit).value} models, not Gaussian processes")
    return fit, actions, pairs


def write_candidates(out_dir: Path, cs: CandidateSet) -> list[dict[str, Any]]:
    """Write the models (one npz per action subset and kind) and candidates.parquet; returns the
    table's rows."""
    out = Path(out_dir)
    files: dict[tuple[str, str], str] = {}
    order = sorted(set(cs.fits) | set(cs.kinematic), key=lambda s: (len(s), s))
    for k, subset in enumerate(order):
        key = ",".join(subset)
        if subset in cs.fits:
            fit, pairs = cs.fits[subset]
            files[("gp", key)] = name = f"{MODELS_DIR}/subset_{k:03d}.npz"
            save_batch(out / name, fit, actions=subset, pairs=pairs)
        if subset in cs.kinematic:
            files[("kinematic", key)] = name = f"{MODELS_DIR}/kinematic_{k:03d}.npz"
            save_kinematic(out / name, cs.kinematic[subset], actions=subset, pairs=cs.pairs)
        if subset in cs.corrected:
            files[("corrected", key)] = name = f"{MODELS_DIR}/corrected_{k:03d}.npz"
            save_kinematic(out / name, cs.corrected[subset], actions=subset, pairs=cs.pairs)
    rows = []
    for r in cs.rows:
        # the kinds that made a usable model with held-out errors (NaN would make equal tables unequal;
        # a translation-only model has no rotation error: NaN there)
        alts = {k: v for k, v in r.get("alternatives", {}).items()
                if np.isfinite(v[0]) and (np.isfinite(v[1]) or r.get("translation_only"))}
        rows.append(dict(r, kind=r.get("kind", "gp"), model_file=files[(r.get("kind", "gp"), r["model_subset"])],
                         alt_kinds=list(alts), alt_error_t=[v[0] for v in alts.values()],
                         alt_error_r=[v[1] for v in alts.values()]))
    table = pa.table({f.name: pa.array([r[f.name] for r in rows], type=f.type) for f in C.CANDIDATES},
                     schema=C.CANDIDATES)
    write_table(out / CANDIDATES_FILE, table, C.CANDIDATES)
    return rows


def read_candidate_rows(model_dir: Path) -> list[dict[str, Any]]:
    path = Path(model_dir) / CANDIDATES_FILE
    if not path.exists():
        raise InputFileError(f"{model_dir} holds no {CANDIDATES_FILE}; run `pipeline fit EXTRACT_DIR -o {model_dir}` "
                             "first")
    rows = read_table(path, C.CANDIDATES_REQUIRED).to_pylist()
    for k, r in enumerate(rows):
        if any(r[c] is None for c in ("part_a", "part_b", "actions", "valid", "model_file", "model_index")):
            raise InputFileError(f"{path}: row {k} has a null where a value is required")
        try:
            C.check_relative_file(r["model_file"])
        except ValueError as exc:
            raise InputFileError(f"{path}: row {k}: {exc}") from None
        errors = [r[c] for c in ("error_t", "error_r")]
        r["translation_only"] = bool(r.get("translation_only") or False)
        checked = errors[:1] if r["translation_only"] else errors
        if r["valid"] and not all(e is not None and math.isfinite(e) and e >= 0 for e in checked):
            raise InputFileError(f"{path}: row {k} ({r['part_a']}-{r['part_b']}) is valid but its errors are not "
                                 f"finite non-negative numbers ({errors[0]}, {errors[1]})")
        if r["model_index"] < 0 or (r["complexity"] is not None and r["complexity"] != len(r["actions"])):
            raise InputFileError(f"{path}: row {k}: model_index {r['model_index']} or complexity {r['complexity']} "
                                 f"does not fit its {len(r['actions'])} actions")
    return rows


def content_digest(path: Path) -> str:
    """sha256 of a set's file: of a model file's arrays (an ``.npz`` records when it was zipped, so its
    bytes differ between two runs that wrote the same models), of any other file's bytes."""
    import hashlib

    from pipeline.io.files import file_digest

    path = Path(path)
    if path.suffix != ".npz":
        return file_digest(path)
    h = hashlib.sha256()
    try:
        with np.load(regular_file(path, "model file"), allow_pickle=False) as z:
            for name in sorted(z.files):
                a = z[name]
                h.update(f"{name}:{a.dtype}:{a.shape};".encode())
                h.update(np.ascontiguousarray(a).tobytes())
    except (OSError, ValueError, zipfile.BadZipFile, EOFError):
        raise InputFileError(f"{path} is not a model file written by `pipeline fit` (not a readable .npz)") from None
    return h.hexdigest()


def set_digests(directory: Path, names: Iterable[str]) -> dict[str, str]:
    return {n: content_digest(Path(directory) / n) for n in names}


def check_set(directory: Path, recorded: dict[str, str], document: str, writer: str) -> None:
    """That the files a document records are there with the content it recorded: a set mixed by a
    run killed mid-way (by an older version) or by copying is one line naming what does not belong."""
    if not recorded:
        return
    d = Path(directory)
    missing = sorted(n for n in recorded if not (d / n).is_file())
    changed = sorted(n for n, h in recorded.items() if n not in missing and content_digest(d / n) != h)
    if missing or changed:
        what = [f"missing {', '.join(missing[:3])}" if missing else "", f"{', '.join(changed[:3])} changed"
                if changed else ""]
        raise InputFileError(f"{d}: an incomplete or mixed set ({'; '.join(w for w in what if w)} since {writer} "
                             f"wrote its {document}); run {writer} again")


def read_fit_info(model_dir: Path) -> C.FitInfo:
    info = read_document(Path(model_dir) / FIT_FILE, C.FitInfo,
                         missing=f"{model_dir} has no {FIT_FILE}; run `pipeline fit` into it first")
    check_set(Path(model_dir), info.files, FIT_FILE, "`pipeline fit`")
    return info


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


def load_batches(directory: Path, files: Iterable[str]) -> dict[str, tuple[LearnedModels, tuple[str, ...]]]:
    """The model files named (relative to `directory`, which they must not leave), by name."""
    out = {}
    for name in dict.fromkeys(files):
        fit, actions, _ = load_model_file(model_path(directory, name))
        out[name] = (fit, actions)
    return out


def load_candidate_fits(model_dir: Path, rows: list[dict[str, Any]]) -> dict[str, LearnedModels]:
    """The fits a candidate table's rows name, by file name (relative to `model_dir`)."""
    return {name: fit for name, (fit, _) in load_batches(model_dir, (r["model_file"] for r in rows)).items()}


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
    check_set(d, doc.files, SCHEMA_FILE, "`pipeline select`")
    files = [e.model.file for e in doc.edges if isinstance(e.model, C.ModelRef)]
    try:
        return BodySchema.from_document(doc, load_batches(d, files))
    except BodySchemaError as exc:
        if isinstance(exc, InputFileError):
            raise
        raise InputFileError(f"{d / SCHEMA_FILE}: {exc}") from None
