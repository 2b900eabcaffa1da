"""The command line: a thin typer layer over the library (the only module that imports typer).

Each command parses options, builds config dataclasses (defaults from fastmvs_cli.config) and
calls one library function. User errors (FastMVSError) become one red line and exit code 2.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from fastmvs_cli import __version__
from fastmvs_cli.errors import FastMVSError

app = typer.Typer(
    name="fastmvs",
    help="Fast-MVSNet multi-view stereo for COLMAP projects: depth maps and a dense, coloured point cloud.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console(stderr=False)
err_console = Console(stderr=True)

# Shared option declarations (help texts once; defaults come from config dataclasses).
PROJECT_ARG = typer.Argument(
    Path("."), help="COLMAP project folder (images/ and sparse/0 or sparse/), or a model folder with --images.",
    show_default="current folder",
)


def _version(value: bool) -> None:
    if value:
        console.print(f"fastmvs {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log details to the terminal."),
) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


# --- commands are added below, one section each -------------------------------------------------


def main() -> None:
    """Console-script entry point: run the app, turning user errors into one line and exit 2."""
    try:
        app(standalone_mode=False)
    except FastMVSError as exc:
        err_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        err_console.print("aborted")
        sys.exit(130)
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)
    except Exception as exc:  # click usage errors and the like
        import click

        if isinstance(exc, click.exceptions.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        raise


if __name__ == "__main__":
    main()
