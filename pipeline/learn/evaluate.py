"""Evaluation against a log's ground truth (never used for learning)."""
from __future__ import annotations

import itertools
from collections.abc import Mapping
from typing import Any

import numpy as np

from pipeline.learn.dataset import Dataset, split_steps
from pipeline.learn.schema import BodySchema
from pipeline.transforms import CAMERA_FRAME


def true_joints_between(ground_truth: Mapping[str, Any], a: str, b: str) -> set[str]:
    """Commanded joints that really lie between two parts (the camera is fixed to the world)."""
    paths = {p: list(v["joints_to_root"]) for p, v in ground_truth["parts"].items()}
    paths[CAMERA_FRAME] = []
    return set(paths[a]) ^ set(paths[b])


def structure_mismatches(schema: BodySchema, ground_truth: Mapping[str, Any]) -> list[tuple[str, str, set[str], set[str]]]:
    """Pairs of parts whose tree path's actions differ from the joints really between them."""
    out = []
    for a, b in itertools.combinations(schema.parts, 2):
        learned = schema.actions_between(a, b)
        truth = true_joints_between(ground_truth, a, b)
        if learned != truth:
            out.append((a, b, learned, truth))
    return out


def prediction_errors(schema: BodySchema, actions: np.ndarray, observed: np.ndarray, seen: np.ndarray,
                      part: str) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (rad) errors of the predicted pose of `part` against
    observations ``(k, 4, 4)`` where ``seen (k,)``."""
    pred = schema.predict(actions[seen], [part])[part]
    obs = observed[seen]
    dt = np.linalg.norm(pred[:, :3, 3] - obs[:, :3, 3], axis=1)
    rel = np.einsum("kji,kjl->kil", pred[:, :3, :3], obs[:, :3, :3])
    dr = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))
    return dt, dr


def structure_figures(schema: BodySchema, ground_truth: Mapping[str, Any] | None) -> dict[str, Any]:
    """Whether the schema's tree implies the true kinematic structure (None without ground truth)."""
    if ground_truth is None:
        return {"found": None, "mismatched_pairs": None}
    mismatches = structure_mismatches(schema, ground_truth)
    return {"found": not mismatches, "mismatched_pairs": len(mismatches)}


def evaluation_rows(n_steps: int, *, learn_steps: int | None, test_every: int, healthy_until: int | None) -> np.ndarray:
    """``(n,)`` bool: the steps a schema fitted on the first `learn_steps` steps (every
    `test_every`-th held out) was not trained on and that are healthy (before `healthy_until`)."""
    rows = np.zeros(n_steps, dtype=bool)
    trained = n_steps if learn_steps is None else min(learn_steps, n_steps)
    rows[:trained] = split_steps(trained, test_every)
    rows[trained:] = True
    if healthy_until is not None:
        rows[max(healthy_until, 0):] = False
    return rows


def prediction_figures(schema: BodySchema, ds: Dataset, rows: np.ndarray,
                       truth: np.ndarray | None) -> dict[str, Any]:
    """The schema's end-effector position error on `rows` ``(n,)`` of `ds`, in mm.

    `truth` ``(n, 4, 4)`` is the end-effector's ground-truth cam_from_part per step (NaN where
    unknown), or None: then the error is against the observations (where the end-effector was
    seen) and the observation noise is unknown. The observation noise is the error of the
    end-effector's own observations on those rows against ground truth."""
    if not rows.any():  # nothing held out and healthy (a fault right after the training steps)
        return {"error_mm": None, "observation_noise_mm": None}
    part = schema.end_effector
    p = ds.part_index(part)
    predicted = schema.predict(ds.actions[rows], [part])[part][:, :3, 3]
    seen = ds.seen[p, rows]
    observed = ds.poses[p, rows][:, :3, 3]
    if truth is None:
        return {"error_mm": _median_mm(predicted[seen] - observed[seen]), "observation_noise_mm": None}
    true = truth[rows][:, :3, 3]
    known = np.isfinite(true).all(axis=1)
    return {"error_mm": _median_mm(predicted[known] - true[known]),
            "observation_noise_mm": _median_mm(observed[seen & known] - true[seen & known])}


def _median_mm(diff: np.ndarray) -> float | None:
    return round(float(np.median(np.linalg.norm(diff, axis=1)) * 1e3), 1) if len(diff) else None
