"""Storing fitted local models safely (npz arrays + JSON, never pickle) and loading them back."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from . import gp
from .errors import InputFileError
from .tables import atomic_write

_ARRAYS = ("inputs", "mask", "target_mean", "weights", "length_scale", "noise_ratio", "amplitude", "noise_variance",
           "log_marginal_likelihood")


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
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in _ARRAYS}
            grid = gp.GPGrid(tuple(data["grid_length_scales"].tolist()), tuple(data["grid_noise_ratios"].tolist()))
            meta = json.loads(str(data["meta"]))
    except FileNotFoundError:
        raise InputFileError(f"{path}: no such model file") from None
    except (OSError, KeyError, ValueError) as exc:
        raise InputFileError(f"{path} is not a model file written by `pipeline fit` ({exc})") from None
    m = arrays["mask"].shape[0]
    fit = gp.BatchFit(**arrays, lml_grid=np.zeros((m, 0, 0)), grid=grid)
    return fit, tuple(meta["actions"]), [tuple(p) for p in meta["pairs"]]  # type: ignore[misc]
