"""Whole frame (issue 16.4): depth near the image border with the network input padded (edge or
reflect) or centre-cropped, on synthetic scenes with exact ground-truth depth.

    python bench/bench_pad.py [--size 333x250] [--max-size 333] [--views 8] [--seeds 0,1]
                              [--modes crop,edge,reflect] [--weights PATH] [--roll 0]

For every view, the written depth map is compared with the exact GT depth sampled at the depth
map's pixel centres through its own camera (``_cam.txt``; eval's depth_map_pixels_in_image). A
pixel is "good" when its relative depth error is below 1 %; pixels without an estimate (no depth
there, or cut off by the crop) count as not good. Pixels are split by their distance to the edge of
the resized image (in resized pixels): the border band (< --band), where the crop loses pixels and
padding decides the context, and the interior. Prints one line per mode and a table row each.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from fastmvs_cli import depth_io
from fastmvs_cli.config import ReconstructConfig, SceneConfig, ViewConfig
from fastmvs_cli.eval.metrics import depth_map_pixels_in_image, sample_depth
from fastmvs_cli.reconstruct import compute_depth_maps
from fastmvs_cli.scene import load_scene
from fastmvs_cli.synthetic import make_scene
from fastmvs_cli.views import plan_views
from fastmvs_cli.estimator import load_estimator


def pinhole(K):
    K = np.asarray(K, np.float64)
    return lambda rays: (rays[:, :2] / rays[:, 2:3]) * K[[0, 1], [0, 1]] + K[:2, 2]


def score(syn, scene, ws: Path, band: float) -> dict:
    """Counts over all views: GT pixels, good pixels (rel. error < 1 %), per region; pixels with depth."""
    out = {k: 0 for k in ("band_gt", "band_good", "in_gt", "in_good", "with_depth", "resized_px")}
    errs_band, errs_in = [], []
    for v in scene.views:
        stem = depth_io.stem_of(v.name)
        d = depth_io.read_pfm(ws / "depth" / f"{stem}.pfm").astype(np.float64)
        cam = depth_io.read_cam_txt(ws / "depth" / f"{stem}_cam.txt")
        k = syn.names.index(v.name)
        gt_full = depth_io.read_pfm(syn.depth_path(v.name))
        # the GT image is the original: sample it at the depth pixels' positions in it
        uv0 = depth_map_pixels_in_image(cam.K, d.shape, pinhole(syn.K[k]))
        gt = sample_depth(gt_full, uv0, 0.05, nearest_fallback=False)
        W0, H0 = v.image_camera.size
        W1, H1 = round(W0 * v.scale[0]), round(H0 * v.scale[1])
        u1, v1 = uv0[..., 0] * v.scale[0], uv0[..., 1] * v.scale[1]  # resized-image pixels
        inside = (u1 > 0) & (u1 <= W1) & (v1 > 0) & (v1 <= H1)  # an odd side: the last centre is on the edge
        edge = np.minimum(np.minimum(u1, W1 - u1), np.minimum(v1, H1 - v1))
        ok = gt > 0
        est = np.isfinite(d) & (d > 0)
        rel = np.where(est & ok, np.abs(d - gt) / np.where(ok, gt, 1), np.inf)
        out["with_depth"] += int((est & inside).sum())
        out["resized_px"] += W1 * H1
        # pixels the crop cut off never appear in its map: count the GT on a half-resolution grid
        # of the whole resized frame (the pad modes' depth grid)
        fu, fv = np.meshgrid(2.0 * np.arange(-(-W1 // 2)) + 1, 2.0 * np.arange(-(-H1 // 2)) + 1)
        full_gt = sample_depth(gt_full, np.stack([fu / v.scale[0], fv / v.scale[1]], -1), 0.05, nearest_fallback=False)
        fedge = np.minimum(np.minimum(fu, W1 - fu), np.minimum(fv, H1 - fv))
        out["band_gt"] += int(((full_gt > 0) & (fedge < band)).sum())
        out["in_gt"] += int(((full_gt > 0) & (fedge >= band)).sum())
        good = ok & inside & (rel < 0.01)
        out["band_good"] += int((good & (edge < band)).sum())
        out["in_good"] += int((good & (edge >= band)).sum())
        errs_band.append(rel[ok & inside & (edge < band) & est])
        errs_in.append(rel[ok & inside & (edge >= band) & est])
    eb, ei = np.concatenate(errs_band), np.concatenate(errs_in)
    out["band_median_rel"] = float(np.median(eb)) if eb.size else float("nan")
    out["in_median_rel"] = float(np.median(ei)) if ei.size else float("nan")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="333x250")
    ap.add_argument("--max-size", type=int, default=333)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--kind", default="object")
    ap.add_argument("--modes", default="crop,edge,reflect")
    ap.add_argument("--num-depth", type=int, default=48)
    ap.add_argument("--band", type=float, default=32.0, help="border band width in resized pixels")
    ap.add_argument("--roll", type=float, default=0.0, help="camera roll in degrees (90: turned views)")
    ap.add_argument("--step", type=float, default=10.0, help="degrees between neighbouring views (30 with --roll: turned)")
    ap.add_argument("--weights", default=None)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    w, h = (int(x) for x in args.size.lower().split("x"))
    modes = args.modes.split(",")
    model = load_estimator(args.weights, "cpu", "float32")
    totals = {m: {} for m in modes}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in (int(s) for s in args.seeds.split(",")):
            syn = make_scene(Path(tmp) / f"s{seed}", kind=args.kind, num_views=args.views, size=(w, h), seed=seed,
                             texture_size=256, roll_deg=args.roll, view_step_deg=args.step)
            for m in modes:
                ws = Path(tmp) / f"ws{seed}_{m}"
                scene = load_scene(syn.path, workspace=ws, config=SceneConfig(max_size=args.max_size, pad=m))
                plans = plan_views(scene, ViewConfig(num_depth=args.num_depth))
                turned = sum(p.quarters % 2 for p in plans)
                t = time.perf_counter()
                compute_depth_maps(scene, plans, model, ws, ReconstructConfig(overwrite=True))
                r = score(syn, scene, ws, args.band)
                r["seconds"] = time.perf_counter() - t
                for k, x in r.items():
                    totals[m].setdefault(k, []).append(x)
                print(f"seed {seed} {m:8s}: band good {r['band_good'] / max(r['band_gt'], 1):.3f} "
                      f"(median rel {r['band_median_rel']:.4f}), interior good {r['in_good'] / max(r['in_gt'], 1):.3f} "
                      f"(median rel {r['in_median_rel']:.4f}), with depth {r['with_depth']} of "
                      f"{r['resized_px'] / 4:.0f} (resized px / 4), {turned} views turned, {r['seconds']:.1f} s, load {os.getloadavg()[0]:.1f}", flush=True)
    print(f"\n| mode | border band (< {args.band:g} px) within 1 % | its median rel. error | interior within 1 % "
          "| its median rel. error | pixels with depth |")
    print("|---|---|---|---|---|---|")
    for m in modes:
        t = totals[m]
        print(f"| {m} | {sum(t['band_good']) / sum(t['band_gt']):.3f} | {np.median(t['band_median_rel']):.4f} "
              f"| {sum(t['in_good']) / sum(t['in_gt']):.3f} | {np.median(t['in_median_rel']):.4f} "
              f"| {sum(t['with_depth'])} of {sum(t['resized_px']) / 4:.0f} |")


if __name__ == "__main__":
    main()
