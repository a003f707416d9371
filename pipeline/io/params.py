"""A stage's parameters from a parameter file's block (for library users and the recorder; the
`pipeline` commands read theirs through ``--params``, `pipeline.cli.common.params_option`)."""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from pipeline.errors import ConfigError
from pipeline.io.files import excerpt, read_yaml

P = TypeVar("P")


def stage_params(cls: type[P], stage: str, path: Path | None, overrides: dict[str, Any] | None = None) -> P:
    """`cls` (a frozen dataclass) from the `stage` block of `path` (if given), then `overrides` (None
    values are ignored). Unknown keys and values of the wrong type are errors that name them."""
    values: dict[str, Any] = {}
    if path is not None:
        doc = read_params_file(Path(path))
        block = doc.get(stage, {}) if isinstance(doc, dict) else {}
        if not isinstance(block, dict):
            raise ConfigError(f"{path}: block {stage!r} must be a mapping")
        fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        block = _canonical_keys(block, fields, stage, path)
        unknown = sorted(set(block) - set(fields))
        if unknown:
            raise ConfigError(f"{path}: unknown key {stage}.{unknown[0]} (known: {', '.join(sorted(fields))})")
        for key, value in block.items():
            default = fields[key].default
            if isinstance(default, bool) and not isinstance(value, bool):
                raise ConfigError(f"{path}: {stage}.{key}: expected true or false, got {excerpt(value)}")
            if isinstance(default, (int, float)) and not isinstance(default, bool) and (
                    isinstance(value, bool) or not isinstance(value, (int, float))):
                raise ConfigError(f"{path}: {stage}.{key}: expected a number, got {excerpt(value)}")
            problem = number_problem(value)
            if problem:
                raise ConfigError(f"{path}: {stage}.{key}: {problem}")
        values.update(block)
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        return cls(**values)
    except TypeError as exc:
        raise ConfigError(f"bad {stage} parameters: {str(exc)[:200]}") from None


def _canonical_keys(block: dict[str, Any], fields: Mapping[str, Any], stage: str, path: Path) -> dict[str, Any]:
    """A block in the keys of the dataclass: ``theta: auto|params`` (the option's name, as the
    command line reads it) as ``theta_auto``; the old ``first_steps`` as ``learn_steps`` and the old
    ``theta_auto`` accepted with a `DeprecationWarning` (refused in the next release)."""
    import warnings

    out = dict(block)
    if "theta" in out and "theta_auto" in fields:
        if "theta_auto" in out:
            raise ConfigError(f"{path}: {stage}.theta_auto is the old name of {stage}.theta: give theta only")
        value = out.pop("theta")
        if value not in ("auto", "params"):
            raise ConfigError(f"{path}: {stage}.theta: expected auto or params, got {excerpt(value)}")
        out["theta_auto"] = value == "auto"
    elif "theta_auto" in out and "theta_auto" in fields:
        warnings.warn(f"{path}: {stage}.theta_auto is deprecated: write {stage}.theta (auto or params)",
                      DeprecationWarning, stacklevel=3)
    if "first_steps" in out and "learn_steps" in fields:
        if "learn_steps" in out:
            raise ConfigError(f"{path}: {stage}.first_steps is the old name of {stage}.learn_steps: give learn_steps only")
        warnings.warn(f"{path}: {stage}.first_steps is deprecated: write {stage}.learn_steps", DeprecationWarning,
                      stacklevel=3)
        out["learn_steps"] = out.pop("first_steps")
    return out


#: a parameter file is a few kB; a bigger one is not one of ours
MAX_PARAMS_BYTES = 1 << 20
#: integers a parameter may hold (counts, seeds, steps): what a signed 64-bit integer holds
MAX_PARAM_INT = 2**63 - 1


def read_params_file(path: Path) -> dict[str, Any]:
    """A parameter file's stage blocks, read with limits (`pipeline.io.files.read_yaml`: size, alias
    expansion, number length); anything else is one `ConfigError` line naming the file."""
    doc = read_yaml(Path(path), what="parameter file", error=ConfigError, limit=MAX_PARAMS_BYTES) or {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping of stage blocks, got {type(doc).__name__}")
    return doc


def number_problem(value: Any) -> str | None:
    """Why a number read from a parameter file cannot be used (None if it can): an integer beyond
    64 bits, a float that is not finite; lists are checked item by item."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int) and abs(value) > MAX_PARAM_INT:
        return f"the integer {excerpt(str(value), 30)} is out of range (at most {MAX_PARAM_INT})"
    if isinstance(value, float) and not math.isfinite(value):
        return f"{value} is not finite (expected a finite number)"
    if isinstance(value, (list, tuple)):
        return next((p for p in map(number_problem, value) if p), None)
    return None
