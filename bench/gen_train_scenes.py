"""Render synthetic training scenes into a cache folder (resumable: existing scenes are kept).

    python bench/gen_train_scenes.py runs/train_scenes --count 200 [--start 100000] [--size 640x512]
    python bench/gen_train_scenes.py runs/train_photo --start 100560 --count 150 \
        --photos ../shared/data/lund_door/images --photo-fraction 0.6    # random crops of photos as textures

Seeds start at fastmvs_cli.train.variety.TRAIN_SEED_START (held-out evaluation seeds lie below).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from fastmvs_cli.train.variety import TRAIN_SEED_START, generate_scenes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("root", type=Path)
    ap.add_argument("--count", type=int, default=200)
    ap.add_argument("--start", type=int, default=TRAIN_SEED_START)
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--size", default="640x512")
    ap.add_argument("--photos", type=Path, default=None, help="folder of photos: random square crops become textures")
    ap.add_argument("--photo-fraction", type=float, default=None, help="share of textured materials from photos")
    args = ap.parse_args()
    torch.set_num_threads(1)
    w, h = (int(x) for x in args.size.split("x"))
    t0 = time.time()
    seeds = range(args.start, args.start + args.count)

    def report(p: Path) -> None:
        print(f"{time.time() - t0:8.1f}s {p}", flush=True)

    overrides = {}
    if args.photos is not None:
        overrides["photos"] = str(args.photos.resolve())
    if args.photo_fraction is not None:
        overrides["photo_fraction"] = args.photo_fraction
    generate_scenes(args.root, seeds, args.views, (w, h), on_scene=report, **overrides)


if __name__ == "__main__":
    main()
