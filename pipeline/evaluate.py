"""Evaluation against a log's ground truth (never used for learning)."""
from __future__ import annotations

import itertools
from collections.abc import Mapping
from typing import Any

import numpy as np

from . import logs as L
from .schema import BodySchema


def true_joints_between(ground_truth: Mapping[str, Any], a: str, b: str) -> set[str]:
    """Commanded joints that really lie between two parts (the camera is fixed to the world)."""
    paths = {p: list(v["joints_to_root"]) for p, v in ground_truth["parts"].items()}
    paths[L.CAMERA_FRAME] = []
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
