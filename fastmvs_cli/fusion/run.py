"""Fusion of a workspace: its depth/ files, the neighbours each view is checked against, the PLY
and fused.json beside them."""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from fastmvs_cli import geometry
from fastmvs_cli.config import FuseConfig, ViewConfig, to_dict
from fastmvs_cli.depth_io import DepthCamera, read_cam_txt, stem_of
from fastmvs_cli.errors import DepthFileError, FusionError
from fastmvs_cli.fusion.cloud import FusedCloud, ViewStats, totals_of
from fastmvs_cli.fusion.colour import ViewColour
from fastmvs_cli.fusion.filters import check_config, fuse_views, warn_if_sparse
from fastmvs_cli.fusion.inputs import FuseInput
from fastmvs_cli.fusion.ply import write_ply
from fastmvs_cli.json_io import write_json

log = logging.getLogger("fastmvs")


@dataclass
class FuseResult:
    """What :func:`run_fuse` made: the PLY and its settings/statistics JSON (None when not
    written), the counts and the cloud itself."""

    path: Path | None
    json_path: Path | None
    cloud_stats: list[ViewStats]
    totals: dict[str, int]
    seconds: float
    cloud: FusedCloud | None = None
    transfer_bytes: int = 0
    """Bytes of points that came through Ray's object store (fastmvs_cli.distributed; 0 locally)."""


def raise_if_empty(points: int, config: FuseConfig) -> None:
    """A cloud without a point is an error that says which settings to loosen."""
    if points == 0:
        rule = f"eta={config.eta}" if config.eta is not None else f"rel_depth={config.rel_depth}"
        raise FusionError(f"no point passed the filters (prob={config.prob}, {rule}, views={config.views}); "
                          f"try a larger --rel-depth or --eta, fewer --views or a lower --prob")


def write_fused_json(path: Path, config: FuseConfig, view_config: ViewConfig, stats: list[ViewStats],
                     seconds: float, map_loads: int) -> Path:
    """``fused.json`` beside the PLY: the settings, the counts per filter and per view, seconds."""
    totals = totals_of(stats)
    write_json(path, {
        "config": to_dict(config), "view_config": to_dict(view_config), "points": totals["geometric"],
        "totals": totals, "seconds": seconds, "map_loads": map_loads, "views": [asdict(s) for s in stats],
    })
    return Path(path)


def plan_neighbours(plans) -> dict[str, list[str]]:
    """Stem -> the stems of the sources each plan (views.ViewPlan) computes its depth map with: the
    neighbours fusion checks it against."""
    return {stem_of(p.ref.name): [stem_of(v.name) for v, _ in p.sources] for p in plans}


def recorded_sources(scene, depth_dir: Path) -> dict[str, list[str]]:
    """Stem -> the source stems each view's depth map was made with (its ``<stem>.made_with.json``),
    for the views that have that record."""
    from fastmvs_cli.depth import depth_paths

    out = {}
    for v in scene.views:
        try:
            names = json.loads(depth_paths(Path(depth_dir), v.name)["made_with"].read_text())["sources"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        out[stem_of(v.name)] = [stem_of(str(n)) for n in names]
    return out


def neighbour_stems(scene, config: FuseConfig, view_config: ViewConfig = ViewConfig()) -> dict[str, list[str]]:
    """Neighbours per view stem: the view's selected sources (``view_config.num_src`` best MVSNet
    scores, as the depth stage picks them), or the ``config.check_views`` best-scored views."""
    from dataclasses import replace

    from fastmvs_cli.views import select_sources

    vc = view_config if config.check_views is None else replace(view_config, num_src=config.check_views)
    return {stem_of(v.name): [stem_of(s.name) for s, _ in select_sources(scene, v, vc)] for v in scene.views}


def scene_inputs(scene, depth_dir: Path, neighbours: dict[str, list[str]]) -> list[FuseInput]:
    """A FuseInput per registered view of ``scene``: its depth files and its colour (:class:`ViewColour`)."""
    items = []
    for v in scene.views:
        stem = stem_of(v.name)
        items.append(FuseInput.from_depth_dir(depth_dir, stem, image=ViewColour(v), neighbours=neighbours.get(stem, [])))
    return items


def workspace_inputs(scene, config: FuseConfig, workspace: Path | None, view_config: ViewConfig,
                     neighbours: dict[str, list[str]] | None):
    """(workspace, its depth/ folder, neighbour stems per view, a FuseInput per registered view)."""
    ws = Path(workspace) if workspace is not None else Path(scene.workspace)
    depth_dir = ws / "depth"
    if not depth_dir.is_dir():
        raise DepthFileError(f"{depth_dir}: no depth maps folder; run `fastmvs depth` first (or pass --output)")
    if neighbours is None:
        # each view is checked against the sources its depth map was made with (as reconstruct
        # does); views without that record (or all, with --check-views) against the best-scored views
        nbs = recorded_sources(scene, depth_dir) if config.check_views is None else {}
        if len(nbs) < len(scene.views):
            nbs = {**neighbour_stems(scene, config, view_config), **nbs}
    else:
        nbs = neighbours
    return ws, depth_dir, nbs, scene_inputs(scene, depth_dir, nbs)


def check_depth_camera(cam: DepthCamera, view, path: Path) -> None:
    """The depth map's camera must be the view's network camera scaled (the same --max-size and
    --upscale as the depth stage), or colours would come from the wrong pixels."""
    K, Kv = np.asarray(cam.K), np.asarray(view.camera.K)
    f = K[0, 0] / Kv[0, 0]
    expect = geometry.scale_intrinsics(Kv, f, K[1, 1] / Kv[1, 1])
    # the depth stage writes maps at half the network size, so the focal length is exactly halved
    if abs(f - 0.5) > 1e-3 or not np.allclose(K[:2, 2], expect[:2, 2], rtol=0, atol=0.05 + 1e-4 * abs(K[:2, 2]).max()):
        raise FusionError(
            f"{path}: this depth map was made for another network size than the scene gives now "
            f"({view.camera.width}x{view.camera.height}); pass the --max-size/--upscale/--pad used for `fastmvs depth`")


def prepare_fuse(scene, config: FuseConfig, workspace: Path | None, view_config: ViewConfig,
                 views: Sequence[str] | None = None, neighbours: dict[str, list[str]] | None = None):
    """What :func:`run_fuse` fuses, checked: -> (workspace, FuseInputs, reference stems or None for
    all the inputs). Without ``views``, the views that have depth maps (a user may have run `fastmvs
    depth` on a few), neighbours without any depth file left out of the check; a view with some of
    its files missing, or corrupt ones, still fails with the file's name. The depth maps' cameras
    of every view used must match the scene's network cameras."""
    ws, depth_dir, nbs, items = workspace_inputs(scene, config, workspace, view_config, neighbours)
    refs = None if views is None else [stem_of(str(v)) for v in views]
    if refs is None:
        present = {it.stem for it in items if any(Path(p).is_file() for p in (it.depth, it.conf, it.camera))}
        if not present:
            raise DepthFileError(f"{depth_dir}: no depth maps of this project's views; run `fastmvs depth` or "
                                 "`fastmvs reconstruct` first (or pass --output)")
        missing = len(items) - len(present)
        if missing:
            log.warning("%d of %d views have no depth map in %s; fusing the other %d", missing, len(items),
                        depth_dir, len(present))
        keep = [(it, v) for it, v in zip(items, scene.views) if it.stem in present]
        for it, _ in keep:
            it.neighbours = [n for n in it.neighbours if n in present]
        items, fuse_scene_views = [it for it, _ in keep], [v for _, v in keep]
    else:
        fuse_scene_views = list(scene.views)
    used = set(refs if refs is not None else [it.stem for it in items])
    used |= {n for s in list(used) for n in nbs.get(s, [])}
    for it, v in zip(items, fuse_scene_views):
        if it.stem in used:
            check_depth_camera(read_cam_txt(it.camera), v, it.camera)
    return ws, items, refs


def run_fuse(scene, config: FuseConfig = FuseConfig(), workspace: Path | None = None,
             device: str | torch.device | None = "auto", view_config: ViewConfig = ViewConfig(),
             views: Sequence[str] | None = None, neighbours: dict[str, list[str]] | None = None,
             progress: Callable[[ViewStats], None] | None = None, write: bool = True) -> FuseResult:
    """Fuse ``WORKSPACE/depth/`` into ``WORKSPACE/fused.ply`` (+ ``fused.json``: settings, counts).

    workspace: default ``scene.workspace``; views: image names (or stems) used as reference views
    (default all registered views); neighbours: stem -> neighbour stems (e.g. the sources the
    depth stage used; default :func:`neighbour_stems`). Missing or corrupt depth files raise
    DepthFileError before the PLY is touched (it is written to a temporary name and renamed).
    write: False returns the cloud (``FuseResult.cloud``) without writing a file.
    """
    check_config(config)
    ws, items, refs = prepare_fuse(scene, config, workspace, view_config, views, neighbours)
    cloud = fuse_views(items, config, device, refs=refs, progress=progress)
    warn_if_sparse(cloud.stats, config)
    raise_if_empty(cloud.num_points, config)
    totals = cloud.totals()
    if not write:
        return FuseResult(None, None, cloud.stats, totals, cloud.seconds, cloud)
    out = write_ply(ws / "fused.ply", cloud)
    json_path = write_fused_json(ws / "fused.json", config, view_config, cloud.stats, cloud.seconds, cloud.map_loads)
    log.info("fused %d points from %d views in %.2f s -> %s", cloud.num_points, len(cloud.stats),
             cloud.seconds, out)
    return FuseResult(out, json_path, cloud.stats, totals, cloud.seconds, cloud)
