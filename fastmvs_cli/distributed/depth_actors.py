"""The depth stage on Ray: a pool of actors, each with the model loaded once and its own feature cache.

The driver plans every view (as locally), skips the finished ones, orders the rest for the
feature cache (:func:`fastmvs_cli.reconstruct.feature_cache_order`) and cuts that order into groups
of ``RayConfig.group_views`` consecutive views, which share most of their images. Ray's ActorPool
hands each group to an idle actor; at most two groups per actor are submitted at a time, so what
the driver holds does not grow with the number of views. An actor returns the maps of its group
through the object store, with each view's preview PNG already encoded (the costliest part of
writing a view), and the driver writes the local run's files with
:func:`fastmvs_cli.depth.write_view_outputs`, each atomic, so the workers need no access
to the workspace. With ``images="ship"`` the driver sends the encoded image files of a
group along with it; with ``"path"`` the actors read them from the project.

The same inputs, weights and torch thread count give the same floats, so the files equal the
local run's; a killed actor is restarted by Ray (``max_restarts``) and its calls retried
(``max_task_retries``), which repeats the computation of the lost group and changes nothing.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fastmvs_cli.config import RayConfig, ReconstructConfig

log = logging.getLogger("fastmvs")

#: Maps an actor sends back per view (plus the --save-stages ones).
RESULT_KEYS = ("refined_depth", "confidence")


@dataclass
class PoolCache:
    """Feature-cache counts summed over the actors (as FeatureCache.hits / .misses)."""

    hits: int = 0
    misses: int = 0


@dataclass
class RayDepthRun:
    """What :func:`compute_depth_maps` did (the fields of reconstruct.DepthRun, plus transfers)."""

    computed: list
    skipped: int
    redone: int
    cache: PoolCache | None = None
    actors: int = 0
    image_bytes: int = 0  # encoded image files sent through the object store
    result_bytes: int = 0  # maps sent back through the object store
    seconds: dict = field(default_factory=dict)  # actor-side seconds: network, total per call


def lean_view(view):
    """The view without its sparse observations (the network needs none): what travels per view."""
    return dataclasses.replace(view, point3D_ids=np.zeros(0, np.int64), keypoints_uv=np.zeros((0, 2)))


def lean_plan(plan):
    """``plan`` with lean views, made afresh for each group sent (not kept on the driver: a cache of
    them grew with the views)."""
    return dataclasses.replace(plan, ref=lean_view(plan.ref), sources=[(lean_view(v), s) for v, s in plan.sources])


def lean_scene(scene):
    """The scene without views or points: what an actor needs (its config, load_image)."""
    return dataclasses.replace(scene, views=[], point_ids=np.zeros(0, np.int64), points_xyz=np.zeros((0, 3)),
                               points_rgb=None, points_error=None, track_length=None, _cache={})


def model_spec(estimator) -> dict:
    """What rebuilds ``estimator`` (a DepthEstimator) in an actor: settings, CPU weights, how it runs
    (NetworkRun.settings: precision, tuning, Gauss-Newton steps), weights id and file (and the base
    weights' id of adapted ones, and the spec of the estimator's alternative, if any)."""
    alt = estimator.alternative
    return {"settings": estimator.settings, "run": estimator.run.settings(),
            "weights_id": estimator.weights_id, "weights_file": estimator.weights_file,
            "adapted_from": estimator.adapted_from, "choice_window": estimator.choice_window,
            "choice_margin": estimator.choice_margin, "choice_max_size": estimator.choice_max_size,
            "spatial": estimator.spatial, "mirrored": estimator.mirrored,
            "alternative": model_spec(alt) if alt is not None else None,
            "state": {k: v.detach().cpu() for k, v in estimator.model.state_dict().items()}}


def build_estimator(spec: dict, device):
    """The DepthEstimator of :func:`model_spec` on ``device``, its network in eval mode (as
    estimator.load_estimator leaves it)."""
    from fastmvs_cli.estimator import DepthEstimator
    from fastmvs_cli.network import FastMVSNet

    model = FastMVSNet(spec["settings"])  # as weights.load_model builds it
    model.load_state_dict(spec["state"], strict=True)
    alt = spec["alternative"]
    return DepthEstimator(model.to(device).eval(), spec["settings"], device, spec["weights_id"], spec["weights_file"],
                          spec["run"].settings(), adapted_from=spec["adapted_from"],
                          alternative=build_estimator(alt, device) if alt is not None else None,
                          choice_window=spec["choice_window"], choice_margin=spec["choice_margin"],
                          choice_max_size=spec["choice_max_size"],
                          spatial=spec["spatial"], mirrored=spec["mirrored"])


class ShippedImages:
    """A scene whose ``load_image`` decodes the image files sent with a call (when there are any)
    instead of reading the project; everything else is the scene's."""

    def __init__(self, scene):
        self.scene = scene
        self.files: dict[int, bytes] = {}  # image id -> encoded file

    def __getattr__(self, name):
        return getattr(self.scene, name)

    def load_image(self, view) -> np.ndarray:
        """[H, W, 3] uint8 BGR at network size, as Scene.load_image."""
        import cv2

        from fastmvs_cli.errors import ProjectError
        from fastmvs_cli.scene import fit_image

        data = self.files.get(view.image_id)
        if data is None:
            return self.scene.load_image(view)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if img is None:
            raise ProjectError(f"{view.path}: cannot decode the image sent to the worker; replace it")
        return fit_image(img, view, self.scene.config.pad)


class DepthWorker:
    """One actor: the estimator on its device, a feature cache, and :meth:`run` for a group of views."""

    def __init__(self, device_name: str, threads: int, capacity: int):
        self.device_name, self.threads, self.capacity = device_name, threads, capacity
        self.estimator = None

    def _setup(self, shared: list) -> None:
        """Load the model and make the cache, once per process. shared: [ObjectRef of
        model_spec(...), ObjectRef of lean_scene(...)]; they come with every call, so an actor that
        Ray restarted after its process died sets itself up again from its first retried call."""
        import ray
        import torch

        from fastmvs_cli.depth import FeatureCache

        spec, scene = ray.get(shared)
        torch.set_num_threads(self.threads)
        self.estimator = build_estimator(spec, torch.device(self.device_name))
        self.estimator.reuse_buffers()          # the same buffers for every view, as the local run
        self.scene = ShippedImages(scene)
        self.cache = FeatureCache(self.estimator, self.scene, self.capacity)

    def pid(self) -> int:
        import os

        return os.getpid()

    def run(self, shared: list, plans: list, files: dict | None = None, save_stages: bool = False) -> dict:
        """Depth of each plan (infer_two_pass). -> {"views": [(plan of the last pass, {key: map
        [h, w] float32}, preview PNG bytes)], "hits", "misses" (this call's feature cache counts),
        "seconds"}."""
        from fastmvs_cli.depth import STAGE_FILES, infer_two_pass, preview_png

        t0 = time.perf_counter()
        if self.estimator is None:
            self._setup(shared)
        self.scene.files = files or {}
        hits, misses = self.cache.hits, self.cache.misses
        self.cache.expect(plans)
        keys = RESULT_KEYS + (tuple(STAGE_FILES) if save_stages else ())
        out = []
        for plan in plans:
            maps, last = infer_two_pass(self.estimator, self.scene, plan, self.cache)
            out.append((last, {k: maps[k] for k in keys if k in maps}, preview_png(last, maps["refined_depth"], maps["confidence"])))
        self.scene.files = {}
        return {"views": out, "hits": self.cache.hits - hits, "misses": self.cache.misses - misses,
                "seconds": time.perf_counter() - t0}


def failed_as_one_line(ray, get, what: str):
    """``get()``, with a Ray failure (a worker lost beyond its retries, a node gone) as one RayError
    line; errors of fastmvs itself (a bad image) pass as they are."""
    from fastmvs_cli.distributed.cluster import RayError
    from fastmvs_cli.errors import FastMVSError

    try:
        return get()
    except ray.exceptions.RayError as exc:
        cause = getattr(exc, "cause", None)
        if isinstance(cause, FastMVSError):             # the worker's own one-line error
            raise cause from None
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise RayError(f"{what} failed on Ray ({first}); the finished views' files are kept: rerun to go on") from None


def compute_depth_maps(scene, plans: list, estimator, workspace: Path, device, config: ReconstructConfig = ReconstructConfig(),
                       progress=None, ray_config: RayConfig = RayConfig(address="local")) -> RayDepthRun:
    """reconstruct.compute_depth_maps on a Ray actor pool (Ray must be connected:
    :func:`fastmvs_cli.distributed.cluster.connected`). ``device``: --device ('auto', 'cpu',
    'cuda'), not the driver's resolved device (a head node without a GPU may drive GPU workers):
    the actors take a GPU each when the cluster has GPUs, unless it is 'cpu'."""
    import torch

    from fastmvs_cli.depth import made_with, write_view_outputs
    from fastmvs_cli.distributed.cluster import RayError, actor_count, import_ray, use_gpus
    from fastmvs_cli.reconstruct import feature_cache_order, pending_message, pending_plans

    ray = import_ray()
    from ray.util import ActorPool

    tell = progress or (lambda *a: None)
    out_dir = Path(workspace) / "depth"
    todo, skipped, redone = pending_plans(scene, plans, estimator, out_dir, config.overwrite)
    tell("depth", 0, len(todo), pending_message(skipped, redone))
    run = RayDepthRun([], skipped, redone)
    if not todo:
        return run
    todo = feature_cache_order(todo, config.feature_cache)
    gpus = use_gpus(str(device))
    if str(device).startswith("cuda") and not gpus:
        raise RayError(f"--device {device}: the Ray cluster has no GPU; use --device auto or cpu, or add GPU nodes")
    n_actors = min(actor_count(ray_config, gpus), -(-len(todo) // ray_config.group_views))
    threads = ray_config.threads or torch.get_num_threads()
    opts = dict(num_cpus=1, num_gpus=1 if gpus else 0, max_restarts=ray_config.retries,
                max_task_retries=ray_config.retries)
    spec_ref, scene_ref = ray.put(model_spec(estimator)), ray.put(lean_scene(scene))
    worker = ray.remote(DepthWorker).options(**opts)
    shared = [spec_ref, scene_ref]
    actors = [worker.remote("cuda" if gpus else "cpu", threads, config.feature_cache)
              for _ in range(n_actors)]
    run.actors = n_actors
    by_name = {p.ref.name: p for p in todo}  # the driver's own plans: nothing per view is kept from the results
    groups = (todo[i:i + ray_config.group_views] for i in range(0, len(todo), ray_config.group_views))
    ship = ray_config.images == "ship"
    cache = PoolCache()

    def submit(pool: ActorPool) -> bool:
        group = next(groups, None)
        if group is None:
            return False
        files = None
        if ship:
            ids = {v.image_id: v for p in group for v in p.views}
            files = {i: Path(v.path).read_bytes() for i, v in ids.items()}
            run.image_bytes += sum(len(b) for b in files.values())
        lean = [lean_plan(p) for p in group]
        pool.submit(lambda a, g: a.run.remote(shared, *g), (lean, files, config.save_stages))
        return True

    pool = ActorPool(actors)
    for _ in range(2 * n_actors):
        if not submit(pool):
            break
    t0, done = time.perf_counter(), 0
    try:
        while pool.has_next():
            res = failed_as_one_line(ray, pool.get_next_unordered, "a depth actor")
            submit(pool)
            cache.hits += res["hits"]
            cache.misses += res["misses"]
            run.seconds["actors"] = run.seconds.get("actors", 0.0) + res["seconds"]
            for plan, maps, png in res["views"]:
                run.result_bytes += sum(m.nbytes for m in maps.values()) + len(png)
                mine = by_name[plan.ref.name]  # written with the actor's plan (a second pass narrows its range), as locally
                write_view_outputs(out_dir, plan, maps, config.save_stages, made_with(mine, estimator, scene.config.pad),
                                   preview=png)
                run.computed.append(mine)
                done += 1
                rate = done / max(time.perf_counter() - t0, 1e-9)
                tell("depth", done, len(todo), f"{plan.ref.name}  {rate:.2f} views/s on {n_actors} actors")
    finally:
        for a in actors:
            ray.kill(a)
    run.cache = cache
    return run
