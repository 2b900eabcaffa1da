"""Benchmark `fastmvs depth` on DTU scan65 at the paper's setting (not a test).

1280x960 input (the default --max-size), 5 views (reference + 4 sources), D=96, official
checkpoint. Prints seconds per network stage and per forward pass (in-process, repeated, min and
median), the whole `fastmvs depth` process (wall seconds and peak RSS, as a user sees it), and the
depth error of that view against the project's triangulated points.

    python bench/bench_depth.py [--view 000010.jpg] [--repeat 3] [--device cpu] [--precision float32]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DTU = SHARED / "data" / "dtu_scan65"
OFFICIAL = SHARED / "reference" / "fastmvsnet_official" / "pretrained.pth"


def peak_rss_mb_children() -> float:
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--view", default="000010.jpg")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--weights", default=str(OFFICIAL))
    ap.add_argument("--precision", default="float32", help="float32, bfloat16, float16 (CUDA) or auto")
    args = ap.parse_args()
    if not DTU.is_dir():
        sys.exit(f"{DTU} not found: this benchmark needs ../shared beside the repository")

    # 1. The whole process, as a user runs it (includes imports, reading the model, JPEG decode, writes).
    walls = []
    with tempfile.TemporaryDirectory() as ws:
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "fastmvs_cli", "depth", str(DTU), "--view", args.view,
                            "--weights", args.weights, "--output", ws, "--device", args.device,
                            "--precision", args.precision],
                           check=True, stdout=subprocess.DEVNULL)
            walls.append(time.perf_counter() - t0)
        rss = peak_rss_mb_children()

        # 2. In-process forward passes with per-stage seconds.
        from fastmvs_cli.config import SceneConfig, ViewConfig
        from fastmvs_cli.depth import infer_view, resolve_device
        from fastmvs_cli.eval.metrics import sparse_pairs, summarize
        from fastmvs_cli.scene import load_scene
        from fastmvs_cli.views import plan_view
        from fastmvs_cli.network import kernels
        from fastmvs_cli.estimator import load_estimator

        dev = resolve_device(args.device)
        scene = load_scene(DTU, workspace=Path(ws), config=SceneConfig())
        plan = plan_view(scene, args.view, ViewConfig())
        from fastmvs_cli.depth import image_tensor
        from fastmvs_cli.devices import precision_name

        model = load_estimator(args.weights, dev, args.precision)
        model.run.record_times = True
        stages, totals, forwards = [], [], []
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            maps = infer_view(model, scene, plan)
            totals.append(time.perf_counter() - t0)
        # the network alone: decoded images in memory, model(...) timed (stage seconds from it)
        pairs = [image_tensor(scene, v, plan.ref.camera.size) for v in plan.views]
        images = torch.stack([p[0] for p in pairs])[None].to(dev)
        K = torch.from_numpy(np.stack([p[1] for p in pairs])).float()[None].to(dev)
        T = torch.from_numpy(np.stack([v.cam_from_world for v in plan.views])).float()[None].to(dev)
        dv = torch.from_numpy(plan.depth.values()).float()[None].to(dev)
        for _ in range(args.repeat):
            with torch.inference_mode():
                if dev.type == "cuda":
                    torch.cuda.synchronize(dev)
                t0 = time.perf_counter()
                model.forward(images, K, T, dv)
                if dev.type == "cuda":
                    torch.cuda.synchronize(dev)
            forwards.append(time.perf_counter() - t0)
            stages.append(dict(model.stage_times))
        print(f"DTU scan65 view {args.view}: input {plan.ref.camera.width}x{plan.ref.camera.height}, "
              f"{len(plan.views)} views, D={plan.depth.num_depth}, depth {plan.depth.depth_min:.1f}.."
              f"{plan.depth.depth_max:.1f} mm, device {dev}, torch threads {torch.get_num_threads()}, "
              f"precision {precision_name(model.precision)}, fused CPU kernels "
              f"{'on' if kernels.library() is not None else 'off'}")
        print("seconds per stage (min / median over repeats):")
        for k in stages[0]:
            xs = [s[k] for s in stages]
            print(f"  {k:<14} {min(xs):7.3f} / {np.median(xs):7.3f}")
        print(f"network forward pass (decoded images -> refined depth): min {min(forwards):.3f} s, "
              f"median {np.median(forwards):.3f} s")
        print(f"one view in process (JPEG decode, resize, forward): min {min(totals):.3f} s, "
              f"median {np.median(totals):.3f} s")
        print(f"whole `fastmvs depth` process: min {min(walls):.2f} s, median {np.median(walls):.2f} s; "
              f"peak RSS {rss:.0f} MB")
        if dev.type == "cuda":
            print(f"peak CUDA memory allocated: {torch.cuda.max_memory_allocated(dev) / 2**20:.0f} MB")

        # 3. Accuracy of that view against the triangulated points (mm).
        from fastmvs_cli.depth import depth_camera

        d = maps["refined_depth"]
        cam = depth_camera(plan, d.shape)
        # the points this view observes (keypoints with a 3D point), as `fastmvs eval` scores them
        idx = np.searchsorted(scene.point_ids, plan.ref.point3D_ids)
        pairs, _ = sparse_pairs(d, cam.K, cam.cam_from_world, scene.points_xyz[idx])
        s = summarize(pairs, rel_thresholds=(0.01,), abs_thresholds=(1.0, 2.0, 10.0))
        print(f"vs triangulated points: {s['count']} points, median |error| {s['median_abs']:.3f} mm, "
              f"within 1 mm {100 * s['within_abs'][1.0]:.1f} %, within 2 mm {100 * s['within_abs'][2.0]:.1f} %, "
              f"off by > 10 mm {100 * s['beyond_abs']:.1f} %")


if __name__ == "__main__":
    main()
