"""``fastmvs demo``: render a synthetic COLMAP project, reconstruct it with the default weights,
evaluate it against its exact ground truth, and leave everything (project, PLY, PNG previews,
eval JSON) in one folder. Needs no data and no download."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from fastmvs_cli.config import (DemoConfig, FuseConfig, NetworkConfig, ReconstructConfig, SceneConfig,
                                ViewConfig)
from fastmvs_cli.reconstruct import Progress, ReconstructResult, run_reconstruct

log = logging.getLogger("fastmvs")


@dataclass
class DemoResult:
    folder: Path
    project: Path
    workspace: Path
    ply: Path
    cloud_png: Path
    depth_pngs: list[Path]
    eval_json: Path
    report: dict[str, Any]
    reconstruct: ReconstructResult
    seconds: dict[str, float] = field(default_factory=dict)


def run_demo(folder: Path, config: DemoConfig = DemoConfig(), network: NetworkConfig = NetworkConfig(),
             progress: Progress | None = None) -> DemoResult:
    """Everything the demo does; returns where its outputs are and the eval report."""
    from fastmvs_cli.eval.run import REPORT_NAME, run_eval, write_report
    from fastmvs_cli.render import render_cloud_png
    from fastmvs_cli.synthetic import make_scene

    folder = Path(folder)
    project = folder / "project"
    seconds: dict[str, float] = {}
    tell = progress or (lambda *a: None)
    t = time.perf_counter()
    if not (project / "sparse" / "0").is_dir() or not (project / "gt").is_dir():
        tell("render", 0, 1, f"synthetic scene ({config.num_views} views)")
        make_scene(project, kind=config.kind, num_views=config.num_views, size=config.size, seed=config.seed)
    tell("render", 1, 1, str(project))
    seconds["render"] = time.perf_counter() - t

    scene_cfg = SceneConfig(max_size=max(config.size))
    view_cfg = replace(ViewConfig(), num_depth=config.num_depth)
    res = run_reconstruct(project, workspace=folder / "workspace", scene_config=scene_cfg, view_config=view_cfg,
                          network=network, fuse_config=FuseConfig(), config=ReconstructConfig(), progress=progress)
    seconds.update(res.seconds)

    t = time.perf_counter()
    report = run_eval(project, workspace=res.workspace, gt=project / "gt", scene_config=scene_cfg)
    eval_json = write_report(report, res.workspace / REPORT_NAME)
    seconds["eval"] = time.perf_counter() - t

    depth_dir = res.workspace / "depth"
    first = sorted(depth_dir.glob("*_cam.txt"))[0].name[: -len("_cam.txt")]
    cloud_png = render_cloud_png(res.ply, depth_dir, first, folder / "cloud.png")
    pngs = sorted(p for p in depth_dir.glob("*.png"))
    log.info("demo done in %.1f s", sum(seconds.values()))
    return DemoResult(folder, project, res.workspace, res.ply, cloud_png, pngs, eval_json, report, res, seconds)
