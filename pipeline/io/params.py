"""A stage's parameters from a parameter file's block (for library users and the recorder; the
`pipeline` commands read theirs through ``--params``, `pipeline.cli.common.params_option`)."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, TypeVar

import yaml

from pipeline.errors import ConfigError
from pipeline.io.files import read_bytes

P = TypeVar("P")


def stage_params(cls: type[P], stage: str, path: Path | None, overrides: dict[str, Any] | None = None) -> P:
    """`cls` (a frozen dataclass) from the `stage` block of `path` (if given), then `overrides` (None
    values are ignored). Unknown keys and values of the wrong type are errors that name them."""
    values: dict[str, Any] = {}
    if path is not None:
        try:
            doc = yaml.safe_load(read_bytes(Path(path), what="parameter file").decode("utf-8")) or {}
        except UnicodeDecodeError:
            raise ConfigError(f"{path} is not a text (YAML) file") from None
        except (yaml.YAMLError, RecursionError):
            raise ConfigError(f"{path} is not valid YAML") from None
        block = doc.get(stage, {}) if isinstance(doc, dict) else {}
        if not isinstance(block, dict):
            raise ConfigError(f"{path}: block {stage!r} must be a mapping")
        fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(block) - set(fields))
        if unknown:
            raise ConfigError(f"{path}: unknown key {stage}.{unknown[0]} (known: {', '.join(sorted(fields))})")
        for key, value in block.items():
            default = fields[key].default
            if isinstance(default, bool) and not isinstance(value, bool):
                raise ConfigError(f"{path}: {stage}.{key}: expected true or false, got {value!r}")
            if isinstance(default, (int, float)) and not isinstance(default, bool) and (
                    isinstance(value, bool) or not isinstance(value, (int, float))):
                raise ConfigError(f"{path}: {stage}.{key}: expected a number, got {value!r}")
        values.update(block)
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        return cls(**values)
    except TypeError as exc:
        raise ConfigError(f"bad {stage} parameters: {exc}") from None
