"""Write docs/reference/cli.md from the click commands of both programs, `pipeline` and `recorder`.

    python docs/make_cli_reference.py            # (re)write the page
    python docs/make_cli_reference.py --check    # exit 1 if the page is out of date

Every command, argument and option comes from the click objects themselves (`pipeline.cli.main.cli`,
`recorder.cli.cli`), so the page says what ``--help`` says; `tests/test_docs.py` checks that the
committed page is what this script writes.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

import click

PAGE = Path(__file__).resolve().parent / "reference" / "cli.md"

CONVENTIONS = """\
## Conventions

Both programs follow the same rules (`pipeline/cli/common.py` defines the shared options once).

- **`--params FILE`** fills a command's defaults from the file's block for its stage (click's
  `default_map`): `pipeline extract`, `fit`, `select` and `detect` read the blocks `extract`, `fit`,
  `select` and `detect` of a `params.yaml`; `recorder follow` reads the `detect` block for its
  monitor. Options given on the command line win. An unknown key is a one-line error that names it
  (`pipeline: error: p.yaml: unknown key fit.lern_steps (known: ...)`). No file is read unless it
  is named: a `params.yaml` in the working directory changes nothing by itself (the DVC stages pass
  `--params params.yaml` explicitly). `--help` alone shows the built-in defaults;
  `--params FILE --help` shows the defaults that file sets.
- **One name per concept.** A params key is its option's name with underscores: learning from
  the first N steps is `--learn-steps N` / `learn_steps: N` in `fit`, `detect` and `calibrate`;
  the thresholds' source is `--theta auto|params` / `theta: auto`; the end-effector is
  `select --end-effector` / `end_effector` (`control --part` and the recorder's `--part` name the
  part to steer). The old names (`fit --first`, `select --part`, the keys `first_steps` and
  `theta_auto: true|false`) still work for this release, with a deprecation warning.
- **Exit codes.** 0 on success; **2** for a usage error (click's: an unknown option, a value of the
  wrong type or out of range such as `--jobs 0`, conflicting options such as `--theta auto` with
  `--theta-t`, or `--state` with `--initial`), with click's usage message; **1** for bad input (a
  missing or malformed file, an unknown arm, a log without the topics asked for), as one line on
  stderr, `pipeline: error: ...` or `recorder: error: ...`, naming the file, key or value, never a
  traceback; 130 when interrupted. `pipeline detect --fail-on-detection` also exits 1 when a change
  was detected.
- **`--force`.** A pipeline stage that writes a directory (`extract`, `import-measurements`, `fit`,
  `detect`) replaces outputs made from the *same* input without asking (they are derived data),
  replaces outputs made from *another* input only with `--force`, and never writes into a directory
  that holds files it did not make. The commands without `--force` (`select`, `analytic`, `metrics`,
  `report`, `benchmark-skipped`) write the files they name and replace what was there. Pipeline
  outputs are written under a temporary name and renamed, so an interrupted command leaves the old
  output or the new one, never half of one. The recorder's outputs are logs and trajectories, never
  derived data: an existing file is replaced only with `--force`. It writes a log in place, chunk by
  chunk, so a killed recording stays readable up to its last complete chunk.
- **`--json`** prints the command's result as JSON on stdout; the human-readable summary and the
  progress bar go to stderr, so `pipeline fit ... --json | jq .n_valid` works.

The table shows which command takes which of these options.
"""


def _cell(text: str, *, code: bool = False) -> str:
    """Text for a Markdown table cell: one line, pipes escaped, and outside code spans ``<`` and ``>``
    escaped (``reports/<name>`` is not an HTML tag)."""
    text = " ".join(text.split()).replace("|", "\\|")
    if code:
        return text
    pieces = text.split("`")
    return "`".join(p if k % 2 else p.replace("<", "&lt;").replace(">", "&gt;") for k, p in enumerate(pieces))


def _prose(text: str | None) -> str:
    """A help text as one Markdown paragraph (``<`` and ``>`` outside code spans escaped)."""
    pieces = " ".join((text or "").split()).split("`")
    return "`".join(p if k % 2 else p.replace("<", "&lt;").replace(">", "&gt;") for k, p in enumerate(pieces))


def _split_help(help_text: str) -> tuple[str, str]:
    """click's help record ``"Help text.  [default: x; required]"`` as (help, extras)."""
    m = re.match(r"^(.*?)\s*\[([^\[\]]*)\]$", help_text.strip(), flags=re.S)
    if m and (m.group(2).startswith(("default:", "required", "x", "env var")) or ";" in m.group(2)
              or re.match(r"^[\d.]+<=|^x[<>]", m.group(2))):
        return m.group(1).strip(), m.group(2).strip()
    return help_text.strip(), ""


def _commands(group: click.Group, ctx: click.Context) -> list[tuple[str, click.Command, click.Context]]:
    out = []
    for name in group.list_commands(ctx):
        cmd = group.get_command(ctx, name)
        if cmd is None or cmd.hidden:
            continue
        out.append((name, cmd, click.Context(cmd, info_name=name, parent=ctx)))
    return out


def _params_block(cmd: click.Command, ctx: click.Context) -> str:
    for p in cmd.get_params(ctx):
        if isinstance(p, click.Option) and "--params" in p.opts:
            m = re.search(r"`(\w+)` block", p.help or "")
            return f"`{m.group(1)}`" if m else "yes"
    return ""


def _has(cmd: click.Command, ctx: click.Context, flag: str) -> bool:
    return any(isinstance(p, click.Option) and flag in p.opts for p in cmd.get_params(ctx))


def _command_section(prog: str, name: str, cmd: click.Command, ctx: click.Context) -> list[str]:
    out = [f"### `{prog} {name}`", "", _prose(cmd.help), "", "```",
           f"{prog} {name} {' '.join(cmd.collect_usage_pieces(ctx))}", "```", ""]
    arguments = [p for p in cmd.get_params(ctx) if isinstance(p, click.Argument)]
    if arguments:
        parts = []
        for a in arguments:
            shown = a.make_metavar(ctx)
            if a.nargs == -1:
                what = "one or more" if a.required else "any number"
            else:
                what = "required" if a.required else "optional"
            parts.append(f"`{shown}` ({what})")
        out += ["Arguments: " + ", ".join(parts) + ".", ""]
    out += ["| option | meaning | default, range |", "|---|---|---|"]
    for p in cmd.get_params(ctx):
        if not isinstance(p, click.Option):
            continue
        record = p.get_help_record(ctx)
        if record is None or p.name == "_click_default_help" or "--help" in p.opts:
            continue
        opts, help_text = record
        meaning, extras = _split_help(help_text)
        out.append(f"| `{_cell(opts, code=True)}` | {_cell(meaning)} | {_cell(extras)} |")
    out.append("")
    return out


def cli_reference() -> str:
    """The page, as Markdown."""
    from pipeline.cli.main import cli as pipeline_cli
    from recorder.cli import cli as recorder_cli

    programs = [("pipeline", pipeline_cli), ("recorder", recorder_cli)]
    out = ["# Command-line reference", "",
           "Generated from the click commands by `python docs/make_cli_reference.py` (`make docs`); a test "
           "checks that it is up to date. Each command also prints this with `--help`.", "",
           CONVENTIONS.rstrip("\n"), "",
           "| command | `--params` block | `--force` | `--json` |", "|---|---|---|---|"]
    contexts = []
    for prog, group in programs:
        ctx = click.Context(group, info_name=prog)
        commands = _commands(group, ctx)
        contexts.append((prog, group, commands))
        for name, cmd, sub in commands:
            out.append(f"| [`{prog} {name}`](#{prog}-{name}) | {_params_block(cmd, sub)} | "
                       f"{'yes' if _has(cmd, sub, '--force') else ''} | {'yes' if _has(cmd, sub, '--json') else ''} |")
    out.append("")
    for prog, group, commands in contexts:
        out += [f"## `{prog}`", "", _prose(group.help), "", "```",
                f"{prog} [--version] [--help] COMMAND [ARGS]...", "```", ""]
        for name, cmd, sub in commands:
            out += _command_section(prog, name, cmd, sub)
    return "\n".join(out).rstrip("\n") + "\n"


def main(argv: list[str]) -> int:
    text = cli_reference()
    if "--check" in argv:
        if not PAGE.exists() or PAGE.read_text() != text:
            print(f"{PAGE.name} is out of date: run `python docs/make_cli_reference.py`", file=sys.stderr)
            return 1
        return 0
    PAGE.parent.mkdir(parents=True, exist_ok=True)
    PAGE.write_text(text)
    print(f"wrote {PAGE.relative_to(PAGE.parents[2])}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
