"""Fusion on Ray: one task per reference view, merged on the driver into the local run's PLY.

A reference view's points depend only on its own maps and its neighbours' maps
(:func:`fastmvs_cli.fusion.fuse_views` with ``refs=[stem]``), so the driver submits one task per
view in :func:`fastmvs_cli.fusion.cache_friendly_order` (the local order of the points), at most
``RayConfig.fuse_window`` at a time, and appends each view's points to the PLY in that order as
they arrive: the same bytes as :func:`fastmvs_cli.fusion.write_ply` of the local run. Each
view's inputs are put into the object store once, when a task first needs them, and released
after the last task that needs them; with ``images="path"`` they are file paths instead (the
tasks read the maps and the colour image themselves).

Driver memory: the window's maps and points and one record per view (its counts), not the cloud:
the points go to a temporary body file, which is copied behind the header at the end.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections import deque
from pathlib import Path

import numpy as np

from fastmvs_cli.config import FuseConfig, RayConfig, ViewConfig

log = logging.getLogger("fastmvs")


def fuse_one(config: FuseConfig, device: str, threads: int, ref, colour, *neighbours):
    """One reference view's points (a Ray task): ``ref`` and ``neighbours`` are FuseInputs (arrays
    or paths), ``colour`` the reference's BGR image [h, w, 3] or None (then ``ref.image``).
    -> (points [M] fusion.VERTEX records, ViewStats)."""
    import dataclasses

    import torch

    from fastmvs_cli.fusion import fuse_views

    torch.set_num_threads(threads)
    if colour is not None:
        ref = dataclasses.replace(ref, image=colour)
    items = [_writable(it) for it in (ref, *neighbours)]
    cloud = fuse_views(items, config, device, refs=[ref.stem])
    return cloud.vertices, cloud.stats[0]


def _writable(item):
    """The FuseInput with its arrays copied (object-store arrays are read-only; torch warns on them)."""
    import dataclasses

    from fastmvs_cli.depth_io import DepthCamera

    arrays = {k: np.array(getattr(item, k)) for k in ("depth", "conf") if isinstance(getattr(item, k), np.ndarray)}
    if isinstance(item.camera, DepthCamera):
        arrays["camera"] = dataclasses.replace(item.camera, K=np.array(item.camera.K),
                                               cam_from_world=np.array(item.camera.cam_from_world))
    return dataclasses.replace(item, **arrays) if arrays else item


def shipped_input(item):
    """The FuseInput with its maps and camera read into memory (for workers that cannot see them)."""
    import dataclasses

    from fastmvs_cli.depth_io import read_cam_txt, read_pfm

    return dataclasses.replace(item, depth=read_pfm(Path(item.depth)), conf=read_pfm(Path(item.conf)),
                               camera=read_cam_txt(Path(item.camera)), image=None)


class PlyStream:
    """fusion.write_ply's file, written view by view: the records go to a temporary body file and
    :meth:`finish` writes the header with the final count and the body behind it, atomically."""

    def __init__(self, path: Path):
        from fastmvs_cli.depth_io import atomic_path

        self.path = Path(path)
        self.body = atomic_path(self.path)
        self.fh = open(self.body, "wb")
        self.count = 0

    def append(self, vertices: np.ndarray) -> None:
        """Points ([M] fusion.VERTEX records) behind the ones written so far."""
        from fastmvs_cli.fusion import VERTEX

        np.ascontiguousarray(vertices, VERTEX).tofile(self.fh)
        self.count += len(vertices)

    def finish(self) -> Path:
        from fastmvs_cli.depth_io import atomic_file
        from fastmvs_cli.fusion.ply import ply_header_bytes

        self.fh.close()
        with atomic_file(self.path) as tmp:
            with open(tmp, "wb") as out, open(self.body, "rb") as body:
                out.write(ply_header_bytes(self.count))
                shutil.copyfileobj(body, out, 2**22)
        return self.path

    def close(self) -> None:
        """Remove the body file (after finish, or when the run failed)."""
        self.fh.close()
        self.body.unlink(missing_ok=True)


def fuse_inputs(scene, config: FuseConfig, workspace: Path | None, view_config: ViewConfig,
                neighbours: dict[str, list[str]] | None):
    """(workspace, FuseInputs by stem, reference stems in the local order): what fusion.run_fuse
    fuses (fusion.run.prepare_fuse, with its checks and warnings), in fuse_views' order."""
    from fastmvs_cli.fusion import FusionError, cache_friendly_order, check_neighbour_counts
    from fastmvs_cli.fusion.run import prepare_fuse

    ws, items, _ = prepare_fuse(scene, config, workspace, view_config, None, neighbours)
    by_stem = {it.stem: it for it in items}
    if len(by_stem) != len(items):
        raise FusionError("two fusion inputs share a stem; stems must be unique")
    refs = list(by_stem)
    check_neighbour_counts(config, {s: [n for n in by_stem[s].neighbours if n != s] for s in refs})
    return ws, by_stem, cache_friendly_order(refs, {s: by_stem[s].neighbours for s in refs})


def run_fuse(scene, config: FuseConfig = FuseConfig(), workspace: Path | None = None, device: str = "cpu",
             view_config: ViewConfig = ViewConfig(), neighbours: dict[str, list[str]] | None = None, progress=None,
             ray_config: RayConfig = RayConfig(address="local")):
    """fusion.run_fuse (all views with depth maps) as Ray tasks: the same fused.ply and fused.json
    counts. Ray must be connected. ``device``: --device ('auto', 'cpu', 'cuda'), as for the depth
    actors: the tasks take ``RayConfig.fuse_gpu_share`` of a GPU each and fuse there when the
    cluster has GPUs, unless it is 'cpu' (the CPU tasks write the local CPU run's bytes).
    -> fusion.FuseResult, with ``transfer_bytes`` (through the object store)."""
    import torch

    from fastmvs_cli.depth_io import stem_of
    from fastmvs_cli.distributed.cluster import RayError, import_ray, use_gpus
    from fastmvs_cli.distributed.depth_actors import failed_as_one_line
    from fastmvs_cli.fusion import FuseResult, ViewColour, check_config, warn_if_sparse
    from fastmvs_cli.fusion.cloud import totals_of
    from fastmvs_cli.fusion.run import raise_if_empty, write_fused_json

    ray = import_ray()
    check_config(config)
    ws, by_stem, order = fuse_inputs(scene, config, workspace, view_config, neighbours)
    view_of = {stem_of(v.name): v for v in scene.views}
    ship = ray_config.images == "ship"
    threads = ray_config.threads or torch.get_num_threads()
    gpus = use_gpus(str(device))
    if str(device).startswith("cuda") and not gpus:
        raise RayError(f"--device {device}: the Ray cluster has no GPU; use --device auto or cpu, or add GPU nodes")
    dev = "cuda" if gpus else "cpu"  # in a task Ray makes its GPU cuda:0
    task = ray.remote(fuse_one).options(num_cpus=1, num_gpus=ray_config.fuse_gpu_share if gpus else 0,
                                        max_retries=ray_config.retries)
    needed = [[s] + [n for n in by_stem[s].neighbours if n != s] for s in order]
    last_use = {s: k for k, stems in enumerate(needed) for s in stems}
    refs: dict = {}                                  # stem -> ObjectRef of its FuseInput (while needed)
    shapes: dict = {}                                # stem -> (h, w) of its maps (shipped inputs)
    sent = [0]
    loads = [0]

    def put(stem: str):
        if stem not in refs:
            item = by_stem[stem]
            if ship:
                item = shipped_input(item)
                shapes[stem] = item.depth.shape
                sent[0] += item.depth.nbytes + item.conf.nbytes
            refs[stem] = ray.put(item)
        return refs[stem]

    def submit(k: int):
        stem = order[k]
        args = [put(s) for s in needed[k]]
        colour = None                                # path mode: the task reads ref.image (a ViewColour)
        if ship:
            colour = ViewColour(view_of[stem])(*shapes[stem])
            sent[0] += colour.nbytes
        loads[0] += len(args)
        return task.remote(config, dev, threads, args[0], colour, *args[1:])

    t0 = time.perf_counter()
    ply = PlyStream(ws / "fused.ply")
    stats = []
    try:
        window: deque = deque()
        nxt = 0
        while nxt < len(order) or window:
            while nxt < len(order) and len(window) < ray_config.fuse_window:
                window.append((nxt, submit(nxt)))
                nxt += 1
            k, ref = window.popleft()                # in order: the points' order is the local one
            vertices, st = failed_as_one_line(ray, lambda: ray.get(ref), "a fusion task")
            sent[0] += vertices.nbytes
            ply.append(vertices)
            stats.append(st)
            for s in needed[k]:
                if last_use[s] == k:
                    refs.pop(s, None)
            log.info("fuse %s: %d with depth, %d photometric, %d geometric (%d neighbours)",
                     st.stem, st.with_depth, st.photometric, st.geometric, st.neighbours)
            if progress is not None:
                progress(st)
        seconds = time.perf_counter() - t0
        warn_if_sparse(stats, config)
        raise_if_empty(ply.count, config)
        out = ply.finish()
    finally:
        ply.close()
    json_path = write_fused_json(ws / "fused.json", config, view_config, stats, seconds, loads[0])
    log.info("fused %d points from %d views in %.2f s on Ray -> %s", ply.count, len(stats), seconds, out)
    return FuseResult(out, json_path, stats, totals_of(stats), seconds, transfer_bytes=sent[0])
