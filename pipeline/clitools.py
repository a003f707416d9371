"""What both command-line programs share: error reporting and common option handling."""
from __future__ import annotations

import sys

import click

from .errors import BodySchemaError


def run(group: click.Group, prog_name: str) -> None:
    """Run a click group; the project's own errors become one line on stderr and exit code 1."""
    try:
        group.main(prog_name=prog_name, standalone_mode=False)
    except BodySchemaError as exc:
        click.echo(f"{prog_name}: error: {exc}", err=True)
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
