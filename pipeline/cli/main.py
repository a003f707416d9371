"""``pipeline``: the offline stages, from a babbling log to the body schema and its reports.

Commands are imported when they are run (a `pipeline extract` loads the extract stage only)."""
from __future__ import annotations

import importlib
from typing import Any

import click

from pipeline import __version__
from pipeline.cli.common import run, with_example

#: command name -> ("module:attribute" of its click command, its one-line help for `pipeline --help`;
#: a test checks it against the command's own)
COMMANDS: dict[str, tuple[str, str]] = {
    "inspect": ("pipeline.cli.inspect:inspect_command", "Summarise a log: topics, message counts, recording metadata."),
    "extract": ("pipeline.cli.extract:extract_command",
                "Extract self-observations (part poses) and actions from a log into Parquet tables."),
    "import-measurements": ("pipeline.cli.extract:import_measurements_command",
                            "Import real measurements as an extraction."),
    "fit": ("pipeline.cli.fit:fit_command", "Fit every candidate local model (GP regression) on an extraction's tables."),
    "select": ("pipeline.cli.fit:select_command",
               "Select the body schema (spanning tree of valid local models) from fitted candidates."),
    "detect": ("pipeline.cli.detect:detect_command",
               "Replay logs (or extractions) with failure detection and adaptation."),
    "metrics": ("pipeline.cli.report:metrics_command",
                "Headline figures of a detect run (metrics.json) and its curves as CSV, for dvc metrics/plots."),
    "report": ("pipeline.cli.report:report_command",
               "Write a self-contained HTML report of a `pipeline detect` run directory."),
    "benchmark-skipped": ("pipeline.cli.report:benchmark_skipped_command",
                          "Write the result of a benchmark that was not run (a pipeline stage turned off)."),
    "analytic": ("pipeline.cli.control:analytic_command",
                 "Build the engineered (analytic) body schema from a log's URDF, for --initial."),
    "control": ("pipeline.cli.control:control_command",
                "Joint angles that bring a part to a target, by IK on a learned body schema."),
    "control-error": ("pipeline.cli.control:control_error_command",
                      "Score a following log (recorder follow): where the part went against the targets."),
    "calibrate": ("pipeline.cli.calibrate:calibrate_command", "Calibrate a robot from a nominal URDF."),
    "export-urdf": ("pipeline.cli.calibrate:export_urdf_command", "Write a body schema (pipeline select, analytic or calibrate) as a URDF."),
}


#: command name -> an example, shown at the end of the command's --help
EXAMPLES = {
    "inspect": "pipeline inspect run.mcap",
    "extract": "pipeline extract run.mcap -o extracted",
    "import-measurements": "pipeline import-measurements measurements.yaml -o extracted",
    "fit": "pipeline fit extracted -o model --learn-steps 100 --theta auto",
    "select": "pipeline select model",
    "detect": "pipeline detect extracted -o run --theta auto --trim 0.2",
    "metrics": "pipeline metrics run --log run.mcap --model model --extracted extracted",
    "report": "pipeline report run",
    "benchmark-skipped": ("pipeline benchmark-skipped table1 -o table1.json --title 'Table 1' "
                          "--command 'python benchmarks/table1_detect.py' --flag benchmarks.table1.run"),
    "analytic": "pipeline analytic run.mcap -o engineered",
    "control": "pipeline control model --target 0.10 0.05 1.20",
    "control-error": "pipeline control-error following.mcap",
    "calibrate": "pipeline calibrate extracted --urdf robot.urdf -o calibrated",
    "export-urdf": "pipeline export-urdf model -o robot.urdf",
}


class LazyGroup(click.Group):
    """A group whose commands are imported on first use; its help lists them without importing any."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        entry = COMMANDS.get(cmd_name)
        if entry is None:
            return None
        module, attribute = entry[0].split(":")
        command: Any = getattr(importlib.import_module(module), attribute)
        return with_example(command, EXAMPLES[cmd_name])

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = [(name, COMMANDS[name][1]) for name in self.list_commands(ctx)]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=LazyGroup, help="Learn a robot's body schema from logs of its own motor babbling.",
             epilog="\b\nExample (a log recorded with `recorder record -o run.mcap`):\n"
                    "  pipeline extract run.mcap -o extracted && pipeline fit extracted -o model && "
                    "pipeline select model")
@click.version_option(__version__, prog_name="pipeline")
def cli() -> None:
    pass


def main() -> None:
    run(cli, "pipeline")


if __name__ == "__main__":
    main()
