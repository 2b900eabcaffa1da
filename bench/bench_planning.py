"""Planning benchmark (not a test): seconds of ``load_scene`` and ``plan_views`` as the project grows.

    python bench/bench_planning.py                      # 100 and 400 views
    python bench/bench_planning.py --views 25,100,400 --repeat 3 --profile 400

Projects are sparse models only (nothing rendered): V cameras on a ring 20 degrees above an object
(a unit sphere), ``--points-per-view`` surface points per view, each observed by every camera that
sees its side of the sphere (within 85 degrees of its normal) inside the image, so a point is
observed by about half the ring (tracks of ~47 views at 100 views, like a synthetic object ring).
Images are tiny PNGs of the cameras' size (load_scene checks that they exist). The projects are
cached under ``--out`` (default runs/bench_planning). Prints seconds per stage (best of --repeat) and
the 1-minute load average (the machine is shared).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import cv2
import numpy as np


def ring_model(root: Path, n_views: int, per_view: int = 300, size=(320, 256), seed: int = 0) -> dict:
    """Write root/sparse/0 and root/images of an object ring (see the module docstring)."""
    import pycolmap

    w, h = size
    f = 0.9 * w
    rng = np.random.default_rng(seed)
    n = per_view * n_views
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    xyz = normals * 1.0
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=w, height=h,
                                                    params=[f, f, w / 2, h / 2], camera_id=1))
    elev = np.radians(20.0)
    obs_v, obs_p, obs_uv = [], [], []
    poses = []
    for v in range(n_views):
        a = 2 * np.pi * v / n_views
        c = 4.0 * np.array([np.cos(elev) * np.sin(a), np.cos(elev) * -np.cos(a), np.sin(elev)])  # z up
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ c
        poses.append(T)
        xc = xyz @ R.T + T[:3, 3]
        uv = xc[:, :2] / xc[:, 2:3] * f + np.array([w / 2, h / 2])
        ray = c - xyz
        facing = np.sum(ray * normals, 1) / np.linalg.norm(ray, axis=1) > np.cos(np.radians(85.0))
        ok = facing & (xc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        idx = np.flatnonzero(ok)
        obs_v.append(np.full(idx.size, v))
        obs_p.append(idx)
        obs_uv.append(uv[idx])
    for v in range(n_views):
        im = pycolmap.Image(name=f"{v:06d}.png", keypoints=np.ascontiguousarray(obs_uv[v]), camera_id=1, image_id=v + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(poses[v][:3, :4]))
    ov, op = np.concatenate(obs_v), np.concatenate(obs_p)
    j2d = np.concatenate([np.arange(len(p)) for p in obs_p])
    order = np.argsort(op, kind="stable")
    ov, op, j2d = ov[order], op[order], j2d[order]
    bounds = np.searchsorted(op, np.arange(n + 1))
    grey = np.array([128, 128, 128], np.uint8)
    kept = 0
    for p in range(n):
        a, b = bounds[p], bounds[p + 1]
        if b - a < 2:
            continue
        els = [pycolmap.TrackElement(i, j) for i, j in zip((ov[a:b] + 1).tolist(), j2d[a:b].tolist())]
        rec.add_point3D(xyz[p], pycolmap.Track(els), grey)
        kept += 1
    (root / "sparse" / "0").mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(root / "sparse" / "0"))
    (root / "images").mkdir(parents=True, exist_ok=True)
    img = np.full((h, w, 3), 127, np.uint8)
    for v in range(n_views):
        cv2.imwrite(str(root / "images" / f"{v:06d}.png"), img)
    return {"points": kept, "observations": int(rec.compute_num_observations()),
            "mean_track": float(rec.compute_mean_track_length())}


def project(out: Path, n_views: int, per_view: int) -> Path:
    root = out / f"ring_{n_views}_{per_view}"
    if not (root / "sparse" / "0" / "points3D.bin").is_file():
        t = time.perf_counter()
        stats = ring_model(root, n_views, per_view)
        print(f"  built {root.name}: {stats['points']} points, {stats['observations']} observations, "
              f"mean track {stats['mean_track']:.1f} views ({time.perf_counter() - t:.1f} s)", flush=True)
    return root


def time_planning(root: Path) -> dict[str, float]:
    """Seconds of load_scene and plan_views on a project (a fresh scene: nothing cached)."""
    from fastmvs_cli.scene import load_scene
    from fastmvs_cli.views import plan_views

    t0 = time.perf_counter()
    scene = load_scene(root, workspace=root / "fastmvs")
    t1 = time.perf_counter()
    plans = plan_views(scene)
    t2 = time.perf_counter()
    assert len(plans) == len(scene.views)
    return {"scene": t1 - t0, "views": t2 - t1, "total": t2 - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", default="100,400", help="comma-separated view counts")
    ap.add_argument("--points-per-view", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_planning"))
    ap.add_argument("--profile", type=int, default=None, help="cProfile load_scene + plan_views at this view count")
    args = ap.parse_args()
    for n in (int(x) for x in args.views.split(",")):
        root = project(args.out, n, args.points_per_view)
        if args.profile == n:
            import cProfile
            import pstats

            pr = cProfile.Profile()
            pr.enable()
            time_planning(root)
            pr.disable()
            pstats.Stats(pr).sort_stats("cumulative").print_stats(25)
        runs = [time_planning(root) for _ in range(args.repeat)]
        best = {k: min(r[k] for r in runs) for k in runs[0]}
        print(f"{n:4d} views: load_scene {best['scene']:.2f} s, plan_views {best['views']:.2f} s, "
              f"total {best['total']:.2f} s  (best of {args.repeat}; load {os.getloadavg()[0]:.1f})", flush=True)


if __name__ == "__main__":
    main()
