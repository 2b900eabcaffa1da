"""The whole job: scene -> views -> depth for every registered image -> fusion -> summary.

Resumable: a view whose depth files already exist, are valid and were made with the same settings
(``depth.made_with``: weights, precision, sources, depth range) is skipped (unless ``overwrite``);
each file is written under a temporary name and renamed, so a run killed at any moment leaves only
whole files, and the next run finishes the job. Fusion reads only files, so a
resumed run gives the same PLY. Every image is a source of several reference views: its feature
maps are computed once per run and kept in a bounded cache (:class:`fastmvs_cli.depth.FeatureCache`).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Callable

from fastmvs_cli.config import (AdaptConfig, FuseConfig, NetworkConfig, RayConfig, ReconstructConfig, SceneConfig,
                                ViewConfig)
from fastmvs_cli.depth import (FeatureCache, load_scene_within_memory, made_with, made_with_matches, outputs_valid,
                               resolve_device, run_depth)
from fastmvs_cli.devices import precision_name
from fastmvs_cli.json_io import write_json
from fastmvs_cli.workspace import SETTINGS_NAME

log = logging.getLogger("fastmvs")

#: progress(stage, done, total, message): the CLI draws bars from it.
Progress = Callable[[str, int, int, str], None]


@dataclass
class ReconstructResult:
    """What a reconstruct run did (for the summary table and JSON)."""

    workspace: Path
    ply: Path
    views: int
    computed: int
    skipped: int
    points: int
    seconds: dict[str, float] = field(default_factory=dict)  # stage -> seconds
    seconds_per_view: float = 0.0  # depth stage, computed views only
    device: str = "cpu"
    fuse_totals: dict = field(default_factory=dict)
    feature_cache: tuple[int, int] = (0, 0)  # (hits, misses)
    undistorted: bool = False
    registered: int = 0  # registered images in the model
    skipped_views: dict[str, str] = field(default_factory=dict)  # image name -> why it has no depth map
    poor_views: dict[str, str] = field(default_factory=dict)  # image name -> where its depth range came from
    turns: dict[int, int] = field(default_factory=dict)  # quarter turns (0-3) -> reference views turned so
    adapt: dict = field(default_factory=dict)  # --adapt: result, message, weights, reused ({} when off)
    ray: dict = field(default_factory=dict)  # on Ray: actors, images, bytes through the object store (depth, fusion)
    ranges: dict = field(default_factory=dict)  # range_counts of the plans


def feature_cache_order(plans: list, capacity: int) -> list:
    """Reference views reordered for the depth stage's FeatureCache, so that each one reuses as
    many cached images as possible (fusion.cache_friendly_order does this for fusion's depth-map
    cache by walking neighbours): greedy, the next plan is the one with most of its views among the
    ``capacity`` most recently used images (ties: the original order). On DTU scan65 (49 views, 5 each, capacity 12) with the cache's
    eviction rule this cuts the feature computations from 96 to 55 (49 is the least possible).
    The order changes no result: every view's depth is computed from the same inputs."""
    users: dict[int, set[int]] = {}                 # image id -> indices of the plans that use it
    for i, p in enumerate(plans):
        for v in p.views:
            users.setdefault(v.image_id, set()).add(i)
    left = set(range(len(plans)))
    order: list = []
    recent: list[int] = []
    while left:
        candidates = set().union(*(users[k] for k in recent)) & left if recent else set()
        if candidates:
            best = max(candidates, key=lambda i: (sum(v.image_id in recent for v in plans[i].views), -i))
        else:
            best = min(left)
        left.discard(best)
        order.append(plans[best])
        for v in plans[best].views:
            if v.image_id in recent:
                recent.remove(v.image_id)
            recent.append(v.image_id)
        recent = recent[-capacity:]
    return order


def turn_counts(plans: list) -> dict[int, int]:
    """Reference views by quarter turns before the network: {0: n0, 1: n90, 2: n180, 3: n270}."""
    out = {q: 0 for q in range(4)}
    for p in plans:
        out[p.quarters % 4] += 1
    return out


def range_counts(plans: list) -> dict[str, int]:
    """The depth ranges planned: views sampled in inverse depth, and the views (and sparse points) whose
    separated tails were left out of the range or kept in it (views.DepthRange.tails)."""
    tails = [p.depth.tails for p in plans]
    return {"views": len(plans), "inverse": sum(p.depth.sampling == "inverse" for p in plans),
            "left_out_views": sum(t[0] + t[1] > 0 for t in tails), "left_out_points": sum(t[0] + t[1] for t in tails),
            "kept_views": sum(t[2] + t[3] > 0 for t in tails), "kept_points": sum(t[2] + t[3] for t in tails)}


@dataclass
class DepthRun:
    """What :func:`compute_depth_maps` did: the plans computed (in the order run), views skipped."""

    computed: list
    skipped: int
    redone: int
    cache: object = None  # the FeatureCache used (None when nothing was computed)
    results: list = field(default_factory=list)  # a depth.DepthResult per computed plan, in that order


def pending_plans(scene, plans: list, estimator, out_dir: Path, overwrite: bool) -> tuple[list, int, int]:
    """(plans to compute, skipped, redone): views whose files in ``out_dir`` are valid and were made
    with the same settings are skipped unless ``overwrite``; redone: valid files made otherwise
    (warned about)."""
    todo, skipped, redone = [], 0, 0
    for p in plans:
        if not overwrite and outputs_valid(out_dir, p.ref.name):
            if made_with_matches(out_dir, p.ref.name, made_with(p, estimator, scene.config.pad)):
                skipped += 1
                continue
            redone += 1
        todo.append(p)
    if redone:
        log.warning("%d views in %s were made with other settings (weights, precision, sources or depth "
                    "range): recomputing them", redone, out_dir)
    return todo, skipped, redone


def pending_message(skipped: int, redone: int) -> str:
    """The depth bar's first message: how many views were already done or are redone."""
    done_msg = [f"{skipped} views already done"] if skipped else []
    return ", ".join(done_msg + ([f"{redone} made with other settings: redone"] if redone else []))


def compute_depth_maps(scene, plans: list, estimator, workspace: Path, config: ReconstructConfig = ReconstructConfig(),
                       progress: Progress | None = None) -> DepthRun:
    """Depth and confidence maps of every plan into ``WORKSPACE/depth/`` with ``estimator`` (a
    :class:`fastmvs_cli.estimator.DepthEstimator`); views whose files are valid and were made with
    the same settings are skipped (unless ``config.overwrite``). With more than one view to compute,
    the views share a FeatureCache and the estimator's reusable buffers (it keeps them for later calls)."""
    tell = progress or (lambda *a: None)
    out_dir = Path(workspace) / "depth"
    todo, skipped, redone = pending_plans(scene, plans, estimator, out_dir, config.overwrite)
    cache = None
    if len(todo) > 1:  # shared between views; one view runs plainly (`fastmvs depth`: a lower peak, the same maps)
        estimator.reuse_buffers()
        cache = FeatureCache(estimator, scene, config.feature_cache)
        todo = feature_cache_order(todo, config.feature_cache)
        cache.expect(todo)
    tell("depth", 0, len(todo), pending_message(skipped, redone))
    results = []
    for k, plan in enumerate(todo):
        results.append(run_depth(scene, plan, estimator, workspace, save_stages=config.save_stages, overwrite=True,
                                 cache=cache))
        tell("depth", k + 1, len(todo), plan.ref.name)
    return DepthRun(todo, skipped, redone, cache, results)


def check_options(scene_config: SceneConfig, view_config: ViewConfig, network: NetworkConfig,
                  fuse_config: FuseConfig):
    """Refuse any option that cannot work before the first thing is computed (a bad --eta must not
    wait for every depth map). -> the torch device of ``network.device``."""
    from fastmvs_cli import fusion, scene, views
    from fastmvs_cli.devices import resolve_precision
    from fastmvs_cli.estimator import check_gn_steps

    scene.check_config(scene_config)
    views.check_config(view_config)
    fusion.check_config(fuse_config)
    check_gn_steps(network.gn_steps)
    device = resolve_device(network.device)
    resolve_precision(network.precision, device)
    return device


def run_reconstruct(project: Path, images: Path | None = None, workspace: Path | None = None,
                    scene_config: SceneConfig = SceneConfig(), view_config: ViewConfig = ViewConfig(),
                    network: NetworkConfig = NetworkConfig(), fuse_config: FuseConfig = FuseConfig(),
                    config: ReconstructConfig = ReconstructConfig(),
                    progress: Progress | None = None, estimator=None, ray_address: str | None = None,
                    ray_config: RayConfig = RayConfig(), adapt: AdaptConfig | None = None) -> ReconstructResult:
    """Run every stage on a COLMAP project; returns counts and seconds per stage.

    estimator: a loaded :class:`fastmvs_cli.estimator.DepthEstimator` to use (and reuse across
    projects) instead of loading ``network``'s weights; ``network`` is then not read.
    ``ray_address`` (or ``ray_config.address``): run the depth and fusion stages on Ray
    (fastmvs_cli.distributed: ``"local"``, ``"auto"`` or ``"ray://host:10001"``), with the same files.
    adapt: fine-tune the weights on the project's own views before the depth stage
    (:func:`fastmvs_cli.adapt.adapt_estimator`; the estimator passed in is left as it is).
    Before any work: every option, the project, the workspace (a writable folder, locked for this
    run: a second run on it is refused) and every image file (complete, of its camera's size) are
    checked, and the temporary files of a killed earlier run are removed. settings.json is
    written with the results, so it always describes the fused.ply beside it."""
    from fastmvs_cli import workspace as wspace
    from fastmvs_cli.estimator import load_estimator
    from fastmvs_cli.scene import workspace_of

    if estimator is not None:
        network = NetworkConfig(device=str(estimator.device), precision=precision_name(estimator.precision),
                                weights=estimator.weights_file and str(estimator.weights_file),
                                gn_steps=estimator.run.gn_steps, spatial_propagation=bool(estimator.spatial.sweeps))
    check_options(scene_config, view_config, network, fuse_config)
    if adapt is not None:
        from fastmvs_cli.adapt import check_config

        check_config(adapt)
    ray_config = dataclasses.replace(ray_config, address=ray_address or ray_config.address)
    if ray_config.address is not None:
        from fastmvs_cli import distributed

        distributed.import_ray()
        distributed.check_config(ray_config)
    ws = workspace_of(project, images, workspace)
    t = time.perf_counter()
    # The model is loaded even when every view may be done: which weights and precision made a
    # depth map is part of its made_with file, and a view made otherwise is redone.
    if estimator is None:
        estimator = load_estimator(network.weights, network.device, network.precision, gn_steps=network.gn_steps,
                                   spatial_propagation=network.spatial_propagation)
    t_model = time.perf_counter() - t
    with wspace.session(ws):
        if ray_config.address is None:
            return _reconstruct(project, images, ws, scene_config, view_config, network, fuse_config, config,
                                progress, estimator, t_model, adapt=adapt)
        with distributed.connected(ray_config) as ray_config:
            return _reconstruct(project, images, ws, scene_config, view_config, network, fuse_config, config,
                                progress, estimator, t_model, ray_config, adapt)


def _reconstruct(project: Path, images: Path | None, workspace: Path, scene_config: SceneConfig,
                 view_config: ViewConfig, network: NetworkConfig, fuse_config: FuseConfig, config: ReconstructConfig,
                 progress: Progress | None, estimator, model_seconds: float,
                 ray_config: RayConfig | None = None, adapt: AdaptConfig | None = None) -> ReconstructResult:
    from fastmvs_cli.errors import ViewError
    from fastmvs_cli.fusion import check_neighbour_counts, plan_neighbours, run_fuse
    from fastmvs_cli.scene import verify_images
    from fastmvs_cli.views import need_two_views, plan_views

    tell = progress or (lambda *a: None)
    device = estimator.device
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    tell("scene", 0, 1, "reading the project")
    scene, scene_config = load_scene_within_memory(project, images, workspace, scene_config, view_config,
                                                   device)  # may lower --max-size, with a warning
    need_two_views(scene)
    verify_images(scene)  # every image complete and of its camera's size, before the first view
    seconds["scene"] = time.perf_counter() - t
    tell("scene", 1, 1, f"{len(scene.views)} views")

    t = time.perf_counter()
    skipped_views: dict[str, str] = {}
    plans = plan_views(scene, view_config, skipped=skipped_views)
    if not plans:
        raise ViewError(f"{scene.model_path}: no registered image shares sparse points with another, so no view "
                        "has source views; check the COLMAP model (its points and their tracks)")
    seconds["views"] = time.perf_counter() - t
    ws = Path(scene.workspace)

    if fuse_config.check_views is None:  # the sources are the neighbours fusion checks
        check_neighbour_counts(fuse_config, {p.ref.name: p.sources for p in plans}, "sources (--num-src)")
    where = f"{device}, {precision_name(estimator.precision)}"
    seconds["load_weights"] = model_seconds
    adapted: dict = {}
    if adapt is not None:
        from fastmvs_cli.adapt import adapt_estimator

        t = time.perf_counter()
        adaptation = adapt_estimator(scene, plans, estimator, ws, adapt, tell)
        estimator = adaptation.estimator
        seconds["adapt"] = time.perf_counter() - t
        adapted = {"result": adaptation.record.get("result", "off"), "message": adaptation.message,
                   "weights": estimator.weights_id, "adapted_from": estimator.adapted_from,
                   "reused": adaptation.reused}
    t = time.perf_counter()
    if ray_config is None:
        depth_run = compute_depth_maps(scene, plans, estimator, ws, config, tell)
    else:
        from fastmvs_cli import distributed

        depth_run = distributed.compute_depth_maps(scene, plans, estimator, ws, network.device, config, tell,
                                                   ray_config)
    seconds["depth"] = time.perf_counter() - t
    todo, cache, skipped = depth_run.computed, depth_run.cache, depth_run.skipped
    per_view = seconds["depth"] / len(todo) if todo else 0.0

    t = time.perf_counter()
    n_views = len(plans)
    tell("fuse", 0, n_views, "")
    done = [0]

    def fuse_progress(stats) -> None:
        done[0] += 1
        tell("fuse", done[0], n_views, stats.stem if hasattr(stats, "stem") else "")

    # Check each view against exactly the sources its depth map was computed with (unless
    # --check-views asks for the K best-scored views instead).
    neighbours = None if fuse_config.check_views is not None else plan_neighbours(plans)
    fuse = run_fuse if ray_config is None else partial(distributed.run_fuse, ray_config=ray_config)
    fused = fuse(scene, fuse_config, ws, device=device, view_config=view_config, neighbours=neighbours,
                 progress=fuse_progress)
    seconds["fuse"] = time.perf_counter() - t
    res = ReconstructResult(ws, fused.path, len(plans), len(todo), skipped, int(fused.totals["geometric"]),
                            seconds, per_view, where, fused.totals,
                            (cache.hits, cache.misses) if cache else (0, 0), scene.undistorted,
                            len(scene.views), skipped_views,
                            {p.ref.name: p.depth.origin for p in plans if p.depth.origin in ("neighbours", "sources")},
                            turn_counts(plans), adapted, ranges=range_counts(plans))
    if ray_config is not None:
        res.ray = {"address": ray_config.address, "images": ray_config.images, "actors": depth_run.actors,
                   "depth_image_bytes": depth_run.image_bytes, "depth_result_bytes": depth_run.result_bytes,
                   "fuse_bytes": getattr(fused, "transfer_bytes", 0)}
    _write_settings(ws, project, images, scene_config, view_config, network, fuse_config, config,
                    adapt)  # with the results
    _write_summary(ws, res)
    return res


def _write_settings(ws: Path, project: Path, images: Path | None, *configs) -> None:
    """The resolved settings of this run, beside the outputs (so a result says how it was made, and
    fuse, export and eval can read the workspace without the options repeated):
    workspace.SETTINGS_SECTIONS."""
    from fastmvs_cli.workspace import settings_record

    write_json(ws / SETTINGS_NAME, settings_record(project, images, *configs))


def _write_summary(ws: Path, res: ReconstructResult) -> None:
    data = {k: (str(v) if isinstance(v, Path) else v) for k, v in res.__dict__.items()}
    write_json(ws / "reconstruct.json", data)
