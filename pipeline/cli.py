"""``pipeline``: the offline stages, from a babbling log to the body schema and its reports."""
from __future__ import annotations

import json
from pathlib import Path

import click

from . import __version__
from . import logs as L
from .clitools import run


@click.group(help="Learn a robot's body schema from logs of its own motor babbling.")
@click.version_option(__version__, prog_name="pipeline")
def cli() -> None:
    pass


@cli.command("inspect", help="Summarise a log: topics, message counts, recording metadata.")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
def inspect_command(log: Path, as_json: bool) -> None:
    reader = L.LogReader(log)
    header = reader.header()
    topics = reader.topics()
    summary = {"log": str(log), "truncated": reader.truncated, "recording": header.recording(),
               "attachments": sorted(header.attachments),
               "topics": {t: {"type": typ, "messages": n} for t, (typ, n) in sorted(topics.items())}}
    if as_json:
        click.echo(json.dumps(summary, indent=1))
        return
    rec = header.recording()
    if rec:
        click.echo(f"{log}: arm {rec.get('arm')}, scenario {rec.get('scenario')}, {rec.get('steps')} steps, "
                   f"observe {rec.get('observe')}, seed {rec.get('seed')}")
    for t, (typ, n) in sorted(topics.items()):
        click.echo(f"  {t:28s} {typ:34s} {n:6d}")
    if reader.truncated:
        click.echo("  (the file is truncated: read up to its last complete chunk)")


def main() -> None:
    run(cli, "pipeline")


if __name__ == "__main__":
    main()
