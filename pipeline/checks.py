"""Checks that a parameters dataclass holds values of its fields' types (its ``__post_init__`` calls
`check_fields`): a parameter file's ``settle_ms: abc`` or ``d_test: ten``, or a NaN threshold, is one
`ConfigError` line naming the key, not a `TypeError` deep inside a stage."""
from __future__ import annotations

import dataclasses
import enum
import math
import numbers
import types
import typing
from typing import Any

from pipeline.errors import ConfigError


def _allowed(hint: Any) -> tuple[type, ...]:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        out: tuple[type, ...] = ()
        for arg in typing.get_args(hint):
            known = _allowed(arg)
            if not known:
                return ()  # a member this check does not know: the whole field is left to the class
            out += known
        return out
    if hint is type(None):
        return (type(None),)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return ()  # the class converts its own enums (from their values) and says what it takes
    if isinstance(hint, type):
        return (hint,)
    return ()  # a type this check does not know (a tuple, a mapping): left to the class


def check_fields(obj: Any, what: str) -> None:
    """A `ConfigError` naming the first field of the dataclass `obj` whose value is not of its type
    (an int where a float is expected is fine; a float must be finite; bools are not numbers)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        allowed = _allowed(hints.get(f.name))
        if not allowed:
            continue
        value = getattr(obj, f.name)
        if value is None and type(None) in allowed:
            continue
        if bool in allowed and isinstance(value, bool):
            continue
        if isinstance(value, bool):
            raise ConfigError(f"{what} {f.name}: expected {_name(allowed)}, got {value!r}")
        if float in allowed and isinstance(value, numbers.Real):
            if not math.isfinite(value):
                raise ConfigError(f"{what} {f.name}: expected a finite number, got {value!r}")
            continue
        if int in allowed and isinstance(value, numbers.Integral):
            continue
        if isinstance(value, tuple(t for t in allowed if t not in (type(None), int, float))):
            continue
        raise ConfigError(f"{what} {f.name}: expected {_name(allowed)}, got {str(value)[:40]!r}")


def _name(allowed: tuple[type, ...]) -> str:
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string", type(None): "nothing"}
    return " or ".join(names.get(t, t.__name__) for t in allowed)
