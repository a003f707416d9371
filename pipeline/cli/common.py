"""What the command-line programs share: error reporting and the options defined once.

Conventions (pip-tools style): one click group, one module per command; ``--params FILE`` fills the
command's defaults from that file's block for the stage (``--help`` shows the built-in defaults;
options given on the command line win; nothing is read from a file that was not named); bad usage
(an unknown option, a value of the wrong type, conflicting options) exits 2, bad input exits 1 with
one line on stderr; ``--json`` prints the command's result on stdout.
"""
from __future__ import annotations

import errno
import json
import math
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import click

from pipeline.errors import BodySchemaError, ConfigError, printable

F = TypeVar("F", bound=Callable[..., Any])


#: OS errors that say something about the machine (a full disk, a read-only or unwritable place, a
#: failing device), not about our code: one line like any bad input, wherever they escape from
_ENVIRONMENT_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO,
                       errno.ENOTDIR, errno.EISDIR, errno.ENAMETOOLONG, errno.ELOOP, errno.EMFILE, errno.ENFILE}


#: an error line is cut here (a value quoted from a file is already bounded; this bounds the rest)
MAX_ERROR_CHARS = 2000


def one_line(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    """`text` as one line: line breaks and other control characters (a topic name from a log may hold
    them) written as escapes, cut to `limit` characters."""
    out = printable(text[:limit + 1])
    return out if len(out) <= limit else out[:limit] + "..."


def warn(text: str, *, program: str = "pipeline") -> None:
    """A warning on stderr, as one line (`one_line`: a name from a log may hold line breaks)."""
    click.echo(f"{program}: warning: {one_line(text)}", err=True)


def with_example(command: click.Command, example: str) -> click.Command:
    """`command` with `example` at the end of its --help (after its own epilog, if any)."""
    if "Example:" not in (command.epilog or ""):
        command.epilog = "\n\n".join(p for p in (command.epilog, f"\b\nExample:\n  {example}") if p)
    return command


def run(group: click.Group, prog_name: str) -> None:
    """Run a click group; the project's own errors become one line on stderr and exit code 1."""
    try:
        group.main(prog_name=prog_name, standalone_mode=False)
    except BodySchemaError as exc:
        click.echo(f"{prog_name}: error: {one_line(str(exc))}", err=True)
        sys.exit(1)
    except click.exceptions.Abort:
        click.echo(f"{prog_name}: aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except BrokenPipeError:
        sys.exit(1)
    except OSError as exc:
        if exc.errno not in _ENVIRONMENT_ERRNOS:
            raise  # anything else is our bug: keep its traceback
        where = f"{exc.filename}: " if exc.filename else ""
        click.echo(f"{prog_name}: error: {one_line(f'{where}{exc.strerror or exc}')}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        click.echo(f"{prog_name}: interrupted", err=True)
        sys.exit(130)


json_option = click.option("--json", "as_json", is_flag=True, help="Print the result as JSON on stdout.")
force_option = click.option("--force", is_flag=True,
                            help="Replace outputs made from other inputs (outputs of the same inputs are always "
                                 "replaced; other files never are).")


strict_option = click.option("--strict", is_flag=True,
                             help="Fail on a damaged or cut log (or invalid messages) instead of skipping what cannot "
                                  "be read and saying so.")


def output_option(*, required: bool = False, help: str = "Output directory.") -> Callable[[F], F]:
    return click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path),
                        required=required, default=None, help=help)


class FiniteFloat(click.ParamType):
    """A float that must be finite (and, with `positive`, > 0; with `non_negative`, >= 0)."""

    name = "number"

    def __init__(self, *, positive: bool = False, non_negative: bool = False) -> None:
        self.positive = positive
        self.non_negative = non_negative

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> float:
        try:
            v = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(v):
            self.fail(f"{value!r} is not finite", param, ctx)
        if self.positive and v <= 0:
            self.fail(f"{value!r} must be > 0", param, ctx)
        if self.non_negative and v < 0:
            self.fail(f"{value!r} must be >= 0", param, ctx)
        return v


def positive_int(minimum: int = 1) -> click.IntRange:
    return click.IntRange(min=minimum)


def emit_json(value: Any) -> None:
    """`value` (a pydantic model, or plain JSON data) on stdout."""
    if hasattr(value, "model_dump"):
        value = value.model_dump(mode="json")
    click.echo(json.dumps(value, indent=1))


def _load_block(path: Path, stage: str) -> Mapping[str, Any]:
    from pipeline.io.params import read_params_file

    doc = read_params_file(path)
    block = doc.get(stage, {}) or {}
    if not isinstance(block, dict):
        raise ConfigError(f"{path}: block {stage!r} must be a mapping")
    return block


def renamed_option(old: str, new: str, param: str, **option: Any) -> Callable[[F], F]:
    """The old spelling `old` of the option `new` (parameter `param`), accepted for one release with
    a deprecation warning (hidden from --help); both at once is a usage error."""
    import functools

    dest = "renamed_" + old.lstrip("-").replace("-", "_")

    def decorate(f: F) -> F:
        @functools.wraps(f)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            value = kwargs.pop(dest)
            if value is not None:
                ctx = click.get_current_context()
                if ctx.get_parameter_source(param) == click.core.ParameterSource.COMMANDLINE:
                    raise click.UsageError(f"{old} is the old name of {new}: give {new} only")
                warn(f"{old} is deprecated and will be removed in the next release: use {new}")
                kwargs[param] = value
            return f(*args, **kwargs)

        return click.option(old, dest, hidden=True, default=None, **option)(wrapper)  # type: ignore[return-value]

    return decorate


#: params-file keys renamed to the option names they now share across commands (old -> new); the
#: old ones are read for one release with a deprecation warning
RENAMED_KEYS = {"first_steps": "learn_steps", "theta_auto": "theta"}


def theta_value(value: Any) -> Any:
    """The old ``theta_auto: true/false`` as the ``theta`` key's value (auto / params)."""
    return ("auto" if value else "params") if isinstance(value, bool) else value


def params_option(stage: str, *, keys: Mapping[str, str | tuple[str, Callable[[Any], Any]]] | None = None,
                  known: Callable[[], list[str]] | None = None) -> Callable[[F], F]:
    """``--params FILE``: the defaults of this command from the `stage` block of a parameter file.

    `keys` maps a block key to the option it sets (by parameter name), with a converter where the
    values differ (``theta_auto: true`` -> ``--theta auto``); other keys set the option of their own
    name. `known` lists the keys the block accepts (default: the options'). An unknown key or a value
    of the wrong type is one line naming the file and key."""
    mapping = dict(keys or {})

    def callback(ctx: click.Context, param: click.Parameter, value: Path | None) -> Path | None:
        from pipeline.io.files import excerpt
        from pipeline.io.params import number_problem

        if value is None or ctx.resilient_parsing:
            return value
        block = _load_block(value, stage)
        params = {p.name: p for p in ctx.command.params if p.name}
        allowed = sorted(known() if known else
                         [k for k in set(params) | set(mapping) if k not in ("params_file", "as_json", "force")])
        defaults: dict[str, Any] = dict(ctx.default_map or {})
        for key, raw in block.items():
            if key in RENAMED_KEYS and RENAMED_KEYS[key] in params:
                new = RENAMED_KEYS[key]
                if new in block:
                    raise ConfigError(f"{value}: {stage}.{key} is the old name of {stage}.{new}: give {new} only")
                warn(f"{value}: {stage}.{key} is deprecated and will be refused in the next release: write "
                     f"{stage}.{new}" + (" (auto or params)" if new == "theta" else ""))
                key, raw = new, theta_value(raw) if new == "theta" else raw
            elif key not in allowed:
                raise ConfigError(f"{value}: unknown key {stage}.{key} (known: {', '.join(allowed)})")
            target = mapping.get(key, key)
            name, convert = (target, None) if isinstance(target, str) else target
            if raw is None:
                continue
            problem = number_problem(raw)
            if problem:
                raise ConfigError(f"{value}: {stage}.{key}: {problem}")
            if name not in params:  # a key the stage knows that this command has no option for: kept as is
                defaults[name] = raw
                continue
            try:
                converted = convert(raw) if convert else raw
                defaults[name] = params[name].type_cast_value(ctx, converted)
            except (click.BadParameter, TypeError, ValueError, AttributeError) as exc:
                what = exc.format_message()[:200] if isinstance(exc, click.BadParameter) else \
                    f"{excerpt(raw)} is not a valid {params[name].type.name}"
                raise ConfigError(f"{value}: {stage}.{key}: {what}") from None
        ctx.default_map = defaults
        return value

    return click.option("--params", "params_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
                        is_eager=True, expose_value=True, callback=callback,
                        help=f"Parameter file (e.g. params.yaml): its `{stage}` block sets this command's defaults; "
                             "options given here win.")


def defaults_from(cls: type) -> dict[str, Any]:
    """A params dataclass's defaults by field name (for options' `default=` and --help)."""
    import dataclasses

    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def progress(length: int, label: str) -> Any:
    """A progress bar on stderr when it is a terminal (nothing otherwise)."""
    if not sys.stderr.isatty():
        return _NoBar()
    return click.progressbar(length=max(length, 1), label=label, file=sys.stderr)


class _NoBar:
    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def update(self, n: int) -> None:
        return None


class ReplayBar:
    """`run_detect`'s progress callback: a bar of the steps replayed with the events so far, on
    stderr when it is a terminal (nothing otherwise); made at the first step, once the length is known."""

    def __init__(self, label: str) -> None:
        self.label = label
        self._bar: Any = None
        self._done = 0

    def __call__(self, done: int, total: int, events: int) -> None:
        if not sys.stderr.isatty():
            return
        if self._bar is None:
            self._bar = click.progressbar(length=max(total, 1), label=self.label, file=sys.stderr,
                                          item_show_func=lambda n: None if n is None else f"{n} event(s)")
            self._bar.__enter__()
        self._bar.update(done - self._done, events)
        self._done = done

    def close(self) -> None:
        if self._bar is not None:
            self._bar.__exit__(None, None, None)
            self._bar = None
