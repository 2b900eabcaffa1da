"""The public Python API: the CLI's commands as functions (``import fastmvs_cli as fm``).

    scene = fm.load_scene("project/")                    # a COLMAP project, network-ready views
    model = fm.load_model()                              # a DepthEstimator (weights, device, precision)
    est = fm.estimate_depth(scene, "000010.jpg", model)  # arrays only: est.depth, est.confidence, est.camera
    fm.compute_depth_maps(scene, model)                  # every view into WORKSPACE/depth/ (resumable)
    tuned = fm.adapt_model(scene, model).estimator       # the weights fine-tuned on this scene (--adapt)
    cloud = fm.fuse(scene=scene)                         # -> points; WORKSPACE/fused.ply unless ply=False
    fm.reconstruct("other/", model=model)                # the whole job, reusing the loaded model
    fm.reconstruct("other/", adapt=True)                 # the same, the weights adapted to the scene first

Each function checks its options before any work and raises a one-line
:class:`fastmvs_cli.errors.FastMVSError` naming the file or option and the fix. Functions that
write take the workspace lock (:func:`fastmvs_cli.workspace.session`) and write atomically; the
workspace of :func:`reconstruct` records its settings (``settings.json``), which :func:`fuse` reads.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from fastmvs_cli.config import (AdaptConfig, FuseConfig, NetworkConfig, RayConfig, ReconstructConfig, SceneConfig,
                                ViewConfig)

__all__ = ["load_scene", "load_model", "estimate_depth", "compute_depth_maps", "adapt_model", "fuse", "reconstruct",
           "DepthEstimate", "FusedPoints"]


def load_scene(project: str | Path, images: str | Path | None = None, workspace: str | Path | None = None,
               config: SceneConfig = SceneConfig()):
    """A COLMAP project (a folder with sparse/ and images/, or a model folder with ``images``) as a
    :class:`fastmvs_cli.scene.Scene`: its registered views resized for the network (undistorted
    into the workspace when the cameras are not pinhole). workspace: default PROJECT/fastmvs."""
    from fastmvs_cli import scene as scenes

    scenes.check_config(config)
    return scenes.load_scene(Path(project), images=images and Path(images), workspace=workspace and Path(workspace),
                             config=config)


def load_model(weights: str | Path | None = NetworkConfig.weights, device: Any = NetworkConfig.device,
               precision: str = NetworkConfig.precision, gn_steps: int = NetworkConfig.gn_steps,
               spatial_propagation: bool = NetworkConfig.spatial_propagation):
    """A :class:`fastmvs_cli.estimator.DepthEstimator`: the network with its weights (None: the
    project's own, or the official ``pretrained.pth``, or ours as ``.safetensors``), on ``device``
    ('auto', 'cpu', 'cuda[:k]'), at ``precision`` ('auto', 'float32', 'bfloat16', 'float16'),
    refining with ``gn_steps`` Gauss-Newton steps, then (``spatial_propagation``) the depth stage's
    spatial propagation (its settings: the estimator's ``spatial``, a SpatialPropagationConfig).
    Load it once and pass it to every call below."""
    from fastmvs_cli.estimator import load_estimator

    return load_estimator(weights, device, precision, gn_steps=gn_steps, spatial_propagation=spatial_propagation)


@dataclass
class DepthEstimate:
    """One view's depth, in memory (nothing written).

    depth: [h, w] float32 refined depth (z along the optical axis, model units), at half the view's
    network size; confidence: [h, w] float32 in [0, 1]; camera: the maps' DepthCamera
    (cam_from_world 4x4, K at [h, w], the depth range); plan: the ViewPlan (sources, hypotheses) of
    the last pass; stages: coarse_depth [h/4, w/4] and propagated_depth [h/2, w/2] (rounded up)."""

    depth: np.ndarray
    confidence: np.ndarray
    camera: Any
    plan: Any
    stages: dict[str, np.ndarray] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)


def estimate_depth(scene, view: str | int, model, view_config: ViewConfig = ViewConfig(),
                   sources: Sequence[str | int] | None = None) -> DepthEstimate:
    """Depth and confidence of one reference ``view`` (image name or id) of ``scene`` with ``model``
    (a DepthEstimator from :func:`load_model`); writes nothing. sources: image names or ids to use
    (default: the best-scored ``view_config.num_src``)."""
    import time

    from fastmvs_cli.depth import depth_camera, infer_two_pass
    from fastmvs_cli.views import check_config, plan_view

    check_config(view_config)
    plan = plan_view(scene, view, view_config, sources=list(sources) if sources else None)
    t0 = time.perf_counter()
    maps, plan = infer_two_pass(model, scene, plan)
    seconds = {**model.stage_times, "network": time.perf_counter() - t0}
    depth = maps.pop("refined_depth")
    return DepthEstimate(depth, maps.pop("confidence"), depth_camera(plan, depth.shape), plan, maps, seconds)


def compute_depth_maps(scene, model, workspace: str | Path | None = None, view_config: ViewConfig = ViewConfig(),
                       views: Sequence[str | int] | None = None, sources: Sequence[str | int] | None = None,
                       config: ReconstructConfig = ReconstructConfig(), progress=None):
    """Depth maps of ``scene``'s views into ``WORKSPACE/depth/`` (default ``scene.workspace``): every
    registered view with sources, or the ``views`` named (image names or ids; ``sources`` then
    chooses their sources). Resumable: views whose files were made with the same settings are
    skipped unless ``config.overwrite``. progress(stage, done, total, message) is called per view.
    -> :class:`fastmvs_cli.reconstruct.DepthRun` (the plans computed, counts, per-view results)."""
    from fastmvs_cli import workspace as wspace
    from fastmvs_cli.errors import ViewError
    from fastmvs_cli.reconstruct import compute_depth_maps as compute
    from fastmvs_cli.views import check_config, plan_view, plan_views

    check_config(view_config)
    keys = list(sources) if sources else None
    if views is not None:
        plans = [plan_view(scene, v, view_config, sources=keys) for v in views]
    else:
        plans = plan_views(scene, view_config)
    if not plans:
        raise ViewError(f"{scene.model_path}: no registered image shares sparse points with another, so no view "
                        "has source views; check the COLMAP model (its points and their tracks)")
    ws = Path(workspace) if workspace is not None else Path(scene.workspace)
    with wspace.session(ws):
        return compute(scene, plans, model, ws, config, progress)


def adapt_model(scene, model, workspace: str | Path | None = None, view_config: ViewConfig = ViewConfig(),
                config: AdaptConfig = AdaptConfig(), progress=None, depth_views: int | None = None):
    """``model`` (a DepthEstimator) fine-tuned on ``scene``'s own views with the photometric loss,
    within ``config``'s budget, each view with the sources, depth range and turns ``view_config``
    plans for it (fastmvs_cli.adapt: held-out views decide when to stop and whether the adapted
    weights are kept). The weights and their record go to ``WORKSPACE/adapt/`` (default
    ``scene.workspace``); a rerun with the same weights, settings and plans reuses them. ``model``
    is left as it is. -> :class:`fastmvs_cli.adapt.AdaptResult` (``.estimator`` for
    :func:`compute_depth_maps`, ``.adapted``, ``.record``, ``.message``). ``depth_views``: how many
    views will be computed with it (default all; the budget leaves time for their extra passes)."""
    from fastmvs_cli import workspace as wspace
    from fastmvs_cli.adapt import adapt_estimator, check_config as check_adapt
    from fastmvs_cli.views import check_config, plan_views

    check_config(view_config)
    check_adapt(config)
    ws = Path(workspace) if workspace is not None else Path(scene.workspace)
    with wspace.session(ws):
        return adapt_estimator(scene, plan_views(scene, view_config), model, ws, config, progress, depth_views)


@dataclass
class FusedPoints:
    """The fused cloud: xyz [N, 3] world points, rgb [N, 3] uint8, normals [N, 3] (world, unit);
    ply: the file written (None with ``ply=False``); totals: pixels kept by each filter; stats: per
    reference view (ViewStats)."""

    xyz: np.ndarray
    rgb: np.ndarray
    ply: Path | None
    totals: dict[str, int]
    stats: list = field(default_factory=list)
    seconds: float = 0.0
    normals: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xyz)


def fuse(workspace: str | Path | None = None, project: str | Path | None = None, images: str | Path | None = None,
         config: FuseConfig = FuseConfig(), view_config: ViewConfig = ViewConfig(),
         scene_config: SceneConfig | None = None, ply: bool = True, device: Any = "auto", progress=None,
         scene=None) -> FusedPoints:
    """Fuse the depth maps of ``WORKSPACE/depth/`` into one cloud (fusion.run_fuse: photometric and
    geometric filters; each view checked against the sources its depth map was made with).

    scene: the loaded Scene the depth maps were made from (e.g. the one given to
    :func:`compute_depth_maps`); then project, images and scene_config are not read and the
    workspace defaults to ``scene.workspace``. Without it, project, images and scene_config default
    to what the workspace's settings.json records (``reconstruct`` writes it; without one the
    project is the workspace's parent folder and the scene options the defaults).
    ply: also write ``WORKSPACE/fused.ply`` and ``fused.json``; progress(stats) is called after each
    view (fusion.ViewStats)."""
    import contextlib

    from fastmvs_cli import fusion
    from fastmvs_cli import workspace as wspace
    from fastmvs_cli.errors import ProjectError
    from fastmvs_cli.scene import load_scene as read_scene
    from fastmvs_cli.scene import verify_images

    fusion.check_config(config)
    if workspace is None and scene is None:
        raise ProjectError("fuse: pass the workspace (a folder with depth/) or the scene its depth maps were made from")
    ws = Path(workspace) if workspace is not None else Path(scene.workspace)
    if scene is None and project is None:
        recorded = wspace.recorded_project(ws)
        if recorded is None and not (ws.parent / "sparse").exists():
            raise ProjectError(f"{ws}: no settings.json names its project; pass project= (the COLMAP project "
                               "the depth maps were made from) or scene=")
        project, images = recorded or (ws.parent, images)
    with wspace.session(ws) if ply else contextlib.nullcontext():
        if scene is None:
            scfg = scene_config if scene_config is not None else wspace.recorded_scene_config(ws)
            scene = read_scene(Path(project), images=images and Path(images), workspace=ws, config=scfg, write=ply)
        verify_images(scene)
        res = fusion.run_fuse(scene, config, ws, device=device, view_config=view_config, progress=progress, write=ply)
    c = res.cloud
    return FusedPoints(c.xyz, c.rgb, res.path, res.totals, res.cloud_stats, res.seconds, c.normals)


def reconstruct(project: str | Path, output: str | Path | None = None, *, model=None,
                images: str | Path | None = None, scene_config: SceneConfig = SceneConfig(),
                view_config: ViewConfig = ViewConfig(), fuse_config: FuseConfig = FuseConfig(),
                config: ReconstructConfig = ReconstructConfig(), network: NetworkConfig = NetworkConfig(),
                adapt: bool | AdaptConfig = False, progress=None, ray_address: str | None = None,
                ray: RayConfig | None = None):
    """The whole job on a COLMAP project: depth for every registered view (resumable), fusion into
    ``OUTPUT/fused.ply`` (OUTPUT: default PROJECT/fastmvs), settings.json and reconstruct.json.

    model: a DepthEstimator from :func:`load_model`, reused as is (load it once for many
    projects); None loads ``network``'s weights, device and precision for this call.
    adapt: True (AdaptConfig's defaults) or an AdaptConfig: before the depth stage, the weights are
    fine-tuned on the project's own views (:func:`adapt_model`; the result's ``adapt`` says what
    was decided).
    ray_address: ``"local"``, ``"auto"`` or ``"ray://host:10001"`` runs the depth and fusion stages
    on Ray (the ``[ray]`` extra; the same files as a local run); ``ray``: a RayConfig for the rest
    (actors, views per call, ...), its address overridden by ``ray_address`` when given.
    -> :class:`fastmvs_cli.reconstruct.ReconstructResult` (counts, seconds per stage, the PLY)."""
    from fastmvs_cli.reconstruct import run_reconstruct

    return run_reconstruct(Path(project), images and Path(images), output and Path(output), scene_config,
                           view_config, network, fuse_config, config, progress=progress, estimator=model,
                           adapt=AdaptConfig() if adapt is True else (adapt or None), ray_address=ray_address,
                           ray_config=ray or RayConfig())
