"""Stage parameters from ``params.yaml`` (one block per stage), overridden by CLI options."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import yaml

from .errors import ConfigError
from .logs import CAMERA_FRAME

P = TypeVar("P")


def stage_params(cls: type[P], stage: str, path: Path | None, overrides: dict[str, Any]) -> P:
    """`cls` (a frozen dataclass) from the `stage` block of `path` (if given and present), then
    `overrides` (None values are ignored). Unknown keys are an error that names them."""
    values: dict[str, Any] = {}
    if path is not None and path.is_file():
        try:
            doc = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError:
            raise ConfigError(f"{path} is not valid YAML") from None
        block = doc.get(stage, {}) if isinstance(doc, dict) else {}
        if not isinstance(block, dict):
            raise ConfigError(f"{path}: block {stage!r} must be a mapping")
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(block) - names)
        if unknown:
            raise ConfigError(f"{path}: unknown key {stage}.{unknown[0]} (known: {', '.join(sorted(names))})")
        values.update(block)
    values.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return cls(**values)
    except TypeError as exc:
        raise ConfigError(f"bad {stage} parameters: {exc}") from None


@dataclass(frozen=True)
class SelectParams:
    """Block `select`: the tree's root and the end-effector (None: the part with the most actions)."""

    root: str = CAMERA_FRAME
    end_effector: str | None = None
