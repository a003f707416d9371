"""Stage `fit`: every candidate local model (paper section 3.1), learned from the extract tables.

Body parts are the observed parts plus the camera, a virtual part `camera_optical` with the
identity pose at every step. Candidates are the unordered pairs {a, b} (fitted as Z_a->b with a
before b in part order) times the action subsets of the excited joints up to a maximum
complexity. All pairs of one action subset are fitted together by `pipeline.gp.fit_batch`.
Steps are split into training and held-out steps; validity and quality come from the held-out
errors.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from . import __version__, gp
from . import logs as L
from . import tables as T
from .errors import BodySchemaError, ConfigError, InputFileError
from .models import save_batch
from .transforms import invert, matrix_from_pose

CAMERA = L.CAMERA_FRAME


@dataclass(frozen=True)
class FitParams:
    max_complexity: int = 2
    theta_t: float = 0.150  # metres
    theta_r_deg: float = 45.0
    theta_auto: bool = False  # estimate the thresholds as 3 sigma from the data
    test_every: int = 5  # every k-th step is held out
    first_steps: int | None = None  # learn from the first N steps only (e.g. the healthy block of a log)
    min_samples: int = 4  # training samples a candidate needs to be valid
    excite_threshold: float = 1e-6  # a joint whose command spans less (rad) was never excited

    def __post_init__(self) -> None:
        if self.max_complexity < 0:
            raise ConfigError(f"max_complexity must be >= 0, got {self.max_complexity}")
        if self.theta_t <= 0 or self.theta_r_deg <= 0:
            raise ConfigError("thresholds theta_t and theta_r_deg must be positive")
        if self.test_every < 2:
            raise ConfigError(f"test_every must be >= 2, got {self.test_every}")

    @property
    def theta_r(self) -> float:
        return math.radians(self.theta_r_deg)


@dataclass(frozen=True)
class Dataset:
    """Observations aligned on steps: ``poses[p, k]`` is cam_from_part of part p at step k."""

    steps: np.ndarray  # (n,) int64
    joints: tuple[str, ...]
    actions: np.ndarray  # (n, J) requested angles, rad
    parts: tuple[str, ...]  # camera first, then the log's part order
    poses: np.ndarray  # (P, n, 4, 4), NaN where unseen
    seen: np.ndarray  # (P, n) bool

    def part_index(self, name: str) -> int:
        return self.parts.index(name)


def dataset_from_tables(observations: pa.Table, actions: pa.Table, part_order: list[str] | None = None) -> Dataset:
    act = actions.to_pandas()
    joints = tuple(c for c in act.columns if c not in ("step", "t_ns"))
    if not joints:
        raise BodySchemaError("the actions table has no joint columns")
    steps = act["step"].to_numpy(np.int64)
    if len(np.unique(steps)) != len(steps):
        raise BodySchemaError("the actions table has repeated steps")
    obs = observations.to_pandas()
    seen_parts = list(dict.fromkeys(obs["part"].tolist()))
    order = [p for p in (part_order or []) if p in seen_parts] + [p for p in seen_parts if p not in (part_order or [])]
    if CAMERA in order:
        order.remove(CAMERA)
    parts = (CAMERA, *order)
    index = {s: i for i, s in enumerate(steps)}
    n = len(steps)
    poses = np.full((len(parts), n, 4, 4), np.nan)
    poses[0] = np.eye(4)
    seen = np.zeros((len(parts), n), dtype=bool)
    seen[0] = True
    rows = obs["step"].map(index)
    if rows.isna().any():
        missing = obs.loc[rows.isna(), "step"].iloc[0]
        raise BodySchemaError(f"observation at step {missing} has no row in the actions table")
    t = obs[["tx", "ty", "tz"]].to_numpy(np.float64)
    q = obs[["qx", "qy", "qz", "qw"]].to_numpy(np.float64)
    mats = matrix_from_pose(t, q).reshape(-1, 4, 4)
    pidx = obs["part"].map({p: i for i, p in enumerate(parts)}).to_numpy()
    r = rows.to_numpy(np.int64)
    poses[pidx, r] = mats
    seen[pidx, r] = True
    return Dataset(steps, joints, act[list(joints)].to_numpy(np.float64), parts, poses, seen)


def joint_ranges(ds: Dataset) -> dict[str, list[float]]:
    """The range of each requested angle in the data (rad): where the local models are trained."""
    return {j: [float(ds.actions[:, k].min()), float(ds.actions[:, k].max())] for k, j in enumerate(ds.joints)}


def first_steps(ds: Dataset, n: int) -> Dataset:
    """The dataset restricted to its first `n` steps."""
    if n < 1:
        raise ConfigError(f"first_steps must be at least 1, got {n}")
    return Dataset(ds.steps[:n], ds.joints, ds.actions[:n], ds.parts, ds.poses[:, :n], ds.seen[:, :n])


@dataclass
class CandidateSet:
    """The fitted candidates of one dataset: a table row per candidate and the models per subset."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    fits: dict[tuple[str, ...], tuple[gp.BatchFit, list[tuple[str, str]]]] = field(default_factory=dict)
    excited: tuple[str, ...] = ()
    not_excited: tuple[str, ...] = ()
    rare_parts: dict[str, int] = field(default_factory=dict)
    theta_t: float = 0.0
    theta_r: float = 0.0
    sigma_estimate: dict[str, float] | None = None
    n_train: int = 0
    n_test: int = 0


def split_steps(n: int, test_every: int) -> np.ndarray:
    """``(n,)`` bool, True for held-out steps (every `test_every`-th)."""
    return (np.arange(n) % test_every) == test_every - 1


def pair_vectors(ds: Dataset, pairs: list[tuple[int, int]], rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Z_a->b = Y_a^-1 Y_b as 12-vectors ``(m, len(rows), 12)`` and where both were seen ``(m, len(rows))``."""
    a = np.array([p[0] for p in pairs])
    b = np.array([p[1] for p in pairs])
    mask = ds.seen[a][:, rows] & ds.seen[b][:, rows]
    ya = np.where(mask[..., None, None], ds.poses[a][:, rows], np.eye(4))
    yb = np.where(mask[..., None, None], ds.poses[b][:, rows], np.eye(4))
    z = invert(ya) @ yb
    return gp.vector_from_transform(z), mask


def fit_candidates(ds: Dataset, params: FitParams, *, grid: gp.GPGrid | None = None,
                   rows: tuple[np.ndarray, np.ndarray] | None = None) -> CandidateSet:
    """Fit and evaluate every candidate; `rows` gives explicit (train, test) step indices
    (default: every `params.test_every`-th step is held out)."""
    n = len(ds.steps)
    if rows is None:
        test = split_steps(n, params.test_every)
        train_rows, test_rows = np.flatnonzero(~test), np.flatnonzero(test)
    else:
        train_rows, test_rows = (np.asarray(r, dtype=np.intp) for r in rows)
    span = np.ptp(ds.actions, axis=0) if n else np.zeros(len(ds.joints))
    excited = tuple(j for j, s in zip(ds.joints, span) if s > params.excite_threshold)
    out = CandidateSet(excited=excited, not_excited=tuple(j for j in ds.joints if j not in excited),
                       n_train=len(train_rows), n_test=len(test_rows))
    counts = ds.seen[:, train_rows].sum(axis=1)
    out.rare_parts = {p: int(c) for p, c in zip(ds.parts, counts) if c < params.min_samples}
    all_pairs = [(i, j) for i in range(len(ds.parts)) for j in range(i + 1, len(ds.parts))]
    y_train, m_train = pair_vectors(ds, all_pairs, train_rows)
    y_test, m_test = pair_vectors(ds, all_pairs, test_rows)
    usable = m_train.sum(axis=1) >= 2
    pairs = [p for p, u in zip(all_pairs, usable) if u]
    y_train, m_train, y_test, m_test = y_train[usable], m_train[usable], y_test[usable], m_test[usable]
    joint_col = {j: k for k, j in enumerate(ds.joints)}
    subsets = [s for c in range(min(params.max_complexity, len(excited)) + 1) for s in itertools.combinations(excited, c)]
    raw: list[tuple[tuple[str, ...], int, gp.HeldOutErrors, np.ndarray]] = []
    for subset in subsets:
        cols = [joint_col[j] for j in subset]
        x_train = ds.actions[train_rows][:, cols]
        x_test = ds.actions[test_rows][:, cols]
        fit = gp.fit_batch(x_train, y_train, mask=m_train, grid=grid)
        errors = gp.evaluate(fit, x_test, y_test, mask=m_test)
        out.fits[subset] = (fit, [(ds.parts[a], ds.parts[b]) for a, b in pairs])
        raw.append((subset, len(cols), errors, fit.n_rows))
    theta_t, theta_r = params.theta_t, params.theta_r
    auto_t, auto_r, out.sigma_estimate = _auto_thresholds(raw, pairs, ds.parts)
    if params.theta_auto:
        theta_t, theta_r = auto_t, auto_r
    out.theta_t, out.theta_r = theta_t, theta_r
    for subset, complexity, errors, n_rows in raw:
        valid = errors.is_valid(max_translation=theta_t, max_rotation=theta_r) & (n_rows >= params.min_samples)
        for k, (a, b) in enumerate(pairs):
            eq6 = float(errors.eq6[k])
            log_q = math.log(1.0 / eq6) - complexity * math.log(1.0 / theta_t) if eq6 > 0 else math.inf
            out.rows.append({
                "part_a": ds.parts[a], "part_b": ds.parts[b], "actions": list(subset), "complexity": complexity,
                "n_train": int(n_rows[k]), "n_test": int(errors.n_samples[k]),
                "error_t": float(errors.translation[k]), "error_r": float(errors.rotation[k]), "error_eq6": eq6,
                "valid": bool(valid[k]), "log_q": log_q, "model_subset": ",".join(subset), "model_index": k,
            })
    return out


def _auto_thresholds(raw: list[tuple[tuple[str, ...], int, gp.HeldOutErrors, np.ndarray]], pairs: list[tuple[int, int]],
                     parts: tuple[str, ...]) -> tuple[float, float, dict[str, float]]:
    """theta = 3 sigma, with sigma from the best model of every part.

    Whatever else is true, the best candidate of each part explains its motion, so its held-out
    error is the observation noise of the relative pose; sigma is taken from the noisiest part.
    The held-out translational error is the mean norm of a 3D Gaussian error: 1.596 sigma per axis,
    i.e. 0.921 of the 3D RMS. A relative pose of two observed parts carries sqrt(2) times the noise
    of one; theta is 3 sigma of one observation (the paper's sensor model), sigma as a 3D RMS.
    """
    best_t = np.full(len(parts), np.inf)
    best_r = np.full(len(parts), np.inf)
    for _, _, errors, _ in raw:
        for k, (a, b) in enumerate(pairs):
            for p in (a, b):
                if np.isfinite(errors.translation[k]):
                    best_t[p] = min(best_t[p], errors.translation[k])
                    best_r[p] = min(best_r[p], errors.rotation[k])
    finite = np.isfinite(best_t[1:])
    if not finite.any():
        raise BodySchemaError("cannot estimate the observation noise: no candidate has held-out samples")
    # the worst part's best model: noise differs between parts (marker size, distance, how a single
    # marker is seen), and one global threshold must admit every part's true model
    mean_t = float(np.max(best_t[1:][finite]))
    mean_r = float(np.max(best_r[1:][finite]))
    # relative poses carry the noise of two observations: the sensor's own sigma is sqrt(2) smaller
    sigma_t = mean_t / 0.921 / math.sqrt(2)
    sigma_r = mean_r / 0.921 / math.sqrt(2)
    return 3 * sigma_t, 3 * sigma_r, {"translation_rms_3d_m": sigma_t, "rotation_rms_3d_rad": sigma_r,
                                      "mean_best_error_t_m": mean_t, "mean_best_error_r_rad": mean_r}


# --- the stage: tables in, candidates and models out -------------------------------------------
CANDIDATES = pa.schema([
    ("part_a", pa.string()), ("part_b", pa.string()), ("actions", pa.list_(pa.string())),
    ("complexity", pa.int32()), ("n_train", pa.int32()), ("n_test", pa.int32()),
    ("error_t", pa.float64()), ("error_r", pa.float64()), ("error_eq6", pa.float64()),
    ("valid", pa.bool_()), ("log_q", pa.float64()), ("model_file", pa.string()), ("model_index", pa.int32()),
])


def read_extracted(directory: Any) -> tuple[Dataset, dict[str, Any]]:
    """The extract stage's tables (and its summary, for the part order and provenance)."""
    d = Path(directory)
    if not d.is_dir():
        raise InputFileError(f"{d}: no such directory; run `pipeline extract LOG -o {d}` first")
    obs = T.read_table(d / "observations.parquet", T.OBSERVATIONS)
    act_path = d / "actions.parquet"
    actions = T.read_table(act_path, T.actions_schema([]))
    summary_path = d / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    if obs.num_rows == 0:
        raise InputFileError(f"{d / 'observations.parquet'} has no observations")
    seen = set(obs.column("part").to_pylist())
    never = [p for p in summary.get("parts", []) if p not in seen]
    if never:
        raise InputFileError(f"{d}: body part {never[0]} is never observed; record a log in which it is visible "
                             "(or leave it out of the fiducial layout)")
    return dataset_from_tables(obs, actions, summary.get("parts")), summary


def write_candidates(out_dir: Any, cs: CandidateSet) -> list[dict[str, Any]]:
    """Write the models (one npz per action subset) and candidates.parquet; returns the table's rows."""
    out = Path(out_dir)
    files = {}
    for k, (subset, (fit, pairs)) in enumerate(sorted(cs.fits.items(), key=lambda kv: (len(kv[0]), kv[0]))):
        name = f"models/subset_{k:03d}.npz"
        save_batch(out / name, fit, actions=subset, pairs=pairs)
        files[",".join(subset)] = name
    rows = [dict(r, model_file=files[r["model_subset"]]) for r in cs.rows]
    table = pa.table({f.name: pa.array([r[f.name] for r in rows], type=f.type) for f in CANDIDATES}, schema=CANDIDATES)
    T.write_table(out / "candidates.parquet", table, CANDIDATES)
    return rows


def run_fit(extract_dir: Any, out_dir: Any, params: FitParams) -> dict[str, Any]:
    """Fit every candidate of an extraction into `out_dir`; returns the machine summary."""
    d = Path(extract_dir)
    ds, summary = read_extracted(d)
    if params.first_steps is not None:
        ds = first_steps(ds, params.first_steps)
    if len(ds.steps) < 2 * params.test_every:
        raise InputFileError(f"{d}: {len(ds.steps)} steps are too few to fit; need at least {2 * params.test_every} "
                             f"(with test_every={params.test_every}) and many more for a useful model")
    never = [p for p in ds.parts if not ds.seen[ds.part_index(p)].any()]
    if never:
        raise InputFileError(f"{d}: body part {never[0]} is never observed")
    t0 = time.perf_counter()
    cs = fit_candidates(ds, params)
    seconds = time.perf_counter() - t0
    if cs.rare_parts:
        part, n = next(iter(cs.rare_parts.items()))
        raise InputFileError(f"{d}: body part {part} is seen in only {n} training steps; a local model needs at least "
                             f"{params.min_samples} (min_samples): record longer or remove the part")
    out = Path(out_dir)
    write_candidates(out, cs)
    digest = hashlib.sha256()
    for name in ("observations.parquet", "actions.parquet"):
        digest.update((d / name).read_bytes())
    info: dict[str, Any] = {
        "provenance": {"version": __version__, "stage": "fit", "input": str(d), "input_sha256": digest.hexdigest(),
                       "log_sha256": summary.get("provenance", {}).get("input_sha256"), "params": asdict(params)},
        "parts": list(ds.parts), "joints": list(ds.joints), "joint_ranges": joint_ranges(ds),
        "theta_t_m": cs.theta_t, "theta_r_rad": cs.theta_r, "theta_source": "auto" if params.theta_auto else "params",
        "noise_estimate": cs.sigma_estimate,
        "n_steps": len(ds.steps), "n_train": cs.n_train, "n_test": cs.n_test,
        "n_candidates": len(cs.rows), "n_valid": int(sum(r["valid"] for r in cs.rows)),
        "fit_seconds": seconds,
        "diagnostics": {"joints_not_excited": list(cs.not_excited),
                        "visibility": {p: float(ds.seen[i].mean()) for i, p in enumerate(ds.parts)}},
    }
    T.write_json(out / "fit.json", info)
    return info
