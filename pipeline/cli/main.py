"""``pipeline``: the offline stages, from a babbling log to the body schema and its reports.

Commands are imported when they are run (a `pipeline extract` loads the extract stage only)."""
from __future__ import annotations

import importlib
from typing import Any

import click

from pipeline import __version__
from pipeline.cli.common import run

#: command name -> "module:attribute" of its click command
COMMANDS = {
    "inspect": "pipeline.cli.inspect:inspect_command",
    "extract": "pipeline.cli.extract:extract_command",
    "import-measurements": "pipeline.cli.extract:import_measurements_command",
    "fit": "pipeline.cli.fit:fit_command",
    "select": "pipeline.cli.fit:select_command",
    "detect": "pipeline.cli.detect:detect_command",
    "metrics": "pipeline.cli.report:metrics_command",
    "report": "pipeline.cli.report:report_command",
    "benchmark-skipped": "pipeline.cli.report:benchmark_skipped_command",
    "analytic": "pipeline.cli.control:analytic_command",
    "control": "pipeline.cli.control:control_command",
    "control-error": "pipeline.cli.control:control_error_command",
    "calibrate": "pipeline.cli.calibrate:calibrate_command",
    "export-urdf": "pipeline.cli.calibrate:export_urdf_command",
}


class LazyGroup(click.Group):
    """A group whose commands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        target = COMMANDS.get(cmd_name)
        if target is None:
            return None
        module, attribute = target.split(":")
        command: Any = getattr(importlib.import_module(module), attribute)
        return command


@click.group(cls=LazyGroup, help="Learn a robot's body schema from logs of its own motor babbling.")
@click.version_option(__version__, prog_name="pipeline")
def cli() -> None:
    pass


def main() -> None:
    run(cli, "pipeline")


if __name__ == "__main__":
    main()
