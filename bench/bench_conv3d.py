"""The cost regulariser's stride-1 3D convolutions: torch's F.conv3d against network.layers.conv3d
(depth-sliced conv2d where PyTorch's CPU conv3d is slow), at the sizes the network runs (not a test).

For each size (image W x H, D planes; the cost volume is [1, 32, D, H/8, W/8]) and each stride-1
layer (conv0_1 32->8, conv1_1 16->16 at half size, conv2_1 32->32 at a quarter, conv3_1 64->64 at
an eighth, conv6_2 8->1), prints the milliseconds of a forward pass (inference) and of a forward
and backward pass (training), min over repeats, channels_last_3d input as the network gives it,
and whether layers.conv3d takes its own path. The machine may be shared: read the minimum.

    python bench/bench_conv3d.py [--sizes 320x256x48 640x512x48 1280x960x96] [--repeat 5] [--threads N]
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F

from fastmvs_cli.network.layers import conv3d, takes_depth_slices

# name, cin, cout, scale of (D, h, w) against the cost volume's
LAYERS = (("conv0_1", 32, 8, 1), ("conv1_1", 16, 16, 2), ("conv2_1", 32, 32, 4), ("conv3_1", 64, 64, 8),
          ("conv6_2", 8, 1, 1))


def _ms(fn, x, w, grad: bool, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        xx, ww = x.detach().requires_grad_(grad), w.detach().requires_grad_(grad)
        t = time.perf_counter()
        if grad:
            fn(xx, ww, None, 1, 1).square().sum().backward()
        else:
            with torch.inference_mode():
                fn(xx, ww, None, 1, 1)
        best = min(best, time.perf_counter() - t)
    return 1e3 * best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["320x256x48", "640x512x48", "1280x960x96"])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's setting)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; ms, min of {args.repeat}")
    print("| size | layer | input | own path | forward F.conv3d / conv3d | forward+backward F.conv3d / conv3d |")
    print("|---|---|---|---|---|---|")
    gen = torch.Generator().manual_seed(0)
    for size in args.sizes:
        w_img, h_img, d = (int(v) for v in size.split("x"))
        totals = [0.0, 0.0, 0.0, 0.0]
        for name, cin, cout, s in LAYERS:
            shape = (1, cin, d // s, h_img // 8 // s, w_img // 8 // s)
            x = torch.randn(*shape, generator=gen).contiguous(memory_format=torch.channels_last_3d)
            w = torch.randn(cout, cin, 3, 3, 3, generator=gen) * 0.1
            own = takes_depth_slices(x, w)
            times = [_ms(F.conv3d, x, w, False, args.repeat), _ms(conv3d, x, w, False, args.repeat),
                     _ms(F.conv3d, x, w, True, args.repeat), _ms(conv3d, x, w, True, args.repeat)]
            totals = [a + b for a, b in zip(totals, times)]
            print(f"| {size} | {name} {cin}->{cout} | {list(shape)} | {'yes' if own else 'no'} | "
                  f"{times[0]:.1f} / {times[1]:.1f} | {times[2]:.1f} / {times[3]:.1f} |")
        print(f"| {size} | all five | | | {totals[0]:.1f} / {totals[1]:.1f} | {totals[2]:.1f} / {totals[3]:.1f} |")


if __name__ == "__main__":
    main()
