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
from fastmvs_cli.config import DEFAULT_WORKSPACE_NAME, SceneConfig, ViewConfig, replace_some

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

# Scene options (reading, network size, sources, depth hypotheses): declared once, used by info,
# depth and reconstruct; turn them into configs with scene_config(...) / view_config(...) below.
IMAGES_OPT = typer.Option(None, "--images", help="Image folder (default: PROJECT/images, or beside the model folder).")
OUTPUT_OPT = typer.Option(
    None, "--output", "-o", help="Workspace for undistorted images, depth maps and the cloud (never inside images/).",
    show_default="PROJECT/" + DEFAULT_WORKSPACE_NAME,
)
MAX_SIZE_OPT = typer.Option(SceneConfig.max_size, "--max-size", help="Longest image side for the network (1600x1200 -> 1280x960).")
UPSCALE_OPT = typer.Option(SceneConfig.upscale, "--upscale/--no-upscale", help="Allow upscaling images smaller than --max-size.")
NUM_SRC_OPT = typer.Option(ViewConfig.num_src, "--num-src", help="Source views per reference view (best MVSNet scores).")
SOURCES_OPT = typer.Option(None, "--sources", help="Explicit source views, comma-separated image ids or names (overrides --num-src).")
NUM_DEPTH_OPT = typer.Option(ViewConfig.num_depth, "--num-depth", help="Depth hypotheses D (a multiple of 8).")
DEPTH_MIN_OPT = typer.Option(None, "--depth-min", help="Fixed near depth (scene units); default: from the view's sparse points.")
DEPTH_MAX_OPT = typer.Option(None, "--depth-max", help="Fixed far depth (scene units); default: from the view's sparse points.")
DEPTH_INTERVAL_OPT = typer.Option(None, "--depth-interval", help="Fixed spacing of the hypotheses: depth_max = depth_min + (D-1) * interval.")


def scene_config(max_size: int, upscale: bool) -> SceneConfig:
    """SceneConfig from the shared scene options."""
    return replace_some(SceneConfig(), max_size=max_size, upscale=upscale)


def view_config(num_src: int, num_depth: int, depth_min: Optional[float], depth_max: Optional[float],
                depth_interval: Optional[float]) -> ViewConfig:
    """ViewConfig from the shared view options (None leaves the automatic value)."""
    return replace_some(ViewConfig(), num_src=num_src, num_depth=num_depth, depth_min=depth_min,
                        depth_max=depth_max, depth_interval=depth_interval)


def view_keys(text: Optional[str]) -> Optional[list[str]]:
    """'3,000010.jpg, 7' -> ['3', '000010.jpg', '7'] (image ids or names); None or '' -> None."""
    if not text:
        return None
    keys = [k.strip() for k in text.split(",") if k.strip()]
    return keys or None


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


# --- fuse / export (fusion of the depth maps; COLMAP dense workspace) ---------------------------

def _fuse_config(eta, views, prob, check_views):
    from fastmvs_cli.config import FuseConfig, replace_some

    return replace_some(FuseConfig(), eta=eta, views=views, prob=prob, check_views=check_views)



def _fd():
    """FuseConfig defaults, for help texts (never repeated as literals)."""
    from fastmvs_cli.config import FuseConfig

    return FuseConfig()


@app.command("fuse")
def fuse_cmd(
    project: Path = PROJECT_ARG,
    eta: Optional[float] = typer.Option(None, "--eta", help="Max disparity discrepancy in pixels.", show_default=str(_fd().eta)),
    views: Optional[int] = typer.Option(None, "--views", help="Consistent neighbours needed per pixel.", show_default=str(_fd().views)),
    prob: Optional[float] = typer.Option(None, "--prob", help="Drop pixels with confidence below this.", show_default=str(_fd().prob)),
    check_views: Optional[int] = typer.Option(None, "--check-views", help="Check the K best-scored views instead of each view's sources."),
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="Workspace with depth/.", show_default="PROJECT/fastmvs"),
    images: Optional[Path] = typer.Option(None, "--images", help="Image folder, when PROJECT is a model folder."),
    colmap_workspace: Optional[Path] = typer.Option(None, "--colmap-workspace", help="Also export a COLMAP dense workspace there."),
    device: str = typer.Option("auto", "--device", help="'auto', 'cpu' or 'cuda[:k]'."),
) -> None:
    """Fuse the depth maps of DIR/depth/ into DIR/fused.ply (photometric + geometric filter)."""
    from fastmvs_cli.fusion import run_fuse
    from fastmvs_cli.scene import load_scene

    cfg = _fuse_config(eta, views, prob, check_views)
    scene = load_scene(project, images=images, workspace=output)
    res = run_fuse(scene, cfg, scene.workspace, device=device)
    t = res.totals
    console.print(f"views {len(res.cloud_stats)}: {t['with_depth']:,} pixels with depth, "
                  f"photometric (conf >= {cfg.prob}) kept {t['photometric']:,}, "
                  f"geometric (eta {cfg.eta}, >= {cfg.views} views) kept {t['geometric']:,}")
    console.print(f"{t['geometric']:,} points in {res.seconds:.1f} s -> {res.path}")
    if colmap_workspace is not None:
        from fastmvs_cli.export import run_export

        out = run_export(scene, cfg, scene.workspace, colmap_workspace, device=device)
        console.print(f"COLMAP workspace -> {out}")


@app.command("export")
def export_cmd(
    project: Path = PROJECT_ARG,
    prob: Optional[float] = typer.Option(None, "--prob", help="Zero pixels with confidence below this.", show_default=str(_fd().prob)),
    check_views: Optional[int] = typer.Option(None, "--check-views", help="Source lists of the K best-scored views."),
    output: Optional[Path] = typer.Option(None, "--output", "-o", help="Workspace with depth/.", show_default="PROJECT/fastmvs"),
    images: Optional[Path] = typer.Option(None, "--images", help="Image folder, when PROJECT is a model folder."),
    to: Optional[Path] = typer.Option(None, "--to", help="COLMAP workspace folder.", show_default="DIR/colmap"),
    device: str = typer.Option("auto", "--device", help="'auto', 'cpu' or 'cuda[:k]'."),
) -> None:
    """Write DIR/depth/ as a COLMAP dense workspace (pycolmap.stereo_fusion / colmap stereo_fusion can fuse it)."""
    from fastmvs_cli.export import run_export
    from fastmvs_cli.scene import load_scene

    cfg = _fuse_config(None, None, prob, check_views)
    scene = load_scene(project, images=images, workspace=output)
    out = run_export(scene, cfg, scene.workspace, to, device=device)
    console.print(f"COLMAP workspace ({len(scene.views)} views) -> {out}")
    console.print(f"fuse it with: colmap stereo_fusion --workspace_path {out} --output_path {out}/fused.ply")


# --- user errors under any runner ----------------------------------------------------------------
# main() runs the app with standalone_mode=False and typer.testing.CliRunner in standalone mode;
# converting FastMVSError at the group level gives both the same one red line and exit code.


class _UserErrorGroup(typer.core.TyperGroup):
    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except FastMVSError as exc:
            from rich.markup import escape

            err_console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
            raise typer.Exit(exc.exit_code) from None


app.info.cls = _UserErrorGroup


# --- info ------------------------------------------------------------------------------------------


@app.command()
def info(
    project: Path = PROJECT_ARG,
    images: Optional[Path] = IMAGES_OPT,
    output: Optional[Path] = OUTPUT_OPT,
    json_file: Optional[Path] = typer.Option(None, "--json", help="Also write the report as JSON to this file."),
    view: Optional[str] = typer.Option(None, "--view", help="Only these views (comma-separated image ids or names)."),
    max_size: int = MAX_SIZE_OPT,
    upscale: bool = UPSCALE_OPT,
    num_src: int = NUM_SRC_OPT,
    sources: Optional[str] = SOURCES_OPT,
    num_depth: int = NUM_DEPTH_OPT,
    depth_min: Optional[float] = DEPTH_MIN_OPT,
    depth_max: Optional[float] = DEPTH_MAX_OPT,
    depth_interval: Optional[float] = DEPTH_INTERVAL_OPT,
) -> None:
    """Show what the project becomes for the network: cameras, images, points; per view its sources and depth range."""
    from fastmvs_cli.errors import ViewError
    from fastmvs_cli.info import render, run_info, write_json

    keys, src = view_keys(view), view_keys(sources)
    if src and (not keys or len(keys) != 1):
        raise ViewError("--sources needs exactly one reference view: add --view ID_OR_NAME")
    with console.status("reading the project"):
        scene, report = run_info(project, images, output, scene_config(max_size, upscale),
                                 view_config(num_src, num_depth, depth_min, depth_max, depth_interval),
                                 views=keys, sources=src)
    if scene.undistorted:
        what = "reused the undistorted images in" if scene.undistort_reused else "undistorted the images with pycolmap into"
        err_console.print(f"[yellow]note:[/] the model's cameras are not pinhole: {what} {scene.workspace / 'undistorted'}",
                          highlight=False, soft_wrap=True)
    for r in render(report):
        console.print(r)
    if json_file is not None:
        write_json(json_file, report)
        console.print(f"wrote {json_file}", highlight=False)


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
        rc = app(standalone_mode=False)  # a typer.Exit(code) comes back as its code here
        if isinstance(rc, int) and not isinstance(rc, bool) and rc:
            sys.exit(rc)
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
