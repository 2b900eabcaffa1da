"""Fuse the same depth maps with fastmvs and with pycolmap.stereo_fusion; print times and point counts.

    # a project whose workspace has depth/ (e.g. DTU scan65 after `fastmvs reconstruct`):
    python bench/bench_fuse.py ../shared/data/dtu_scan65 --workspace /tmp/scan65_ws
    # or a synthetic scene with exact depth maps (ray-cast from its mesh at the depth-map size):
    python bench/bench_fuse.py --synthetic /tmp/syn_fuse --views 49 --size 1280 960

Ours: ``fusion.run_fuse`` (reading the maps, both filters, normals, colours, writing the PLY).
COLMAP: ``pycolmap.stereo_fusion`` on the workspace written by ``export.run_export`` (its time
includes reading that workspace and writing its PLY; the export itself is timed on its own).
Options: ``--eta --views --prob`` for ours; COLMAP runs with its defaults except
``min_num_pixels = views + 1`` (a point needs the reference pixel and ``views`` others, as ours).
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from pathlib import Path

import numpy as np

from fastmvs_cli.config import FuseConfig, SceneConfig, ViewConfig
from fastmvs_cli.depth_io import DepthCamera, stem_of, write_cam_txt, write_pfm
from fastmvs_cli.export import run_export
from fastmvs_cli.fusion import neighbour_stems, run_fuse
from fastmvs_cli.geometry import pixel_grid, scale_intrinsics
from fastmvs_cli.json_io import write_json
from fastmvs_cli.scene import load_scene

from colmap_fusion import colmap_fuse

import open3d  # noqa: F401  (imported before any timing: its import is not fusion work)


def synthetic_workspace(out: Path, views: int, size: tuple[int, int], noise: float, seed: int = 0):
    """A synthetic project and a workspace depth/ folder of exact depth maps at half the network
    size (ray-cast from the GT mesh with open3d), optionally with multiplicative noise."""
    import open3d as o3d

    from fastmvs_cli.synthetic import make_scene

    if not (out / "sparse").is_dir():
        make_scene(out, kind="object", num_views=views, size=size, seed=seed)
    scene = load_scene(out, config=SceneConfig(max_size=max(size)))
    marker = Path(scene.workspace) / "depth" / f".bench_noise_{noise}"
    if marker.is_file():
        return scene
    mesh = o3d.t.io.read_triangle_mesh(str(out / "gt" / "mesh.ply"))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    rng = np.random.default_rng(seed)
    depth_dir = Path(scene.workspace) / "depth"
    for v in scene.views:
        w, h = v.camera.width // 2, v.camera.height // 2
        K = scale_intrinsics(v.camera.K, w / v.camera.width, h / v.camera.height)
        R, t = v.cam_from_world[:3, :3], v.cam_from_world[:3, 3]
        dirs = (R.T @ (np.linalg.inv(K) @ pixel_grid(h, w).double().numpy())).T  # camera z = 1
        origin = np.broadcast_to(-R.T @ t, dirs.shape)
        rays = o3d.core.Tensor(np.concatenate([origin, dirs], 1).astype(np.float32))
        t_hit = rc.cast_rays(rays)["t_hit"].numpy().reshape(h, w)  # in units of |dir|: z-depth
        d = np.where(np.isfinite(t_hit), t_hit, 0).astype(np.float32)
        if noise > 0:
            d = np.where(d > 0, d * (1 + noise * rng.standard_normal(d.shape)), 0).astype(np.float32)
        stem = stem_of(v.name)
        write_pfm(depth_dir / f"{stem}.pfm", d)
        write_pfm(depth_dir / f"{stem}.conf.pfm", np.ones_like(d))
        pos = d[d > 0]
        write_cam_txt(depth_dir / f"{stem}_cam.txt",
                      DepthCamera(v.cam_from_world, K, float(pos.min()), float(np.ptp(pos) / 95), 96, float(pos.max())))
    for old in depth_dir.glob(".bench_noise_*"):
        old.unlink()
    marker.touch()
    return scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("project", nargs="?", type=Path, help="COLMAP project (its workspace must have depth/)")
    ap.add_argument("--workspace", type=Path, default=None, help="workspace with depth/ (default PROJECT/fastmvs)")
    ap.add_argument("--max-size", type=int, default=SceneConfig.max_size, help="as used for the depth maps")
    ap.add_argument("--synthetic", type=Path, default=None, help="make a synthetic project here instead")
    ap.add_argument("--views", type=int, default=49, help="synthetic: number of views")
    ap.add_argument("--size", type=int, nargs=2, default=(1280, 960), help="synthetic: image W H")
    ap.add_argument("--noise", type=float, default=0.0, help="synthetic: relative depth noise")
    ap.add_argument("--eta", type=float, default=FuseConfig.eta, help="the paper's rule with this eta (default: ours)")
    ap.add_argument("--rel-depth", dest="rel_depth", type=float, default=FuseConfig.rel_depth)
    ap.add_argument("--min-views", dest="min_views", type=int, default=FuseConfig.views)
    ap.add_argument("--prob", type=float, default=FuseConfig.prob)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    a = ap.parse_args()

    t0 = time.perf_counter()
    if a.synthetic is not None:
        scene = synthetic_workspace(a.synthetic, a.views, tuple(a.size), a.noise)
    elif a.project is not None:
        scene = load_scene(a.project, workspace=a.workspace, config=SceneConfig(max_size=a.max_size))
    else:
        ap.error("give PROJECT or --synthetic DIR")
    ws = Path(scene.workspace)
    print(f"scene: {len(scene.views)} views, workspace {ws} (prepared in {time.perf_counter() - t0:.1f} s)")
    cfg = FuseConfig(prob=a.prob, eta=a.eta, rel_depth=a.rel_depth, views=a.min_views)

    t = time.perf_counter()
    nbs = neighbour_stems(scene, cfg)  # view scores (a reconstruct run has them cached already)
    t_nbs = time.perf_counter() - t
    print(f"neighbour selection (MVSNet view scores): {t_nbs:.2f} s, not counted below")
    t, c = time.perf_counter(), time.process_time()
    ours = run_fuse(scene, cfg, ws, device=a.device, neighbours=nbs)
    t_ours, c_ours = time.perf_counter() - t, time.process_time() - c
    rss_ours = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    t = time.perf_counter()
    out = run_export(scene, cfg, ws, ws / "colmap", ViewConfig(), device=a.device, neighbours=nbs)
    t_export = time.perf_counter() - t
    t, c = time.perf_counter(), time.process_time()
    xyz, _ = colmap_fuse(out, out / "fused.ply", {"min_num_pixels": a.min_views + 1})
    t_colmap, c_colmap = time.perf_counter() - t, time.process_time() - c

    tot = ours.totals
    res = {
        "views": len(scene.views), "neighbour_selection_seconds": t_nbs, "pixels": tot["pixels"], "with_depth": tot["with_depth"],
        "ours": {"seconds": t_ours, "cpu_seconds": c_ours, "points": tot["geometric"], "photometric_kept": tot["photometric"],
                 "fuse_seconds_excl_scene": ours.seconds, "peak_rss_mb_so_far": rss_ours},
        "colmap": {"seconds": t_colmap, "cpu_seconds": c_colmap, "points": int(xyz.shape[0]), "export_seconds": t_export},
        "speedup": t_colmap / t_ours, "config": {"eta": a.eta, "rel_depth": a.rel_depth, "views": a.min_views, "prob": a.prob},
        "device": a.device,
    }
    print(f"ours   : {t_ours:7.2f} s wall {c_ours:7.2f} s cpu  {tot['geometric']:>10,} points  "
          f"(photometric kept {tot['photometric']:,} of {tot['with_depth']:,} pixels with depth)")
    print(f"pycolmap.stereo_fusion: {t_colmap:7.2f} s wall {c_colmap:7.2f} s cpu  {xyz.shape[0]:>10,} points  "
          f"(export {t_export:.2f} s)")
    print(f"speed-up: {t_colmap / t_ours:.1f}x wall, {c_colmap / max(c_ours, 1e-9):.1f}x cpu "
          f"(load average now {os.getloadavg()[0]:.1f})")
    if a.json:
        write_json(a.json, res)


if __name__ == "__main__":
    main()
