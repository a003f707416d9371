"""The project's own exceptions.

Every error caused by bad input (a wrong path, a malformed file, a value out of range) is a
`BodySchemaError`; the command-line interfaces turn it into one line on stderr and exit code 1.
Anything else escaping is our bug and keeps its traceback.
"""
from __future__ import annotations


def printable(text: str) -> str:
    """`text` with line breaks and other control characters written as escapes (a topic name from a
    damaged log may hold them; an error stays one line)."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class BodySchemaError(Exception):
    """Base class of the project's errors: bad input, reported in one line."""


class InputFileError(BodySchemaError):
    """A file is missing, unreadable, or not in the expected format."""


class ConfigError(BodySchemaError):
    """A spec, scenario or parameter file (or option) has a wrong key or value."""


class LogFormatError(InputFileError):
    """A log does not follow the log contract (missing topics, undecodable messages)."""


class OutputError(BodySchemaError):
    """An output cannot be written (exists already without --force, unwritable directory)."""


class NoiseEstimateError(ConfigError):
    """``--theta auto`` cannot estimate the observation noise from these data: no candidate explains
    any part (each is moved by more actions than a candidate may take). The monitor, which learns
    from a growing buffer, waits for more steps instead; `fit` reports it."""
