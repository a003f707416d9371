"""The `pipeline` group: its help lists every command without importing them, in their own words."""
from __future__ import annotations

import subprocess
import sys

import click

from pipeline.cli.main import COMMANDS, cli


def test_listed_help_is_the_start_of_each_commands_own() -> None:
    ctx = click.Context(cli)
    for name, (_, summary) in COMMANDS.items():
        command = cli.get_command(ctx, name)
        assert command is not None and command.help is not None, name
        assert command.help.startswith(summary.rstrip(".")), (name, summary, command.help[:120])


def test_group_help_imports_no_command_and_ends_with_an_example() -> None:
    code = ("import sys; from click.testing import CliRunner; from pipeline.cli.main import cli; "
            "r = CliRunner().invoke(cli, ['--help']); print(r.output); "
            "print(sorted(m for m in sys.modules if m.startswith(('pipeline.cli.', 'scipy', 'pandas', 'pyarrow'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    help_text, modules = out.rsplit("\n", 2)[0], out.rsplit("\n", 2)[1]
    assert all(f"  {name} " in help_text for name in COMMANDS)
    assert help_text.rstrip().splitlines()[-2].strip().startswith("Example")
    assert modules == "['pipeline.cli.common', 'pipeline.cli.main']"


def test_every_commands_help_ends_with_an_example_of_its_own_options() -> None:
    from click.testing import CliRunner

    from pipeline.cli.main import EXAMPLES

    ctx = click.Context(cli)
    assert set(EXAMPLES) == set(COMMANDS)
    for name, example in EXAMPLES.items():
        command = cli.get_command(ctx, name)
        assert command is not None
        words = example.split()
        assert words[:2] == ["pipeline", name], example
        known = {o for p in command.params for o in getattr(p, "opts", []) + getattr(p, "secondary_opts", [])}
        assert {w for w in words if w.startswith("-")} <= known, (name, example)
        res = CliRunner().invoke(cli, [name, "--help"])
        assert res.exit_code == 0 and res.output.rstrip().endswith(example), res.output[-300:]


def test_every_option_of_every_command_has_help() -> None:
    from recorder.cli import cli as recorder_cli

    ctx = click.Context(cli)
    commands = [(f"pipeline {n}", cli.get_command(ctx, n)) for n in COMMANDS]
    commands += [(f"recorder {n}", c) for n, c in recorder_cli.commands.items()]
    missing = [(name, p.opts) for name, c in commands if c is not None for p in c.params
               if isinstance(p, click.Option) and not p.help and not p.hidden]  # (hidden: a deprecated old name)
    assert missing == []


def test_every_recorder_commands_help_ends_with_an_example_of_its_own_options() -> None:
    from click.testing import CliRunner

    from recorder.cli import EXAMPLES
    from recorder.cli import cli as recorder_cli

    assert set(EXAMPLES) == set(recorder_cli.commands)
    runner = CliRunner()
    for name, example in EXAMPLES.items():
        command = recorder_cli.commands[name]
        words = example.split()
        assert words[:2] == ["recorder", name], example
        known = {o for p in command.params for o in getattr(p, "opts", []) + getattr(p, "secondary_opts", [])}
        assert {w for w in words if w.startswith("-")} <= known, (name, example)
        res = runner.invoke(recorder_cli, [name, "--help"])
        assert res.exit_code == 0 and res.output.rstrip().endswith(example), res.output[-300:]
    # the scenario and arm the record example names exist
    words = EXAMPLES["record"].split()
    for option, listing in (("--scenario", "scenarios"), ("--arm", "arms")):
        value = words[words.index(option) + 1]
        assert value in runner.invoke(recorder_cli, [listing]).output.split(), (option, value)
    assert runner.invoke(recorder_cli, ["--help"]).output.rstrip().endswith(EXAMPLES["record"])


def test_a_commands_help_loads_no_data_library() -> None:
    """A command's --help (and its option checks) starts without numpy, scipy, pandas, Arrow,
    pydantic or OpenCV: those cost most of a command's start-up."""
    code = ("import sys; from click.testing import CliRunner; from pipeline.cli.main import cli; "
            "names = sys.argv[1:]; heavy = ('numpy', 'scipy', 'pandas', 'pyarrow', 'pydantic', 'cv2');\n"
            "for name in names:\n"
            "    r = CliRunner().invoke(cli, [name, '--help']); assert r.exit_code == 0\n"
            "    print(name, sorted(m for m in heavy if m in sys.modules))")
    for name in sorted(COMMANDS):  # one process each: a module one command imports must not hide another's
        out = subprocess.run([sys.executable, "-c", code, name], capture_output=True, text=True, check=True).stdout
        assert out.strip() == f"{name} []", out
