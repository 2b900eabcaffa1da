"""Sparse points in the strip the centre crop drops vs inside it (issue 16.4).

    python bench/pad_strip.py PROJECT WS_PAD WS_CROP [--max-size 1000]

WS_PAD and WS_CROP are workspaces of ``fastmvs reconstruct PROJECT --max-size N --pad edge`` and
``--pad crop``. Every sparse point with a long enough track (EvalConfig.min_track) observed by a
view is scored in both runs' depth maps as ``fastmvs eval`` does (eval.metrics.sparse_pairs:
projected with the map's own camera); the share within 1 % is printed for the points inside the
crop's frame (both runs) and for the strip only the padded run covers.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from fastmvs_cli import depth_io
from fastmvs_cli.config import EvalConfig, SceneConfig
from fastmvs_cli.eval.metrics import sparse_pairs
from fastmvs_cli.scene import load_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("project", type=Path)
    ap.add_argument("ws_pad", type=Path)
    ap.add_argument("ws_crop", type=Path)
    ap.add_argument("--max-size", type=int, default=1000)
    args = ap.parse_args()
    cfg = EvalConfig()
    padded = load_scene(args.project, workspace=args.ws_pad, config=SceneConfig(max_size=args.max_size))
    cropped = load_scene(args.project, workspace=args.ws_crop, config=SceneConfig(max_size=args.max_size, pad="crop"))
    good = set(padded.point_ids[padded.track_length >= cfg.min_track].tolist())
    row = {int(p): k for k, p in enumerate(padded.point_ids)}
    counts = {"pad, inside the crop": [0, 0], "pad, the strip": [0, 0], "crop": [0, 0]}
    for v, vc in zip(padded.views, cropped.views):
        keep = np.array([int(i) in good for i in v.point3D_ids], bool)
        xyz = padded.points_xyz[[row[int(i)] for i in v.point3D_ids[keep]]]
        kp = v.keypoints_uv[keep]  # resized-image pixels (the padded run crops nothing)
        x0, y0 = vc.crop
        in_crop = (kp[:, 0] >= x0) & (kp[:, 0] < x0 + vc.camera.width) & (kp[:, 1] >= y0) & (kp[:, 1] < y0 + vc.camera.height)
        stem = depth_io.stem_of(v.name)
        for ws, crop in ((args.ws_pad, False), (args.ws_crop, True)):
            d = depth_io.read_pfm(ws / "depth" / f"{stem}.pfm").astype(np.float64)
            cam = depth_io.read_cam_txt(ws / "depth" / f"{stem}_cam.txt")
            pairs, in_frame = sparse_pairs(d, cam.K, cam.cam_from_world, xyz, None, None, cfg.edge_tolerance)
            assert len(pairs.pred) == int(in_frame.sum())  # every in-frame point has an estimate
            ok = np.abs(pairs.pred - pairs.true) / pairs.true < 0.01
            if crop:
                counts["crop"][0] += int(ok.sum())
                counts["crop"][1] += len(ok)
            else:
                inside = in_crop[in_frame]
                for key, sel in (("pad, inside the crop", inside), ("pad, the strip", ~inside)):
                    counts[key][0] += int(ok[sel].sum())
                    counts[key][1] += int(sel.sum())
    for k, (a, b) in counts.items():
        print(f"{k}: {a} / {b} within 1 % = {a / max(b, 1):.4f}")


if __name__ == "__main__":
    main()
