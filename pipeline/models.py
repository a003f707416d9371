"""Storing fitted local models safely (npz arrays + JSON, never pickle) and loading them back."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from . import gp
from .errors import InputFileError, OutputError

_ARRAYS = ("inputs", "mask", "target_mean", "weights", "length_scale", "noise_ratio", "amplitude", "noise_variance",
           "log_marginal_likelihood")


def save_batch(path: Path, fit: gp.BatchFit, *, actions: tuple[str, ...], pairs: list[tuple[str, str]]) -> None:
    """One action subset's models in one ``.npz`` (written atomically)."""
    arrays: dict[str, Any] = {name: getattr(fit, name) for name in _ARRAYS}
    arrays["grid_length_scales"] = np.array(fit.grid.length_scales)
    arrays["grid_noise_ratios"] = np.array(fit.grid.noise_ratios)
    arrays["meta"] = np.array(json.dumps({"actions": list(actions), "pairs": [list(p) for p in pairs]}))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp makes 0600; outputs are ordinary files
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
