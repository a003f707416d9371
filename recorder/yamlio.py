"""Strict reading of the recorder's YAML inputs: unknown or wrong keys name themselves."""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml

from pipeline.errors import ConfigError, InputFileError


def load_yaml(path: Path) -> Any:
    if path.is_dir():
        raise InputFileError(f"{path} is a directory, expected a YAML file")
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise InputFileError(f"{path} is not a text (YAML) file") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{where}") from None


class Section:
    """A mapping read from a YAML file, that knows where it came from for error messages."""

    def __init__(self, data: Any, where: str, allowed: Iterable[str]) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
        allowed = tuple(allowed)
        unknown = [k for k in data if k not in allowed]
        if unknown:
            raise ConfigError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(allowed)})")
        self.data = dict(data)
        self.where = where

    def has(self, key: str) -> bool:
        return key in self.data

    def required(self, key: str) -> Any:
        if key not in self.data:
            raise ConfigError(f"{self.where}: missing key {key!r}")
        return self.data[key]

    def get(self, key: str, default: Any = None) -> Any:
        return self.data.get(key, default)

    def number(self, key: str, default: float | None = None, *, positive: bool = False) -> float:
        value = self.data.get(key, default) if default is not None else self.required(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{self.where}.{key}: expected a finite number, got {value!r}")
        if positive and value <= 0:
            raise ConfigError(f"{self.where}.{key}: expected a positive number, got {value!r}")
        return float(value)

    def integer(self, key: str, default: int | None = None, *, minimum: int | None = None) -> int:
        value = self.data.get(key, default) if default is not None else self.required(key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{self.where}.{key}: expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise ConfigError(f"{self.where}.{key}: expected an integer >= {minimum}, got {value!r}")
        return value

    def string(self, key: str, default: str | None = None) -> str:
        value = self.data.get(key, default) if default is not None else self.required(key)
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{self.where}.{key}: expected a non-empty string, got {value!r}")
        return value

    def vector(self, key: str, size: int, default: Iterable[float] | None = None) -> tuple[float, ...]:
        value = self.data.get(key, None if default is None else list(default))
        if value is None:
            value = self.required(key)
        if (
            not isinstance(value, (list, tuple))
            or len(value) != size
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in value)
        ):
            raise ConfigError(f"{self.where}.{key}: expected a list of {size} numbers, got {value!r}")
        return tuple(float(v) for v in value)

    def sections(self, key: str, allowed: Iterable[str], *, required: bool = True) -> list[Section]:
        value = self.required(key) if required else self.data.get(key, [])
        if not isinstance(value, list):
            raise ConfigError(f"{self.where}.{key}: expected a list, got {type(value).__name__}")
        allowed = tuple(allowed)
        return [Section(item, f"{self.where}.{key}[{i}]", allowed) for i, item in enumerate(value)]
