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
from fastmvs_cli.config import (DEFAULT_WORKSPACE_NAME, AdaptConfig, FuseConfig, NetworkConfig, RayConfig, SceneConfig,
                                ViewConfig, replace_some)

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
PAD_OPT = typer.Option(SceneConfig.pad, "--pad", help="How the network input reaches a multiple of 64: edge or reflect "
                       "(pad; every pixel of the resized image gets depth) or crop (centre crop, as the reference).")
NUM_SRC_OPT = typer.Option(ViewConfig.num_src, "--num-src", help="Source views per reference view (best MVSNet scores).")
SOURCES_OPT = typer.Option(None, "--sources", help="Explicit source views, comma-separated image ids or names (overrides --num-src).")
NUM_DEPTH_OPT = typer.Option(ViewConfig.num_depth, "--num-depth", help="Depth hypotheses D (a multiple of 8).",
                             show_default=f"{ViewConfig.planes_per_640} per 640 px of the image's longest side: "
                                          f"{ViewConfig.planes_per_640} at 640, {2 * ViewConfig.planes_per_640} at 1280")
DEPTH_MIN_OPT = typer.Option(None, "--depth-min", help="Fixed near depth (scene units); default: from the view's sparse points.")
DEPTH_MAX_OPT = typer.Option(None, "--depth-max", help="Fixed far depth (scene units); default: from the view's sparse points.")
DEPTH_INTERVAL_OPT = typer.Option(None, "--depth-interval", help="Fixed spacing of the hypotheses: depth_max = depth_min + (D-1) * interval.")
DEPTH_SAMPLING_OPT = typer.Option(ViewConfig.depth_sampling, "--depth-sampling",
                                  help="Spacing of the depth hypotheses: linear, inverse (even in 1/depth) or auto "
                                       f"(inverse where far/near >= {ViewConfig.inverse_ratio:g}).")
SECOND_PASS_OPT = typer.Option(ViewConfig.second_pass_ratio, "--second-pass",
                               help="Run views whose far/near depth ratio is at least this twice, the second time over "
                                    "the range of their confident first-pass depths; default: off.")
RAY_OPT = typer.Option(None, "--ray", help="Run on Ray: local (start one on this machine, e.g. a multi-GPU box), "
                       "auto (join the running cluster) or ray://HOST:10001; needs pip install \"fastmvs\\[ray]\".",
                       show_default="no Ray")
RAY_ACTORS_OPT = typer.Option(None, "--ray-actors", min=1, help="Depth actors on Ray (each loads the model once).",
                              show_default="one per GPU of the cluster, or per CPU without GPUs")
RAY_GROUP_OPT = typer.Option(RayConfig.group_views, "--ray-group", min=1,
                             help="Reference views per actor call (neighbouring views, so an actor reuses their "
                                  "shared images' features).")
UPRIGHT_OPT = typer.Option(ViewConfig.upright, "--upright/--no-upright",
                           help="Turn views a quarter at a time so that up (from a ring of cameras) is at the top before the network.")


def scene_config(max_size: int, upscale: bool, pad: str = SceneConfig.pad) -> SceneConfig:
    """SceneConfig from the shared scene options."""
    return replace_some(SceneConfig(), max_size=max_size, upscale=upscale, pad=pad)


# fuse and export read the depth maps a run made: their scene options default to what that run
# recorded in the workspace (settings.json), so they need not be repeated
_RECORDED = "as the depth maps were made (WORKSPACE/settings.json), else "
REC_MAX_SIZE_OPT = typer.Option(None, "--max-size", help="Longest image side the depth maps were made with.",
                                show_default=_RECORDED + str(SceneConfig.max_size))
REC_UPSCALE_OPT = typer.Option(None, "--upscale/--no-upscale", help="Whether the depth run allowed upscaling.",
                               show_default=_RECORDED + str(SceneConfig.upscale).lower())
REC_PAD_OPT = typer.Option(None, "--pad", help="The depth run's --pad (edge, reflect or crop).",
                           show_default=_RECORDED + SceneConfig.pad)


def recorded_scene_config(project: Path, images: Optional[Path], output: Optional[Path], max_size: Optional[int],
                          upscale: Optional[bool], pad: Optional[str]) -> SceneConfig:
    """SceneConfig for reading a workspace's depth maps: the options given, else the workspace's record."""
    from fastmvs_cli.scene import workspace_of
    from fastmvs_cli.workspace import recorded_scene_config as recorded

    return recorded(workspace_of(project, images, output), max_size, upscale, pad)


def view_config(num_src: int, num_depth: Optional[int], depth_min: Optional[float], depth_max: Optional[float],
                depth_interval: Optional[float], upright: bool = ViewConfig.upright,
                depth_sampling: Optional[str] = None, second_pass: Optional[float] = None) -> ViewConfig:
    """ViewConfig from the shared view options (None leaves the automatic value)."""
    return replace_some(ViewConfig(), num_src=num_src, num_depth=num_depth, depth_min=depth_min,
                        depth_max=depth_max, depth_interval=depth_interval, upright=upright,
                        depth_sampling=depth_sampling, second_pass_ratio=second_pass)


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

_FUSE = FuseConfig()  # defaults for the help texts (never repeated as literals)
FUSE_DEVICE_OPT = typer.Option("auto", "--device", help="'auto' (CUDA when present), 'cpu' or 'cuda[:k]'.")
PROB_OPT = typer.Option(None, "--prob", help="Photometric filter: drop pixels with confidence below this.",
                        show_default=str(_FUSE.prob))
CHECK_VIEWS_OPT = typer.Option(None, "--check-views", help="Check the K best-scored views instead of each view's sources.",
                               show_default="the view's --num-src sources")
REL_DEPTH_OPT = typer.Option(None, "--rel-depth", help="Geometric filter: a neighbour agrees when its depth at the "
                             "point differs by less than this share (any baseline).", show_default=str(_FUSE.rel_depth))
ETA_OPT = typer.Option(None, "--eta", help="Geometric filter, the paper's rule instead: max disparity discrepancy "
                       "f*baseline*|1/D-1/D'| in pixels, --views counted absolutely (e.g. --eta 0.12 --views 3).",
                       show_default="the --rel-depth rule")
VIEWS_OPT = typer.Option(None, "--views", help="Geometric filter: agreeing neighbours needed per pixel (default rule: "
                         "among the neighbours that see the point).", show_default=str(_FUSE.views))


def fuse_config(eta: Optional[float], views: Optional[int], prob: Optional[float],
                check_views: Optional[int], rel_depth: Optional[float] = None) -> FuseConfig:
    """FuseConfig from the fusion options (None leaves the default)."""
    return replace_some(FuseConfig(), eta=eta, views=views, prob=prob, check_views=check_views, rel_depth=rel_depth)


def rule_text(cfg: FuseConfig) -> str:
    """The geometric filter in words, for summaries."""
    if cfg.eta is not None:
        return f"eta {cfg.eta} px, >= {cfg.views} views"
    return f"depth within {100 * cfg.rel_depth:g} %, >= {cfg.views} views that see it"


@app.command("fuse")
def fuse_cmd(
    project: Path = PROJECT_ARG,
    rel_depth: Optional[float] = REL_DEPTH_OPT,
    eta: Optional[float] = ETA_OPT,
    views: Optional[int] = VIEWS_OPT,
    prob: Optional[float] = PROB_OPT,
    check_views: Optional[int] = CHECK_VIEWS_OPT,
    images: Optional[Path] = IMAGES_OPT,
    output: Optional[Path] = OUTPUT_OPT,
    max_size: Optional[int] = REC_MAX_SIZE_OPT,
    upscale: Optional[bool] = REC_UPSCALE_OPT,
    pad: Optional[str] = REC_PAD_OPT,
    num_src: int = NUM_SRC_OPT,
    colmap_workspace: Optional[Path] = typer.Option(None, "--colmap-workspace", help="Also export the depth maps there as a COLMAP dense workspace."),
    per_view: bool = typer.Option(False, "--per-view", help="Also print what each filter kept in every view."),
    device: str = FUSE_DEVICE_OPT,
    ray: Optional[str] = RAY_OPT,
) -> None:
    """Fuse the depth maps of DIR/depth/ into DIR/fused.ply (photometric + geometric filter).

    Each view is checked against the sources its depth map was made with (its made_with.json), and
    the image size is the one the depth run recorded, unless given here."""
    from fastmvs_cli.fusion import check_config, run_fuse
    from fastmvs_cli.scene import load_scene, verify_images, workspace_of
    from fastmvs_cli.workspace import session as workspace_session

    cfg = fuse_config(eta, views, prob, check_views, rel_depth)
    check_config(cfg)
    vcfg = replace_some(ViewConfig(), num_src=num_src)
    ws = workspace_of(project, images, output)
    with workspace_session(ws):
        scfg = recorded_scene_config(project, images, output, max_size, upscale, pad)
        scene = load_scene(project, images=images, workspace=ws, config=scfg)
        verify_images(scene)
        if ray is None:
            res = run_fuse(scene, cfg, scene.workspace, device=device, view_config=vcfg)
        else:
            from fastmvs_cli import distributed

            with distributed.connected(ray_config(ray)) as rcfg:
                res = distributed.run_fuse(scene, cfg, scene.workspace, device=device, view_config=vcfg, ray_config=rcfg)
    t = res.totals
    if per_view:
        from rich.table import Table

        table = Table("view", "pixels with depth", "photometric", "geometric (points)", "neighbours")
        for st in res.cloud_stats:
            table.add_row(st.stem, f"{st.with_depth:,}", f"{st.photometric:,}", f"{st.geometric:,}", str(st.neighbours))
        console.print(table)
    console.print(f"{len(res.cloud_stats)} views: {t['with_depth']:,} pixels with depth; photometric filter "
                  f"(conf >= {cfg.prob}) kept {t['photometric']:,}; geometric filter ({rule_text(cfg)}) "
                  f"kept {t['geometric']:,}", highlight=False)
    console.print(f"{t['geometric']:,} points in {res.seconds:.1f} s -> {res.path}", highlight=False)
    if colmap_workspace is not None:
        from fastmvs_cli.export import run_export

        out = run_export(scene, cfg, scene.workspace, colmap_workspace, view_config=vcfg, device=device)
        console.print(f"COLMAP workspace -> {out}", highlight=False)


@app.command("export")
def export_cmd(
    project: Path = PROJECT_ARG,
    to: Optional[Path] = typer.Option(None, "--to", help="COLMAP workspace folder to write.", show_default="DIR/colmap"),
    prob: Optional[float] = PROB_OPT,
    check_views: Optional[int] = CHECK_VIEWS_OPT,
    images: Optional[Path] = IMAGES_OPT,
    output: Optional[Path] = OUTPUT_OPT,
    max_size: Optional[int] = REC_MAX_SIZE_OPT,
    upscale: Optional[bool] = REC_UPSCALE_OPT,
    pad: Optional[str] = REC_PAD_OPT,
    num_src: int = NUM_SRC_OPT,
    device: str = FUSE_DEVICE_OPT,
) -> None:
    """Write DIR/depth/ as a COLMAP dense workspace that `colmap stereo_fusion` / pycolmap.stereo_fusion can fuse."""
    from fastmvs_cli.export import run_export
    from fastmvs_cli.scene import load_scene

    cfg = fuse_config(None, None, prob, check_views)
    scfg = recorded_scene_config(project, images, output, max_size, upscale, pad)
    scene = load_scene(project, images=images, workspace=output, config=scfg)
    out = run_export(scene, cfg, scene.workspace, to, view_config=replace_some(ViewConfig(), num_src=num_src),
                     device=device)
    console.print(f"COLMAP workspace ({len(scene.views)} views) -> {out}", highlight=False)
    console.print(f"fuse it with: colmap stereo_fusion --workspace_path {out} --output_path {out}/fused.ply",
                  highlight=False)


# --- user errors under any runner ----------------------------------------------------------------
# main() runs the app with standalone_mode=False and typer.testing.CliRunner in standalone mode;
# converting FastMVSError at the group level gives both the same one red line and exit code.


class _UserErrorGroup(typer.core.TyperGroup):
    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except (FastMVSError, OSError) as exc:
            from rich.markup import escape

            if not isinstance(exc, FastMVSError):
                from fastmvs_cli.workspace import WRITE_ERRNOS, os_error

                if exc.errno not in WRITE_ERRNOS:
                    raise
                exc = os_error(exc)  # disk full, read-only: one line even where no library code caught it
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
    pad: str = PAD_OPT,
    num_src: int = NUM_SRC_OPT,
    sources: Optional[str] = SOURCES_OPT,
    num_depth: Optional[int] = NUM_DEPTH_OPT,
    depth_min: Optional[float] = DEPTH_MIN_OPT,
    depth_max: Optional[float] = DEPTH_MAX_OPT,
    depth_interval: Optional[float] = DEPTH_INTERVAL_OPT,
    upright: bool = UPRIGHT_OPT,
    depth_sampling: str = DEPTH_SAMPLING_OPT,
    second_pass: Optional[float] = SECOND_PASS_OPT,
) -> None:
    """Show what the project becomes for the network: cameras, images, points; per view its sources and depth range."""
    from fastmvs_cli.errors import ViewError
    from fastmvs_cli.info import render, run_info
    from fastmvs_cli.json_io import write_json

    keys, src = view_keys(view), view_keys(sources)
    if src and (not keys or len(keys) != 1):
        raise ViewError("--sources needs exactly one reference view: add --view ID_OR_NAME")
    with console.status("reading the project"):
        scene, report = run_info(project, images, output, scene_config(max_size, upscale, pad),
                                 view_config(num_src, num_depth, depth_min, depth_max, depth_interval, upright, depth_sampling, second_pass),
                                 views=keys, sources=src)
    if scene.undistort_pending:
        err_console.print("[yellow]note:[/] the model's cameras are not pinhole: shown as pycolmap will undistort them "
                          f"(depth/reconstruct write the images into {scene.workspace / 'undistorted'})",
                          highlight=False, soft_wrap=True)
    elif scene.undistorted:
        err_console.print(f"[yellow]note:[/] the model's cameras are not pinhole: reused the undistorted images in "
                          f"{scene.workspace / 'undistorted'}", highlight=False, soft_wrap=True)
    for r in render(report):
        console.print(r)
    if json_file is not None:
        write_json(json_file, report)
        console.print(f"wrote {json_file}", highlight=False)


# --- depth ---------------------------------------------------------------------------------------

DEVICE_OPT = typer.Option("auto", "--device", help="'auto' (CUDA when present), 'cpu' or 'cuda[:k]'.")
WEIGHTS_OPT = typer.Option(None, "--weights", help="Weights: the official Fast-MVSNet checkpoint (.pth) or ours "
                           "(.safetensors + .json).", show_default="the project's weights/")
PRECISION_OPT = typer.Option(NetworkConfig.precision, "--precision",
                             help="Convolutions in float32, bfloat16 (CPU with AMX/AVX512-BF16, CUDA), float16 "
                             "(CUDA) or auto (bfloat16 on a CPU with bfloat16 units, float32 for the official "
                             "checkpoint and elsewhere).")
GN_STEPS_OPT = typer.Option(NetworkConfig.gn_steps, "--gn-steps",
                            help="Gauss-Newton refinement steps (the paper: 1; each further step refines the depth "
                                 "the last one left: about 0.12 s per 1280x960 view on 2 CPU cores).")
SPATIAL_OPT = typer.Option(NetworkConfig.spatial_propagation, "--spatial-propagation/--no-spatial-propagation",
                           help="After the network, let each pixel try its neighbours' depths and keep one the sources "
                                "confirm better (PatchMatch's propagation; fixes most gross errors, about as long as "
                                "the network on the CPU).")
ADAPT_OPT = typer.Option(False, "--adapt/--no-adapt",
                         help="Before the depth stage, fine-tune the weights on the project's own views (photometric "
                              "loss; held-out views decide when to stop and whether the result is kept). The adapted "
                              "weights stay in DIR/adapt/ and a rerun reuses them.")
ADAPT_MINUTES_OPT = typer.Option(AdaptConfig.minutes, "--adapt-minutes",
                                 help="What --adapt may add, in minutes: the training and the depth stage's extra "
                                      "passes (0: no adaptation).")
ADAPT_CHOICE_OPT = typer.Option(AdaptConfig.choose, "--adapt-choice/--no-adapt-choice",
                                help="With adapted weights, run other networks too (--adapt-choice-with) and keep, per "
                                     "pixel, the depth the sources confirm best (the depth stage takes two or three times "
                                     "as long).")
ADAPT_CHOICE_WITH_OPT = typer.Option(AdaptConfig.choice_with, "--adapt-choice-with",
                                     help="The other networks of --adapt-choice: 'both' (two more passes a view), or "
                                          "'mirrored' (the adapted weights on every view mirrored left to right) or "
                                          "'base' (the base weights) alone.")


def ray_config(ray: Optional[str], actors: Optional[int] = None,
               group: int = RayConfig.group_views) -> Optional[RayConfig]:
    """The RayConfig of --ray/--ray-actors/--ray-group (None without --ray)."""
    if ray is None:
        if actors is not None or group != RayConfig.group_views:
            from fastmvs_cli.errors import ConfigError

            raise ConfigError("--ray-actors and --ray-group need --ray (local, auto or ray://HOST:10001)")
        return None
    return replace_some(RayConfig(), address=ray, actors=actors, group_views=group)


def adapt_config(adapt: bool, minutes: float, choose: bool = AdaptConfig.choose,
                 choice_with: str = AdaptConfig.choice_with) -> Optional[AdaptConfig]:
    """The AdaptConfig of --adapt/--adapt-minutes/--adapt-choice/--adapt-choice-with (None without --adapt)."""
    return replace_some(AdaptConfig(), minutes=minutes, choose=choose, choice_with=choice_with) if adapt else None


@app.command()
def depth(
    project: Path = PROJECT_ARG,
    view: str = typer.Option(..., "--view", help="Reference view: image id or image name (with --ray: a "
                             "comma-separated list)."),
    images: Optional[Path] = IMAGES_OPT,
    output: Optional[Path] = OUTPUT_OPT,
    weights: Optional[Path] = WEIGHTS_OPT,
    device: str = DEVICE_OPT,
    precision: str = PRECISION_OPT,
    gn_steps: int = GN_STEPS_OPT,
    spatial_propagation: bool = SPATIAL_OPT,
    save_stages: bool = typer.Option(False, "--save-stages", help="Also write the coarse and propagated depth maps."),
    max_size: int = MAX_SIZE_OPT,
    upscale: bool = UPSCALE_OPT,
    pad: str = PAD_OPT,
    num_src: int = NUM_SRC_OPT,
    sources: Optional[str] = SOURCES_OPT,
    num_depth: Optional[int] = NUM_DEPTH_OPT,
    depth_min: Optional[float] = DEPTH_MIN_OPT,
    depth_max: Optional[float] = DEPTH_MAX_OPT,
    depth_interval: Optional[float] = DEPTH_INTERVAL_OPT,
    upright: bool = UPRIGHT_OPT,
    depth_sampling: str = DEPTH_SAMPLING_OPT,
    second_pass: Optional[float] = SECOND_PASS_OPT,
    adapt: bool = ADAPT_OPT,
    adapt_minutes: float = ADAPT_MINUTES_OPT,
    adapt_choice: bool = ADAPT_CHOICE_OPT,
    adapt_choice_with: str = ADAPT_CHOICE_WITH_OPT,
    ray: Optional[str] = RAY_OPT,
    ray_actors: Optional[int] = RAY_ACTORS_OPT,
    ray_group: int = RAY_GROUP_OPT,
) -> None:
    """Depth and confidence of one reference view into DIR/depth/ (<stem>.pfm, .conf.pfm, _cam.txt, .png)."""
    import time

    from fastmvs_cli.adapt import check_config as check_adapt
    from fastmvs_cli.api import adapt_model, compute_depth_maps, load_model
    from fastmvs_cli.config import ReconstructConfig
    from fastmvs_cli.depth import load_scene_within_memory
    from fastmvs_cli.devices import precision_name
    from fastmvs_cli.scene import check_config as check_scene
    from fastmvs_cli.scene import verify_images, workspace_of
    from fastmvs_cli.views import check_config as check_views
    from fastmvs_cli.workspace import session as workspace_session

    t0 = time.perf_counter()
    scfg = scene_config(max_size, upscale, pad)
    vcfg = view_config(num_src, num_depth, depth_min, depth_max, depth_interval, upright, depth_sampling, second_pass)
    check_scene(scfg)
    check_views(vcfg)                                   # every option and the weights before any work
    acfg = adapt_config(adapt, adapt_minutes, adapt_choice, adapt_choice_with)
    if acfg is not None:
        check_adapt(acfg)
    keys = view_keys(view) or [view]
    rcfg = ray_config(ray, ray_actors, ray_group)
    if ray is not None and acfg is not None:
        from fastmvs_cli.errors import AdaptError

        raise AdaptError("depth --adapt with --ray: adapt without --ray first (`fastmvs depth --view N --adapt`), "
                         "or run `fastmvs reconstruct --adapt --ray`")
    if ray is not None:
        return _depth_on_ray(project, images, output, keys, view_keys(sources), weights, device, precision, save_stages,
                             scfg, vcfg, rcfg, gn_steps, spatial_propagation)
    if len(keys) > 1:
        from fastmvs_cli.errors import ViewError

        raise ViewError(f"--view {view}: several views need --ray (e.g. --ray local); without it run `fastmvs depth` "
                        "once per view, or `fastmvs reconstruct` for all")
    ws = workspace_of(project, images, output)
    model = load_model(weights, device, precision, gn_steps, spatial_propagation)
    with workspace_session(ws):
        scene, scfg = load_scene_within_memory(project, images, ws, scfg, vcfg, model.device)  # may lower --max-size
        if scene.undistorted:
            err_console.print(f"[yellow]note:[/] non-pinhole cameras: using the images undistorted by pycolmap in "
                              f"{scene.workspace / 'undistorted'}", highlight=False, soft_wrap=True)
        verify_images(scene)                            # every image, not only this view's
        if acfg is not None:
            adaptation = adapt_model(scene, model, scene.workspace, vcfg, acfg, depth_views=1)
            model = adaptation.estimator
            console.print(f"adapt: {adaptation.message} ({adaptation.seconds:.1f} s)", highlight=False)
        run = compute_depth_maps(scene, model, scene.workspace, vcfg, views=[view], sources=view_keys(sources),
                                 config=replace_some(ReconstructConfig(), overwrite=True, save_stages=save_stages))
    plan, res = run.computed[0], run.results[0]
    r = plan.depth
    console.print(f"view {plan.ref.name} (id {plan.ref.image_id}), sources "
                  f"{', '.join(v.name for v, _ in plan.sources)}; depth {r.depth_min:.4g}..{r.depth_max:.4g} "
                  f"in {r.num_depth} planes; {res.seconds['network']:.2f} s network, "
                  f"{time.perf_counter() - t0:.2f} s total on {model.device} "
                  f"({precision_name(model.precision)})", highlight=False)
    console.print(f"wrote {res.paths['depth']} (+ .conf.pfm, _cam.txt, .png)", highlight=False)


def _depth_on_ray(project, images, output, keys, sources, weights, device, precision, save_stages, scfg, vcfg,
                  rcfg, gn_steps: int, spatial_propagation: bool) -> None:
    """`fastmvs depth --view A,B,... --ray ADDRESS`: those views' depth maps on a Ray actor pool (--sources
    only with one view)."""
    from fastmvs_cli import distributed
    from fastmvs_cli.api import load_model
    from fastmvs_cli.config import ReconstructConfig
    from fastmvs_cli.depth import load_scene_within_memory
    from fastmvs_cli.scene import verify_images, workspace_of
    from fastmvs_cli.views import plan_view
    from fastmvs_cli.workspace import session as workspace_session

    distributed.import_ray()
    distributed.check_config(rcfg)
    ws = workspace_of(project, images, output)
    model = load_model(weights, device, precision, gn_steps, spatial_propagation)
    bars, tell = _progress_bars()
    with workspace_session(ws):
        scene, scfg = load_scene_within_memory(project, images, ws, scfg, vcfg, model.device)
        verify_images(scene)
        if sources and len(keys) > 1:
            from fastmvs_cli.errors import ViewError

            raise ViewError("--sources needs exactly one reference view in --view")
        plans = [plan_view(scene, k, vcfg, sources=sources) for k in dict.fromkeys(keys)]
        with distributed.connected(rcfg) as rcfg, bars:
            run = distributed.compute_depth_maps(scene, plans, model, scene.workspace, device,
                                                 ReconstructConfig(overwrite=True, save_stages=save_stages), tell, rcfg)
    console.print(f"{len(run.computed)} views on {run.actors} Ray actors -> {scene.workspace / 'depth'}", highlight=False)


# --- reconstruct -----------------------------------------------------------------------------------


def _progress_bars():
    """One rich Progress for the CLI and a callback (stage, done, total, message) that drives it."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    bars = Progress(TextColumn("[bold]{task.fields[stage]:<6}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(), TextColumn("{task.description}"),
                    console=console, transient=False)
    tasks: dict[str, int] = {}

    def tell(stage: str, done: int, total: int, message: str) -> None:
        if stage not in tasks:
            tasks[stage] = bars.add_task(message, total=max(total, 1), stage=stage)
        bars.update(tasks[stage], completed=done if total else 1, total=max(total, 1), description=message)

    return bars, tell


def summary_views(res) -> str:
    """The views line of the reconstruct summary: planned, skipped and poor views in words."""
    text = f"{res.views} views planned of {res.registered or res.views} registered"
    if res.undistorted:
        text += " (undistorted by pycolmap)"
    if res.skipped_views:
        names = list(res.skipped_views)
        text += (f"; {len(names)} skipped ({', '.join(f'{n}: {res.skipped_views[n]}' for n in names[:3])}"
                 + (f", +{len(names) - 3}" if len(names) > 3 else "") + ")")
    if res.poor_views:
        origins = list(res.poor_views.values())
        text += "; depth range of " + ", ".join(f"{origins.count(o)} from their {o}" for o in ("neighbours", "sources")
                                                 if o in origins) + " (too few sparse points)"
    return text


def summary_ranges(r: dict) -> str:
    """The summary's depth-range line from reconstruct.range_counts."""
    if not r:
        return ""
    parts = [f"{r['inverse']} of {r['views']} views in inverse depth (far/near >= {ViewConfig.inverse_ratio:g})"
             if r["inverse"] else "every view in linear depth"]
    if r["left_out_views"]:
        parts.append(f"{r['left_out_views']} leave out {r['left_out_points']:,} sparse points far apart from the rest "
                     "(strays)")
    if r["kept_views"]:
        parts.append(f"{r['kept_views']} keep {r['kept_points']:,} points far apart from the rest (the only ones in a "
                     "part of the picture)")
    return "; ".join(parts)


def summary_turns(turns: dict) -> str:
    """How many reference views were turned by 0/90/180/270 degrees before the network."""
    turned = {q: n for q, n in turns.items() if q and n}
    if not turned:
        return "no view turned"
    return ", ".join(f"{n} turned by {90 * q}°" for q, n in sorted(turned.items())) + f", {turns.get(0, 0)} not turned"


@app.command()
def reconstruct(
    project: Path = PROJECT_ARG,
    images: Optional[Path] = IMAGES_OPT,
    output: Optional[Path] = OUTPUT_OPT,
    weights: Optional[Path] = WEIGHTS_OPT,
    device: str = DEVICE_OPT,
    precision: str = PRECISION_OPT,
    gn_steps: int = GN_STEPS_OPT,
    spatial_propagation: bool = SPATIAL_OPT,
    overwrite: bool = typer.Option(False, "--overwrite", help="Recompute views whose depth files already exist."),
    save_stages: bool = typer.Option(False, "--save-stages", help="Also write the coarse and propagated depth maps."),
    max_size: int = MAX_SIZE_OPT,
    upscale: bool = UPSCALE_OPT,
    pad: str = PAD_OPT,
    num_src: int = NUM_SRC_OPT,
    num_depth: Optional[int] = NUM_DEPTH_OPT,
    depth_min: Optional[float] = DEPTH_MIN_OPT,
    depth_max: Optional[float] = DEPTH_MAX_OPT,
    depth_interval: Optional[float] = DEPTH_INTERVAL_OPT,
    upright: bool = UPRIGHT_OPT,
    depth_sampling: str = DEPTH_SAMPLING_OPT,
    second_pass: Optional[float] = SECOND_PASS_OPT,
    rel_depth: Optional[float] = REL_DEPTH_OPT,
    eta: Optional[float] = ETA_OPT,
    views: Optional[int] = VIEWS_OPT,
    prob: Optional[float] = PROB_OPT,
    check_views: Optional[int] = CHECK_VIEWS_OPT,
    adapt: bool = ADAPT_OPT,
    adapt_minutes: float = ADAPT_MINUTES_OPT,
    adapt_choice: bool = ADAPT_CHOICE_OPT,
    adapt_choice_with: str = ADAPT_CHOICE_WITH_OPT,
    ray: Optional[str] = RAY_OPT,
    ray_actors: Optional[int] = RAY_ACTORS_OPT,
    ray_group: int = RAY_GROUP_OPT,
) -> None:
    """Everything: depth for every registered image (resumable), fusion into DIR/fused.ply, and a summary."""
    from rich.table import Table

    from fastmvs_cli.api import reconstruct as run_reconstruct
    from fastmvs_cli.config import NetworkConfig, ReconstructConfig

    rcfg = ray_config(ray, ray_actors, ray_group)
    bars, tell = _progress_bars()
    with bars:
        res = run_reconstruct(
            project, output, images=images, scene_config=scene_config(max_size, upscale, pad),
            view_config=view_config(num_src, num_depth, depth_min, depth_max, depth_interval, upright, depth_sampling,
                                    second_pass),
            network=replace_some(NetworkConfig(), device=device, precision=precision, gn_steps=gn_steps,
                                 spatial_propagation=spatial_propagation, weights=str(weights) if weights else None),
            fuse_config=fuse_config(eta, views, prob, check_views, rel_depth),
            config=replace_some(ReconstructConfig(), overwrite=overwrite, save_stages=save_stages),
            adapt=adapt_config(adapt, adapt_minutes, adapt_choice, adapt_choice_with) or False, progress=tell, ray=rcfg)
    table = Table(title=f"fastmvs reconstruct: {res.workspace}", title_justify="left")
    table.add_column("stage")
    table.add_column("seconds", justify="right")
    table.add_column("details")
    s = res.seconds
    table.add_row("scene + views", f"{s['scene'] + s['views']:.1f}", summary_views(res))
    table.add_row("weights", f"{s['load_weights']:.1f}", f"device {res.device}")
    if res.adapt:
        table.add_row("adapt", f"{s.get('adapt', 0.0):.1f}", res.adapt["message"])
    table.add_row("depth", f"{s['depth']:.1f}", f"{res.computed} views computed ({res.seconds_per_view:.2f} s/view), "
                  f"{res.skipped} already done; feature maps computed {res.feature_cache[1]} times "
                  f"(cache misses; {res.feature_cache[0]} reused)")
    table.add_row("turns", "", summary_turns(res.turns))
    table.add_row("ranges", "", summary_ranges(res.ranges))
    t = res.fuse_totals
    table.add_row("fuse", f"{s['fuse']:.1f}", f"{t.get('with_depth', 0):,} px -> photometric {t.get('photometric', 0):,}"
                  f" -> geometric {t.get('geometric', 0):,}")
    table.add_row("total", f"{sum(s.values()):.1f}", f"{res.points:,} points -> {res.ply}")
    console.print(table)


# --- demo ------------------------------------------------------------------------------------------


@app.command()
def demo(
    folder: Path = typer.Argument(Path("demo"), help="Folder for the demo's project and results."),
    weights: Optional[Path] = WEIGHTS_OPT,
    device: str = DEVICE_OPT,
) -> None:
    """Render a synthetic COLMAP project, reconstruct it with the default weights, and score it against its ground truth."""
    from fastmvs_cli.config import NetworkConfig
    from fastmvs_cli.demo import run_demo

    bars, tell = _progress_bars()
    with bars:
        res = run_demo(folder, network=replace_some(NetworkConfig(), device=device,
                                                     weights=str(weights) if weights else None), progress=tell)
    rep = res.report
    console.print(f"[bold]demo[/] {res.reconstruct.views} views, {res.reconstruct.points:,} points, "
                  f"depth {res.reconstruct.seconds_per_view:.2f} s/view, total {sum(res.seconds.values()):.1f} s")
    from fastmvs_cli.eval.run import report_rows

    for section, metric, value in report_rows(rep):
        console.print(f"  {section:<22} {metric:<28} {value}", highlight=False)
    console.print(f"project     {res.project}\npoint cloud {res.ply}\ncloud view  {res.cloud_png}\n"
                  f"depth maps  {res.workspace / 'depth'} ({len(res.depth_pngs)} PNG previews)\n"
                  f"eval        {res.eval_json}", highlight=False)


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
                          scene_config=recorded_scene_config(project, images, output, None, None, None),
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


# --- train ---------------------------------------------------------------------------------------

from fastmvs_cli.train.config import TrainConfig  # noqa: E402  (this section's defaults)


def _train_size(text: str) -> tuple[int, int]:
    from fastmvs_cli.errors import FastMVSError

    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise FastMVSError(f"--size {text!r}: give WIDTHxHEIGHT, e.g. 320x256") from None
    if w % 64 or h % 64 or w <= 0 or h <= 0:
        raise FastMVSError(f"--size {text}: both sides must be positive multiples of 64 (e.g. 320x256, 640x512)")
    return w, h


def _factor_range(text: str, option: str) -> tuple[float, float]:
    from fastmvs_cli.errors import FastMVSError

    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise FastMVSError(f"{option} {text!r}: give two factors A,B (e.g. 0.8,0.95)") from None
    if not 0 < a <= b:
        raise FastMVSError(f"{option} {text}: need 0 < A <= B")
    return a, b


@app.command()
def train(
    out: Path = typer.Option(Path("runs/train"), "--out", "-o", help="Run folder: checkpoint.pt, train_log.jsonl, "
                             "fastmvsnet.safetensors (+ .json)."),
    synthetic: Optional[Path] = typer.Option(None, "--synthetic", help="Folder of synthetic scenes (make_scene "
                                             "layout); with --generate also where new scenes are rendered."),
    generate: int = typer.Option(0, "--generate", help="Render this many training scenes (seeds from 100000) into "
                                 "--synthetic on first use, then reuse them."),
    dtu: Optional[Path] = typer.Option(None, "--dtu", help="MVSNet-format DTU training folder (Cameras/, Rectified/, "
                                       "Depths/); scan65 is always left out."),
    colmap: Optional[list[Path]] = typer.Option(None, "--colmap", help="A COLMAP project of your own (repeatable): "
                                                "self-supervised fine-tuning by photometric consistency, no "
                                                "ground truth needed (starts from the default weights unless --init)."),
    size: str = typer.Option(f"{TrainConfig.width}x{TrainConfig.height}", "--size", help="Training input WIDTHxHEIGHT."),
    views: int = typer.Option(TrainConfig.num_views, "--views", help="Views per sample (reference + sources)."),
    num_depth: int = typer.Option(TrainConfig.num_depth, "--num-depth", help="Depth hypotheses (multiple of 8)."),
    batch_size: int = typer.Option(TrainConfig.batch_size, "--batch-size", help="Samples per forward pass."),
    accumulate: int = typer.Option(TrainConfig.accumulate, "--accumulate", help="Forward passes per optimizer step."),
    lr: float = typer.Option(TrainConfig.lr, "--lr", help="RMSprop learning rate."),
    epochs: int = typer.Option(TrainConfig.epochs, "--epochs", help="Training length in epochs."),
    epoch_samples: Optional[int] = typer.Option(None, "--epoch-samples", help="Samples per epoch (the schedule's "
                                                "unit).", show_default="one pass over the training views"),
    stage1_epochs: float = typer.Option(TrainConfig.stage1_epochs, "--stage1-epochs", help="Epochs of the first "
                                        "stage (cost volume + propagation) before end-to-end training."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="Stop after this many optimizer steps."),
    checkpoint_minutes: float = typer.Option(TrainConfig.checkpoint_minutes, "--checkpoint-minutes",
                                             help="Write a resumable checkpoint at least this often."),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="Continue from OUT/checkpoint.pt when it exists."),
    init: Optional[Path] = typer.Option(None, "--init", help="Start a new run (step 0, fresh schedule) from "
                                        "weights written by fastmvs train: fine-tuning (ignored when resuming)."),
    export: Optional[Path] = typer.Option(None, "--export", help="Also write the final weights here "
                                          "(e.g. weights/fastmvsnet.safetensors)."),
    device: str = DEVICE_OPT,
    threads: Optional[int] = typer.Option(None, "--threads", help="CPU threads for torch (1 is fastest on a busy "
                                          "machine).", show_default="torch's default"),
    workers: int = typer.Option(TrainConfig.workers, "--workers", help="Data-loading worker processes."),
    rotate_fraction: float = typer.Option(TrainConfig.rotate_fraction, "--rotate-fraction", help="Share of "
                                          "samples turned by 90/180/270 degrees (cameras rolled to match)."),
    precision: str = typer.Option(TrainConfig.precision, "--precision", help="auto, float32, bfloat16 or float16 "
                                  "(CUDA) for the convolutional parts; auto: bfloat16 on a CPU with bfloat16 units."),
    seed: int = typer.Option(TrainConfig.seed, "--seed", help="Seed of the data order, augmentation and init."),
    bn_samples: int = typer.Option(TrainConfig.bn_recalibration_samples, "--bn-samples", help="Training samples "
                                   "the exported weights' BatchNorm statistics are averaged over (0: keep the "
                                   "running averages)."),
    range_low: str = typer.Option(",".join(f"{x:g}" for x in TrainConfig.range_low), "--range-low",
                                  help="Near depth = a low GT-depth percentile times a factor drawn in A,B."),
    range_high: str = typer.Option(",".join(f"{x:g}" for x in TrainConfig.range_high), "--range-high",
                                   help="Far depth = a high GT-depth percentile times a factor drawn in A,B "
                                   "(wider: the network learns wide depth ranges with coarse intervals)."),
    scale_jitter: float = typer.Option(TrainConfig.scale_jitter, "--scale-jitter", help="Training images are "
                                       "resized by 1 to 1 + this times the smallest scale that covers the crop "
                                       "(larger: more zoomed-in crops, larger untextured areas)."),
) -> None:
    """Train Fast-MVSNet weights (paper loss and schedule) on synthetic scenes and/or DTU, or fine-tune on
    your own COLMAP projects (self-supervised); resumable."""
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from fastmvs_cli.train.trainer import TrainSources, run_train

    w, h = _train_size(size)
    cfg = replace_some(TrainConfig(), width=w, height=h, num_views=views, num_depth=num_depth, batch_size=batch_size,
                       accumulate=accumulate, lr=lr, epochs=epochs, epoch_samples=epoch_samples,
                       stage1_epochs=stage1_epochs, max_steps=max_steps, checkpoint_minutes=checkpoint_minutes,
                       device=device, threads=threads, workers=workers, seed=seed, precision=precision,
                       rotate_fraction=rotate_fraction,
                       bn_recalibration_samples=bn_samples, scale_jitter=scale_jitter,
                       range_low=_factor_range(range_low, "--range-low"),
                       range_high=_factor_range(range_high, "--range-high"))
    sources = TrainSources(synthetic=synthetic, generate=generate, dtu=dtu, colmap=tuple(colmap or ()))
    bar = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("eta"),
                   TimeRemainingColumn(), TextColumn("{task.description}"), console=console, transient=False)
    task = {}
    recent: list[float] = []

    def on_start(trainer) -> None:
        st = trainer.state
        console.print(f"{len(trainer.dataset)} training views, {trainer.total_steps} steps of "
                      f"{trainer.samples_per_step} samples on {trainer.device}"
                      + (f"; resumed at step {st.step}" if st.step else ""), highlight=False)
        task["id"] = bar.add_task("", total=trainer.total_steps, completed=st.step)

    def on_step(res, trainer) -> None:
        recent.append(res.parts.get("loss", float("nan")))
        del recent[:-20]
        bar.update(task["id"], completed=res.step,
                   description=f"stage {res.stage}  loss {sum(recent) / len(recent):.3f}  lr {res.lr:.2e}  "
                               f"{res.samples / res.seconds:.2f} samples/s")

    t0 = time.perf_counter()
    with bar:
        trainer, path = run_train(cfg, sources, out, resume=resume, export=export, on_start=on_start, on_step=on_step,
                                  init=init)
    console.print(f"step {trainer.state.step} after {trainer.state.wall_s / 60:.1f} min of training "
                  f"({(time.perf_counter() - t0) / 60:.1f} min this run); weights {path}"
                  + (f" and {export}" if export else ""), highlight=False)


def _click_exception_types() -> tuple[type, ...]:
    """ClickException of the click that typer runs on (typer >= 0.20 carries its own copy,
    typer._click) and of the separate click package when installed: usage errors are either."""
    found = [c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException"]
    try:
        import click

        found.append(click.exceptions.ClickException)
    except ImportError:  # pragma: no cover (typer's own copy is enough)
        pass
    return tuple(dict.fromkeys(found))


def main() -> None:
    """Console-script entry point: run the app, turning user errors into one line and exit 2.

    Usage errors (unknown option or command, a bad or missing value, no arguments) are shown as
    click shows them in standalone mode: the usage line, a hint and ``Error: ...``, exit code 2;
    no arguments at all prints the help and exits 2 (click's no_args_is_help)."""
    click_errors = _click_exception_types()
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
    except click_errors as exc:  # usage errors: click's own message and exit code (2)
        if exc.format_message().strip():  # typer's rich help (no arguments) was printed already
            exc.show()
        sys.exit(exc.exit_code)


if __name__ == "__main__":
    main()
