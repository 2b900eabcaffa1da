"""Our depth maps as a COLMAP dense workspace, so COLMAP's own tools (stereo_fusion, meshers) use them.

Layout written (``OUT`` default ``WORKSPACE/colmap``)::

    OUT/images/<name>                         reference image resized to the depth-map size
    OUT/sparse/{cameras,images,points3D}.bin  PINHOLE cameras at the depth-map resolution
    OUT/stereo/depth_maps/<name>.geometric.bin   pycolmap.DepthMap (photometric filter applied: 0 = none)
    OUT/stereo/normal_maps/<name>.geometric.bin  pycolmap.NormalMap, camera frame, facing the camera
    OUT/stereo/fusion.cfg, OUT/stereo/patch-match.cfg (our neighbours as the source lists)
    OUT/fastmvs_export.json                   what was exported, with which settings

Everything is at the depth-map resolution, so COLMAP's image-to-depth scale factor is 1 (the
network-size images are resized by the same factor as the depth maps; colours match ours).

Pixel centres: COLMAP's MVS code (patch match and fusion) puts the centre of pixel (row, col) at
``(col, row)``, not at ``(col + 0.5, row + 0.5)`` as its sparse code and this project do. The
exported cameras therefore have ``cx - 0.5, cy - 0.5`` (and the 2D points the same shift), so a
depth pixel back-projects to the same 3D point in COLMAP as in :mod:`fastmvs_cli.fusion`.

The sparse model's points only serve COLMAP to find overlapping images. From a Scene its real
sparse points are used; otherwise (or with no observations) points are made from the depth maps:
a grid of pixels of each view, observed in each neighbour where the depths agree within 1 %.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

from fastmvs_cli import geometry
from fastmvs_cli.config import FuseConfig, ViewConfig, to_dict
from fastmvs_cli.depth_io import stem_of
from fastmvs_cli.json_io import write_json
from fastmvs_cli.fusion import (FuseInput, FusionError, load_colour, load_maps, MapCache, check_config,
                                cpu_threads, depth_normals, resolve_device,
                                workspace_inputs)

log = logging.getLogger("fastmvs")

EXPORT_MARKER = "fastmvs_export.json"
INPUT_TYPE = "geometric"


@dataclass
class SparseTracks:
    """Sparse points for the exported model.

    xyz: [P, 3] world points; observations: stem -> (point indices [k] int64, uv [k, 2] float64 in
    depth-map pixels, +0.5 convention).
    """

    xyz: np.ndarray
    observations: dict[str, tuple[np.ndarray, np.ndarray]]


def tracks_from_depth(items: Sequence[FuseInput], config: FuseConfig = FuseConfig(), stride: int = 16,
                      rel_depth: float = 0.01, device: str | torch.device | None = "cpu") -> SparseTracks:
    """Sparse points made from the depth maps: every ``stride``-th pixel of each view with a depth,
    observed in the view and in each neighbour whose depth at the projection agrees within
    ``rel_depth`` (nearest pixel)."""
    dev = resolve_device(device)
    by_stem = {it.stem: it for it in items}
    cache = MapCache(by_stem, config.prob, dev, max([config.cache_maps] + [len(it.neighbours) + 1 for it in items]))
    xyz_all: list[np.ndarray] = []
    obs: dict[str, tuple[list, list]] = {it.stem: ([], []) for it in items}
    n_pts = 0
    with torch.no_grad(), cpu_threads(config.cpu_threads, dev):
        for it in items:
            ref = cache.get(it.stem)
            _, _, h, w = ref.depth.shape
            grid = torch.zeros(h, w, dtype=torch.bool, device=dev)
            grid[stride // 2::stride, stride // 2::stride] = True
            sel = torch.nonzero((grid & (ref.depth[0, 0] > 0)).reshape(-1)).squeeze(1)
            if sel.numel() == 0:
                continue
            xyz_ref = geometry.unproject(ref.depth, ref.K)[0][:, sel]  # [3, k]
            uv_ref = geometry.pixel_grid(h, w, dev)[:2, sel]  # [2, k]
            world = geometry.transform(torch.linalg.inv(ref.cam_from_world).to(xyz_ref.dtype), xyz_ref[None])  # [1, 3, k]
            seen = torch.zeros(sel.numel(), dtype=torch.int32, device=dev)
            per_nb = []
            for s in it.neighbours:
                if s == it.stem:
                    continue
                nb = cache.get(s)
                _, _, hj, wj = nb.depth.shape
                uv, z = geometry.project(geometry.transform(nb.cam_from_world.to(world.dtype), world), nb.K)
                col, row = torch.floor(uv[0, 0]).long(), torch.floor(uv[0, 1]).long()
                inside = (z[0, 0] > 0) & (col >= 0) & (row >= 0) & (col < wj) & (row < hj)
                dj = torch.zeros_like(z[0, 0])
                dj[inside] = nb.depth[0, 0][row[inside], col[inside]]
                ok = inside & (dj > 0) & ((dj - z[0, 0]).abs() < rel_depth * dj)
                seen += ok.to(torch.int32)
                per_nb.append((s, ok, uv[0]))
            keep = seen > 0  # a point needs two observations
            if not keep.any():
                continue
            remap = torch.cumsum(keep.long(), 0) - 1 + n_pts  # new index of each kept point
            obs[it.stem][0].append(remap[keep].cpu().numpy())
            obs[it.stem][1].append(uv_ref[:, keep].T.double().cpu().numpy())
            for s, ok, uv in per_nb:
                m = ok & keep
                obs[s][0].append(remap[m].cpu().numpy())
                obs[s][1].append(uv[:, m].T.double().cpu().numpy())
            xyz_all.append(world[0][:, keep].T.double().cpu().numpy())
            n_pts += int(keep.sum())
    cat = lambda parts, shape: np.concatenate(parts, 0) if parts else np.zeros(shape)
    return SparseTracks(cat(xyz_all, (0, 3)),
                        {s: (cat(p, (0,)).astype(np.int64), cat(u, (0, 2))) for s, (p, u) in obs.items()})


def _write_model(out: Path, views: list[dict], tracks: SparseTracks) -> None:
    """PINHOLE cameras (COLMAP MVS pixel-centre shift), trivial rigs/frames, points with tracks."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    stem_to_id = {}
    for i, v in enumerate(views, start=1):
        K, (h, w) = v["K"], v["shape"]
        cam = pycolmap.Camera(model="PINHOLE", width=w, height=h, camera_id=i,
                              params=[K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5])
        rec.add_camera_with_trivial_rig(cam)
        pids, uv = tracks.observations.get(v["stem"], (np.zeros(0, np.int64), np.zeros((0, 2))))
        img = pycolmap.Image(name=v["name"], keypoints=np.ascontiguousarray(uv - 0.5, np.float64).reshape(-1, 2),
                             camera_id=i, image_id=i)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.asarray(v["cam_from_world"], np.float64)[:3, :4]))
        stem_to_id[v["stem"]] = (i, pids)
    # point -> list of (image id, point2D index)
    elements: dict[int, list] = {}
    for stem, (iid, pids) in stem_to_id.items():
        for k, p in enumerate(pids.tolist()):
            elements.setdefault(p, []).append(pycolmap.TrackElement(iid, k))
    for p, els in elements.items():
        if len(els) >= 2:
            rec.add_point3D(np.asarray(tracks.xyz[p], np.float64), pycolmap.Track(els))
    out.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(out))


def export_colmap_workspace(items: Sequence[FuseInput], out_dir: Path, config: FuseConfig = FuseConfig(),
                            names: dict[str, str] | None = None, tracks: SparseTracks | None = None,
                            device: str | torch.device | None = "cpu", overwrite: bool = True) -> Path:
    """Write ``items`` (depth maps, confidences, cameras, images) as a COLMAP dense workspace.

    names: stem -> image name in COLMAP (default ``<stem>.png``); tracks: sparse points (default
    :func:`tracks_from_depth`). The workspace is built in a temporary sibling folder and moved into
    place at the end, so a failure leaves no half-written workspace. An existing ``out_dir`` is
    replaced only when it is an earlier export (has ``fastmvs_export.json``) and ``overwrite``.
    """
    check_config(config)
    dev = resolve_device(device)
    out_dir = Path(out_dir)
    if out_dir.exists() and (not (out_dir / EXPORT_MARKER).is_file() or not overwrite):
        raise FusionError(f"{out_dir}: exists and is not an earlier fastmvs export; choose another folder")
    names = {it.stem: (names or {}).get(it.stem, f"{it.stem}.png") for it in items}
    if len(set(names.values())) != len(names):
        raise FusionError("two views would get the same COLMAP image name")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    t0 = time.perf_counter()
    try:
        import pycolmap

        stereo = tmp / "stereo"
        for sub in ("depth_maps", "normal_maps", "consistency_graphs"):
            (stereo / sub).mkdir(parents=True)
        views = []
        with torch.no_grad(), cpu_threads(config.cpu_threads, dev):
            for it in items:
                maps = load_maps(it, config.prob, dev)  # one view at a time
                _, _, h, w = maps.depth.shape
                name = names[it.stem]
                depth = maps.depth[0, 0]
                xyz = geometry.unproject(maps.depth, maps.K)[0].reshape(3, h, w)
                normals = depth_normals(xyz, depth).permute(1, 2, 0)  # [h, w, 3]
                normals = torch.where((depth > 0)[..., None], normals, torch.zeros_like(normals))
                d_np = depth.cpu().numpy().astype(np.float32)
                pos = d_np[d_np > 0]
                dmin, dmax = (float(pos.min()), float(pos.max())) if pos.size else (0.0, 0.0)
                for sub, obj in (("depth_maps", pycolmap.DepthMap.from_array(d_np, dmin, dmax)),
                                 ("normal_maps", pycolmap.NormalMap.from_array(
                                     np.ascontiguousarray(normals.cpu().numpy(), np.float32)))):
                    path = stereo / sub / f"{name}.{INPUT_TYPE}.bin"
                    path.parent.mkdir(parents=True, exist_ok=True)
                    obj.write(str(path))
                img_path = tmp / "images" / name
                img_path.parent.mkdir(parents=True, exist_ok=True)
                bgr = np.ascontiguousarray(load_colour(it.image, h, w, it.stem)[..., ::-1])
                if not cv2.imwrite(str(img_path), bgr):
                    raise FusionError(f"{img_path}: could not write the image (unknown extension?)")
                views.append({"stem": it.stem, "name": name, "K": maps.K[0].double().cpu().numpy(),
                              "cam_from_world": maps.cam_from_world[0].double().cpu().numpy(), "shape": (h, w)})
        if tracks is None or not any(len(p) for p, _ in tracks.observations.values()):
            tracks = tracks_from_depth(items, config, device=dev)
        _write_model(tmp / "sparse", views, tracks)
        by_stem = {it.stem: it for it in items}
        (stereo / "fusion.cfg").write_text("".join(f"{names[it.stem]}\n" for it in items))
        pm = []
        for it in items:
            srcs = [names[s] for s in it.neighbours if s in by_stem and s != it.stem]
            pm += [names[it.stem], ", ".join(srcs) if srcs else "__auto__, 20"]
        (stereo / "patch-match.cfg").write_text("\n".join(pm) + "\n")
        write_json(tmp / EXPORT_MARKER, {
            "config": to_dict(config), "views": len(items), "input_type": INPUT_TYPE,
            "pixel_centres": "COLMAP MVS (integer); cameras have cx - 0.5, cy - 0.5",
            "sparse_points": int(tracks.xyz.shape[0]), "seconds": time.perf_counter() - t0})
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("exported %d views as a COLMAP workspace -> %s", len(items), out_dir)
    return out_dir


def scene_tracks(scene, depth_shapes: dict[str, tuple[int, int]]) -> SparseTracks:
    """The scene's sparse points, observations scaled from network pixels to depth-map pixels."""
    index = {int(pid): k for k, pid in enumerate(np.asarray(scene.point_ids).tolist())}
    obs = {}
    for v in scene.views:
        stem = stem_of(v.name)
        h, w = depth_shapes[stem]
        sx, sy = w / v.camera.width, h / v.camera.height
        ids = np.asarray(v.point3D_ids, np.int64)
        keep = np.array([int(i) in index for i in ids.tolist()], bool) if ids.size else np.zeros(0, bool)
        uv = np.asarray(v.keypoints_uv, np.float64).reshape(-1, 2)[keep] * np.array([sx, sy])
        obs[stem] = (np.array([index[int(i)] for i in ids[keep].tolist()], np.int64), uv)
    return SparseTracks(np.asarray(scene.points_xyz, np.float64), obs)


def run_export(scene, config: FuseConfig = FuseConfig(), workspace: Path | None = None,
               out_dir: Path | None = None, view_config: ViewConfig = ViewConfig(),
               device: str | torch.device | None = "auto", neighbours: dict[str, list[str]] | None = None) -> Path:
    """Export ``WORKSPACE/depth/`` of a scene as a COLMAP dense workspace (default ``WORKSPACE/colmap``)."""
    from fastmvs_cli.depth_io import read_pfm

    ws, depth_dir, nbs, items = workspace_inputs(scene, config, workspace, view_config, neighbours)
    shapes = {it.stem: read_pfm(it.depth).shape for it in items}
    names = {stem_of(v.name): v.name for v in scene.views}
    return export_colmap_workspace(items, Path(out_dir) if out_dir else ws / "colmap", config, names,
                                   scene_tracks(scene, shapes), device)


__all__ = ["SparseTracks", "tracks_from_depth", "export_colmap_workspace", "scene_tracks", "run_export",
           "EXPORT_MARKER", "INPUT_TYPE"]
