"""Benchmark of the Fast-MVSNet forward pass on the golden DTU input (not a test).

Prints seconds per stage, total forward seconds (min over repeats, under torch.inference_mode),
peak RSS of the process, and parity with the golden outputs of the reference network, stage by
stage. Default: the full 1280x960, 5 views, D=96 golden file with the official checkpoint.

    python bench/bench_network.py [--golden PATH] [--weights PATH] [--repeat 3] [--threads N] [--device cpu]

The machine may be shared: repeat and read the minimum. On CUDA, peak memory is max allocated.
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import numpy as np
import torch

from fastmvs_cli.devices import resolve_precision
from fastmvs_cli.network import NetworkRun
from fastmvs_cli.weights import load_model

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
STAGES = ("features", "cost_volume", "regularizer", "propagation", "gauss_newton")
DEPTH_KEYS = ("coarse_depth", "coarse_depth_up", "propagated_depth", "refined_depth")
PROB_KEYS = ("prob_volume", "coarse_prob_lowres", "coarse_prob", "prop_weights")


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--golden", type=Path, default=SHARED / "golden" / "ref010_full_raw_bneval_1280x960_ac1.npz")
    ap.add_argument("--weights", type=Path, default=SHARED / "reference" / "fastmvsnet_official" / "pretrained.pth")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default="float32", help="float32, bfloat16 or float16 (CUDA)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)

    g = np.load(args.golden)
    d = int(g["num_depth"])
    inputs = (torch.from_numpy(g["imgs"])[None], torch.from_numpy(g["intrinsics"])[None],
              torch.from_numpy(g["extrinsics"])[None],
              (float(g["depth_start"]) + torch.arange(d, dtype=torch.float32) * float(g["depth_interval"]))[None])
    inputs = tuple(t.to(dev) for t in inputs)
    model, settings = load_model(args.weights, dev)
    run = NetworkRun(precision=resolve_precision(args.precision, dev, settings.source), record_times=True)
    _, v, _, h, w = inputs[0].shape
    print(f"{args.golden.name}: {w}x{h}, {v} views, D={d}; weights {args.weights.name} ({settings.source}); "
          f"device {dev}, threads {torch.get_num_threads()}; RSS before forward {rss_mb():.0f} MB")

    runs = []
    with torch.inference_mode():
        for i in range(args.repeat):
            if dev.type == "cuda":
                torch.cuda.reset_peak_memory_stats(dev)
                torch.cuda.synchronize(dev)
            t0, c0 = time.perf_counter(), time.process_time()
            out = model(*inputs, run=run)
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            runs.append((wall, dict(run.stage_times)))
            stages = "  ".join(f"{k} {run.stage_times.get(k, 0):.3f}" for k in STAGES)
            print(f"run {i + 1}: forward {wall:.3f} s (process CPU {cpu:.2f} s) | {stages}")
    best = min(runs, key=lambda r: r[0])
    print(f"min forward: {best[0]:.3f} s; per stage (min over runs): "
          + ", ".join(f"{k} {min(r[1].get(k, 0) for r in runs):.3f}" for k in STAGES))
    if dev.type == "cuda":
        print(f"peak CUDA memory allocated: {torch.cuda.max_memory_allocated(dev) / 2**20:.0f} MB")
    print(f"peak RSS: {rss_mb():.0f} MB")

    print("parity with the golden outputs (README: prob <= 1e-4, depth stages max < 0.01 mm up to "
          "propagated_depth, refined >= 99.5 % within 0.01 mm and median < 1e-3 mm):")
    for key in PROB_KEYS + DEPTH_KEYS:
        ours = out[key][0].float().cpu().numpy()
        ref = g[key]
        ours = ours.reshape(ref.shape)
        diff = np.abs(ours - ref)
        unit = " mm" if key in DEPTH_KEYS else ""
        print(f"  {key:20s} max {diff.max():.2e}{unit}  median {np.median(diff):.2e}{unit}"
              + (f"  within 0.01 mm {(diff < 0.01).mean():.4%}  (> 0.01 mm: {(diff >= 0.01).sum()} px)"
                 if key in DEPTH_KEYS else ""))


if __name__ == "__main__":
    main()
