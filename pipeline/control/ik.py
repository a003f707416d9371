"""Inverse kinematics on a learned body schema: damped least squares on its forward model.

The paper's section 3.3 ("differential kinematics"): small changes of the action signal, along the
Jacobian of the learned forward model, bring the part towards the target. We take
Levenberg-Marquardt steps (the damping grows when a step does not reduce the error and shrinks when
it does), clip every step to the joint ranges, and freeze a joint at a limit that the step pushes
against. Only the actions on the kinematic path between the target's frame and the part move.
A greedy controller can stop in a local minimum; a few restarts from deterministic spread-out
starts guard against that, and the best solution is returned either way, with ``converged`` saying
whether it reached the tolerance.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.checks import check_fields
from pipeline.errors import BodySchemaError
from pipeline.transforms import invert

if TYPE_CHECKING:
    from pipeline.learn.schema import BodySchema


@dataclass(frozen=True)
class IKParams:
    tol_t: float = 1e-3  # m: converged when the predicted position is this close
    tol_r: float = math.radians(1.0)  # rad: and (full-pose targets) the rotation this close
    rotation_weight: float = 0.2  # m per rad: how a rotation error counts against a position error
    max_iterations: int = 200
    damping: float = 1e-2  # initial Levenberg-Marquardt damping (m)
    max_step: float = 0.35  # rad: largest change of any one action per iteration
    restarts: int = 4  # further starts when the first does not converge
    seed: int = 0  # of the restarts' starting points
    fd_step: float = 1e-4  # rad: central-difference step of the Jacobian

    def __post_init__(self) -> None:
        check_fields(self, "IK parameter")
        if not (self.tol_t > 0 and self.tol_r > 0 and self.max_iterations > 0 and self.restarts >= 0):
            raise BodySchemaError("IK tolerances and the iteration count must be positive, restarts >= 0")


@dataclass(frozen=True)
class IKResult:
    """A solution: ``actions`` to command (rad), the schema's ``pose`` of the part there
    (``frame_from_part``, (4, 4)), its predicted distance to the target (``error_t`` in m,
    ``error_r`` in rad or None for position targets), the model's own 1-sigma uncertainty of the
    part's position there (``predicted_std_m``), and whether it ``converged``."""

    actions: dict[str, float]
    pose: np.ndarray
    error_t: float
    error_r: float | None
    predicted_std_m: float
    converged: bool
    iterations: int
    part: str
    frame: str
    at_limit: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        from pipeline.transforms import pose_from_matrix

        t, q = pose_from_matrix(self.pose)
        return {"actions": self.actions, "part": self.part, "frame": self.frame,
                "predicted_position": t.tolist(), "predicted_orientation_xyzw": q.tolist(),
                "error_t_m": self.error_t, "error_r_rad": self.error_r, "predicted_std_m": self.predicted_std_m,
                "converged": self.converged, "iterations": self.iterations, "at_limit": list(self.at_limit)}


def solve_ik(schema: BodySchema, target: np.ndarray | Sequence[float], *, part: str | None = None,
             frame: str | None = None, start: Mapping[str, float] | None = None,
             limits: Mapping[str, tuple[float, float]] | None = None, params: IKParams | None = None) -> IKResult:
    """Actions that bring `part` (default: the end-effector) to `target`, a position ``(3,)`` (m) or
    a pose ``(4, 4)`` given in `frame` (default: the schema's root, the camera).

    `start`: the current actions (default: the middle of the ranges); `limits`: per action
    ``(lo, hi)`` in rad (default: the schema's ``joint_ranges``, the range it was trained on, else
    +-pi). Raises `BodySchemaError` for a schema with no valid tree or unknown names."""
    p = params or IKParams()
    if not schema.valid:
        raise BodySchemaError("the body schema is not valid (no valid spanning tree): refusing to steer with it; "
                              "let the monitor repair it first")
    part = part or schema.end_effector
    frame = frame or schema.root
    for name, what in ((part, "part"), (frame, "frame")):
        if name not in schema.parts:
            raise BodySchemaError(f"no {what} {name!r} in the schema (parts: {', '.join(schema.parts)})")
    goal = np.asarray(target, dtype=np.float64)
    full_pose = goal.shape == (4, 4)
    if goal.shape not in ((3,), (4, 4)):
        raise BodySchemaError(f"an IK target is a position (3,) or a pose (4, 4), got shape {goal.shape}")
    if not np.all(np.isfinite(goal)):
        raise BodySchemaError(f"an IK target must be finite, got {goal.tolist()}")
    lo, hi = _limits(schema, limits)
    active = np.array([j in schema.actions_between(frame, part) for j in schema.joints])
    x0 = np.array([float(start[j]) if start is not None and j in start else 0.5 * (lo[k] + hi[k])
                   for k, j in enumerate(schema.joints)])
    if start is not None:
        unknown = [j for j in start if j not in schema.joints]
        if unknown:
            raise BodySchemaError(f"start names unknown action {unknown[0]!r} (actions: {', '.join(schema.joints)})")
        if not all(math.isfinite(float(v)) for v in start.values()):
            raise BodySchemaError("start angles must be finite")
    x0 = np.clip(x0, lo, hi)

    def residual(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(k, 6) weighted errors and (k, 4, 4) poses at action rows ``(k, J)``."""
        poses = _relative(schema, x, frame, part)
        err = np.zeros((len(x), 6))
        err[:, :3] = (goal[:3, 3] if full_pose else goal)[None] - poses[:, :3, 3]
        if full_pose:
            err[:, 3:] = p.rotation_weight * Rotation.from_matrix(
                goal[None, :3, :3] @ np.transpose(poses[:, :3, :3], (0, 2, 1))).as_rotvec()
        return err, poses

    rows = 6 if full_pose else 3
    rng = np.random.default_rng(p.seed)
    best: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None  # cost, actions, error, pose
    iterations = 0
    for attempt in range(p.restarts + 1):
        x = x0 if attempt == 0 else np.where(active, rng.uniform(lo, hi), x0)
        x, used = _descend(x, residual, rows, active, lo, hi, p)
        iterations += used
        err, poses = residual(x[None])
        cost = _cost(err[0], rows)
        if best is None or cost < best[0]:
            best = (cost, x, err[0], poses[0])
        if _converged(err[0], full_pose, p):
            break
    assert best is not None
    _, x, e, pose = best
    converged = _converged(e, full_pose, p)
    std = float(np.sqrt(max(float(schema.translation_variance(x[None], part)[0]), 0.0)))
    at_limit = tuple(j for k, j in enumerate(schema.joints)
                     if active[k] and (x[k] <= lo[k] + 1e-9 or x[k] >= hi[k] - 1e-9))
    return IKResult(actions={j: float(v) for j, v in zip(schema.joints, x)}, pose=pose,
                    error_t=float(np.linalg.norm(e[:3])),
                    error_r=float(np.linalg.norm(e[3:]) / p.rotation_weight) if full_pose else None,
                    predicted_std_m=std, converged=converged, iterations=iterations, part=part, frame=frame,
                    at_limit=at_limit)


def _limits(schema: BodySchema, limits: Mapping[str, tuple[float, float]] | None) -> tuple[np.ndarray, np.ndarray]:
    given = dict(limits) if limits is not None else dict(schema.joint_ranges or {})
    unknown = [j for j in given if j not in schema.joints]
    if unknown:
        raise BodySchemaError(f"limits name unknown action {unknown[0]!r} (actions: {', '.join(schema.joints)})")
    lo = np.array([given.get(j, (-math.pi, math.pi))[0] for j in schema.joints], dtype=np.float64)
    hi = np.array([given.get(j, (-math.pi, math.pi))[1] for j in schema.joints], dtype=np.float64)
    if np.any(~np.isfinite(lo) | ~np.isfinite(hi) | (lo > hi)):
        raise BodySchemaError("joint limits must be finite with lower <= upper")
    return lo, hi


def _relative(schema: BodySchema, x: np.ndarray, frame: str, part: str) -> np.ndarray:
    """frame_from_part ``(k, 4, 4)`` at action rows ``(k, J)``."""
    poses = schema.predict(x, [frame, part])
    if frame == schema.root:
        return poses[part]
    return invert(poses[frame]) @ poses[part]


def _cost(e: np.ndarray, rows: int) -> float:
    return float(e[:rows] @ e[:rows])


def _converged(e: np.ndarray, full_pose: bool, p: IKParams) -> bool:
    ok = bool(np.linalg.norm(e[:3]) <= p.tol_t)
    return ok and (not full_pose or bool(np.linalg.norm(e[3:]) / p.rotation_weight <= p.tol_r))


def _descend(x: np.ndarray, residual: Any, rows: int, active: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             p: IKParams) -> tuple[np.ndarray, int]:
    """Levenberg-Marquardt damped least squares from `x`; returns the end point and iterations used."""
    n = len(x)
    cols = np.flatnonzero(active)
    lam = p.damping
    e = residual(x[None])[0][0]
    cost = _cost(e, rows)
    full_pose = rows == 6
    for it in range(p.max_iterations):
        if _converged(e, full_pose, p) or cols.size == 0:
            return x, it
        # one batched prediction for the current point's Jacobian (central differences)
        probes = np.repeat(x[None], 2 * cols.size, axis=0)
        for k, c in enumerate(cols):
            probes[2 * k, c] += p.fd_step
            probes[2 * k + 1, c] -= p.fd_step
        err, _ = residual(probes)
        jac = np.zeros((rows, n))
        # residual = target - f, so d f / d x = -(d residual / d x)
        jac[:, cols] = -(err[0::2, :rows] - err[1::2, :rows]).T / (2 * p.fd_step)
        free = active.copy()
        improved = False
        while lam < 1e6:
            j = jac[:, free]
            step = np.zeros(n)
            if j.size:
                step[free] = j.T @ np.linalg.solve(j @ j.T + lam**2 * np.eye(rows), e[:rows])
            # a joint at a limit that the step pushes outwards is frozen, and the step taken again
            pushing = free & (((x <= lo + 1e-12) & (step < 0)) | ((x >= hi - 1e-12) & (step > 0)))
            if pushing.any():
                free &= ~pushing
                continue
            biggest = float(np.max(np.abs(step))) if step.size else 0.0
            if biggest > p.max_step:
                step *= p.max_step / biggest
            trial = np.clip(x + step, lo, hi)
            e_trial = residual(trial[None])[0][0]
            c_trial = _cost(e_trial, rows)
            if c_trial < cost:
                x, e, cost = trial, e_trial, c_trial
                lam = max(lam * 0.3, 1e-6)
                improved = True
                break
            lam *= 4.0
        if not improved or not free.any():
            return x, it + 1  # a local minimum (or every useful joint at its limit)
    return x, p.max_iterations
