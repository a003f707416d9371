"""The learning data: observed poses of every body part aligned on the steps, with the actions.

Body parts are the observed parts plus the camera, a virtual part ``camera_optical`` whose pose is
the identity at every step (`CAMERA`). A part observed as positions only (an all-NaN quaternion in
any of its rows: a motion-capture marker, a point) is a position-only part: its rotation is NaN at
every step and only its origin is learned from (`pair_transforms`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.errors import BodySchemaError, ConfigError
from pipeline.transforms import (
    CAMERA_FRAME,
    MAX_POSE_DISTANCE_M,
    invert,
    matrix_from_pose,
    vector_from_transform,
)

CAMERA = CAMERA_FRAME


@dataclass(frozen=True)
class Dataset:
    """Observations aligned on steps: ``poses[p, k]`` is cam_from_part of part p at step k."""

    steps: np.ndarray  # (n,) int64
    joints: tuple[str, ...]
    actions: np.ndarray  # (n, J) requested angles, rad
    parts: tuple[str, ...]  # camera first, then the log's part order
    poses: np.ndarray  # (P, n, 4, 4), NaN where unseen
    seen: np.ndarray  # (P, n) bool
    #: (P, n, 2) 1-sigma uncertainty of each observation, position (m) and orientation (rad); NaN where
    #: unknown (the camera's own "observation" is exact: 0); None: unknown everywhere
    sigma: np.ndarray | None = None
    #: (P,) bool: the part's orientation is not observed (its rotations are NaN); None: every part's is
    position_only: np.ndarray | None = None

    def part_index(self, name: str) -> int:
        return self.parts.index(name)

    @property
    def oriented(self) -> np.ndarray:
        """``(P,)`` bool: the part's orientation is observed (the camera's always is)."""
        return np.ones(len(self.parts), dtype=bool) if self.position_only is None else ~self.position_only

    @property
    def position_only_parts(self) -> list[str]:
        return [p for p, o in zip(self.parts, self.oriented) if not o]


def dataset_from_tables(observations: pa.Table, actions: pa.Table, part_order: list[str] | None = None, *,
                        source: str = "the extraction") -> Dataset:
    """Align the observations (contracts.OBSERVATIONS) and actions tables on the steps; `source`
    names them in errors."""
    act = actions.to_pandas()
    joints = tuple(c for c in act.columns if c not in ("step", "t_ns"))
    if not joints:
        raise BodySchemaError(f"{source}: the actions table has no joint columns")
    steps = act["step"].to_numpy(np.int64)
    if len(np.unique(steps)) != len(steps):
        raise BodySchemaError(f"{source}: the actions table has repeated steps")
    values = act[list(joints)].to_numpy(np.float64)
    if not np.all(np.isfinite(values)):
        k, j = (int(v[0]) for v in np.nonzero(~np.isfinite(values)))
        raise BodySchemaError(f"{source}: action {joints[j]} is not finite at step {steps[k]} ({values[k, j]})")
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
        raise BodySchemaError(f"{source}: observation at step {missing} has no row in the actions table")
    t = obs[["tx", "ty", "tz"]].to_numpy(np.float64)
    q = obs[["qx", "qy", "qz", "qw"]].to_numpy(np.float64)
    norm = np.linalg.norm(q, axis=1)
    unoriented = np.isnan(q).all(axis=1)  # a position without orientation
    bad = ~(np.isfinite(t).all(axis=1) & (np.isfinite(q).all(axis=1) | unoriented)) | \
        ~((np.abs(norm - 1.0) <= 1e-6) | unoriented)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise BodySchemaError(f"{source}: the pose of {obs['part'].iloc[k]} at step {obs['step'].iloc[k]} is not "
                              f"finite or has a zero or non-unit quaternion (norm {norm[k]:.3g}; a position without "
                              "orientation has all four quaternion components NaN)")
    far = np.linalg.norm(t, axis=1) > MAX_POSE_DISTANCE_M
    if far.any():
        k = int(np.flatnonzero(far)[0])
        raise BodySchemaError(f"{source}: the pose of {obs['part'].iloc[k]} at step {obs['step'].iloc[k]} lies "
                              f"{np.linalg.norm(t[k]):.3g} m from the camera (more than {MAX_POSE_DISTANCE_M:.0f} m: "
                              "not a body part's)")
    mats = matrix_from_pose(t, np.where(unoriented[:, None], [0.0, 0.0, 0.0, 1.0], q)).reshape(-1, 4, 4)
    pidx = obs["part"].map({p: i for i, p in enumerate(parts)}).to_numpy()
    position_only = np.zeros(len(parts), dtype=bool)
    position_only[np.unique(pidx[unoriented])] = True
    mats[position_only[pidx], :3, :3] = np.nan  # the whole part: never half a pose
    r = rows.to_numpy(np.int64)
    if len(np.unique(pidx * n + r)) != len(r):
        raise BodySchemaError(f"{source}: a body part is observed twice at one step (repeated rows)")
    poses[pidx, r] = mats
    seen[pidx, r] = True
    sigma = None
    if "sigma_t_m" in obs.columns and "sigma_r_rad" in obs.columns:
        sigma = np.full((len(parts), n, 2), np.nan)
        sigma[0] = 0.0
        sigma[pidx, r, 0] = obs["sigma_t_m"].to_numpy(np.float64)
        sigma[pidx, r, 1] = obs["sigma_r_rad"].to_numpy(np.float64)
    if sigma is not None and position_only.any():
        sigma[position_only, :, 1] = np.nan
    return Dataset(steps, joints, values, parts, poses, seen, sigma, position_only if position_only.any() else None)


def joint_ranges(ds: Dataset) -> dict[str, tuple[float, float]]:
    """The range of each requested angle in the data (rad): where the local models are trained."""
    return {j: (float(ds.actions[:, k].min()), float(ds.actions[:, k].max())) for k, j in enumerate(ds.joints)}


def first_steps(ds: Dataset, n: int) -> Dataset:
    """The dataset restricted to its first `n` steps."""
    if n < 1:
        raise ConfigError(f"learn_steps (the first steps to learn from) must be at least 1, got {n}")
    return take_steps(ds, slice(0, n))


#: a continuous log's frames follow one another closely; a step of it counts for the monitor once the
#: commands moved this fraction of some joint's commanded span since the step kept before it
#: (`moved_steps`). Stop-and-go babbling moves far more at every step (a random target: about a
#: third of the span), and keeps every step.
MIN_MOTION = 0.05


def _commands_in_spans(ds: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """The steps' order, and their commands ``(n, j)`` in that order as fractions of each joint's span
    in the data (only the joints that move: ``j`` may be 0)."""
    order = np.argsort(ds.steps, kind="stable")
    a = ds.actions[order]
    span = np.ptp(a, axis=0) if len(a) else np.zeros(a.shape[1])
    moving = span > 0
    return order, a[:, moving] / span[moving]


def motion_per_step(ds: Dataset) -> np.ndarray:
    """``(n - 1,)`` the largest change of a commanded joint between consecutive steps, as a fraction of
    that joint's span in the data (joints that never move are left out; all zeros if none moves)."""
    _, scaled = _commands_in_spans(ds)
    if len(scaled) < 2:
        return np.zeros(0)
    if scaled.shape[1] == 0:
        return np.zeros(len(scaled) - 1)
    return np.max(np.abs(np.diff(scaled, axis=0)), axis=1)


def auto_min_motion(ds: Dataset) -> float:
    """`MIN_MOTION` for a log that moves continuously (its median step moves less than that), else 0."""
    m = motion_per_step(ds)
    return MIN_MOTION if m.size and float(np.median(m)) < MIN_MOTION else 0.0


def moved_steps(ds: Dataset, min_motion: float) -> np.ndarray:
    """Indices (in step order) of the steps to keep: the first, then each whose commands moved at least
    `min_motion` of some joint's span since the last kept one (all of them for `min_motion` 0)."""
    if not (0.0 <= min_motion < 1.0):
        raise ConfigError(f"min_motion must be a fraction of a joint's span in [0, 1), got {min_motion}")
    order, scaled = _commands_in_spans(ds)
    if min_motion == 0 or len(order) < 2:
        return order
    if scaled.shape[1] == 0:
        return order[:1]
    keep = [0]
    last = scaled[0]
    for k in range(1, len(scaled)):
        if np.max(np.abs(scaled[k] - last)) >= min_motion:
            keep.append(k)
            last = scaled[k]
    return order[np.array(keep)]


def take_steps(ds: Dataset, index: np.ndarray | slice) -> Dataset:
    """The dataset at the steps `index` (positions, as `moved_steps` gives them, or a slice)."""
    return Dataset(ds.steps[index], ds.joints, ds.actions[index], ds.parts, ds.poses[:, index], ds.seen[:, index],
                   None if ds.sigma is None else ds.sigma[:, index], ds.position_only)


def split_steps(n: int, test_every: int) -> np.ndarray:
    """``(n,)`` bool, True for held-out steps (every `test_every`-th)."""
    return (np.arange(n) % test_every) == test_every - 1


def pair_transforms(ds: Dataset, pairs: Any, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Z_a->b = Y_a^-1 Y_b ``(m, len(rows), 4, 4)`` of the pairs of part indices (identity where not
    both seen) and where both were seen ``(m, len(rows))``. A position-only `b` has the identity
    rotation (its origin in frame a is exact); a position-only `a` is an error (nothing is known
    in its frame: pair it the other way round, `translation_only_pairs`)."""
    pa_ = np.asarray(pairs, dtype=np.intp).reshape(-1, 2)
    a, b = pa_[:, 0], pa_[:, 1]
    if not ds.oriented[a].all():
        bad = ds.parts[int(a[~ds.oriented[a]][0])]
        raise BodySchemaError(f"part {bad} has no observed orientation: a relative pose cannot be taken in its frame")
    mask = ds.seen[a][:, rows] & ds.seen[b][:, rows]
    ya = np.where(mask[..., None, None], ds.poses[a][:, rows], np.eye(4))
    yb = np.where(mask[..., None, None], ds.poses[b][:, rows], np.eye(4))
    unoriented = ~ds.oriented[b]
    if unoriented.any():
        yb = yb.copy()
        yb[unoriented, :, :3, :3] = np.eye(3)
        z = invert(ya) @ yb
        z[unoriented, :, :3, :3] = np.eye(3)
        return z, mask
    return invert(ya) @ yb, mask


def translation_only_pairs(ds: Dataset, pairs: Any) -> np.ndarray:
    """``(m,)`` bool: the pair's second part is position-only (its model predicts an origin only)."""
    pa_ = np.asarray(pairs, dtype=np.intp).reshape(-1, 2)
    return ~ds.oriented[pa_[:, 1]]


def pair_vectors(ds: Dataset, pairs: Any, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Z_a->b = Y_a^-1 Y_b as 12-vectors ``(m, len(rows), 12)`` and where both were seen ``(m, len(rows))``."""
    z, mask = pair_transforms(ds, pairs, rows)
    return vector_from_transform(z), mask
