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


# --- eval ------------------------------------------------------------------------------------------


def _thresholds(text: Optional[str]) -> Optional[tuple[float, ...]]:
    """'1,2,10' -> (1.0, 2.0, 10.0); None -> None (automatic). EvalError on anything else."""
    from fastmvs_cli.eval.run import EvalError

    if text is None:
        return None
    try:
        out = tuple(float(w) for w in text.replace(" ", ",").split(",") if w)
    except ValueError:
        out = ()
    if not out or any(not (t > 0) for t in out):
        raise EvalError(f"--thresholds '{text}': give positive numbers in scene units, comma-separated (e.g. 1,2,10)")
    return out


@app.command("eval")
def eval_cmd(
    project: Path = PROJECT_ARG,
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="Workspace with depth/ and fused.ply.",
                                          show_default="PROJECT/fastmvs"),
    images: Optional[Path] = typer.Option(None, "--images", help="Image folder, when PROJECT is a model folder."),
    gt: Optional[Path] = typer.Option(None, "--gt", help="Ground truth: a folder with depth/<stem>.pfm, mesh.ply, "
                                      "points.ply, or one .ply cloud or mesh.", show_default="PROJECT/gt if present"),
    json_file: Optional[Path] = typer.Option(None, "--json", help="Where to write the JSON report.", show_default="DIR/eval.json"),
    mask_dir: Optional[Path] = typer.Option(None, "--mask-dir", help="Object masks (one per image, original size) "
                                            "restricting the scores to the object.", show_default="PROJECT/masks if present"),
    no_masks: bool = typer.Option(False, "--no-masks", help="Ignore PROJECT/masks."),
    thresholds: Optional[str] = typer.Option(None, "--thresholds", help="Absolute thresholds in scene units, "
                                             "comma-separated (DTU mm: 1,2,10).", show_default="from the median depth"),
    min_conf: Optional[float] = typer.Option(None, "--min-conf", help="Only depth pixels with confidence >= this."),
) -> None:
    """Score the depth maps and fused cloud of DIR against ground truth and the project's sparse points."""
    from rich.table import Table

    from fastmvs_cli.config import EvalConfig, replace_some
    from fastmvs_cli.eval.run import REPORT_NAME, report_rows, run_eval, write_report

    cfg = replace_some(EvalConfig(), thresholds=_thresholds(thresholds), min_confidence=min_conf)
    with console.status("evaluating"):
        report = run_eval(project, workspace=output, gt=gt, mask_dir=mask_dir, config=cfg, images=images,
                          use_masks=not no_masks)
    table = Table(title=f"fastmvs eval: {report['workspace']}", title_justify="left")
    table.add_column("compared")
    table.add_column("metric")
    table.add_column("value", justify="right")
    last = None
    for section, metric, value in report_rows(report):
        if last is not None and section != last:
            table.add_section()
        table.add_row(section if section != last else "", metric, value)
        last = section
    console.print(table)
    note = f"thresholds {', '.join(f'{t:g}' for t in report['thresholds'])} scene units"
    if report["masks"]:
        note += f"; restricted to the masks in {report['masks']}"
    console.print(note, highlight=False)
    path = write_report(report, json_file if json_file is not None else Path(report["workspace"]) / REPORT_NAME)
    console.print(f"wrote {path}", highlight=False)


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
