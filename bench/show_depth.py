"""Side-by-side picture of a depth map from weights or a training checkpoint (for looking at training).

    python bench/show_depth.py runs/train_v1/checkpoint.pt PROJECT --view NAME --out depth.png [--size 640]

Row: reference image | predicted refined depth | GT depth when PROJECT/gt/depth has it (same colour scale).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np
import torch

from fastmvs_cli.config import SceneConfig, ViewConfig
from fastmvs_cli.depth import infer_view
from fastmvs_cli.estimator import DepthEstimator
from fastmvs_cli.depth_io import read_pfm, stem_of
from fastmvs_cli.scene import load_scene
from fastmvs_cli.train.trainer import checkpoint_model
from fastmvs_cli.views import plan_view
from fastmvs_cli.weights import load_model


def load_any(path: Path):
    """Weights (ours or the official checkpoint) or a training checkpoint (.pt), on the CPU."""
    return checkpoint_model(path) if path.suffix == ".pt" else load_model(path, "cpu")[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("weights", type=Path)
    ap.add_argument("project", type=Path)
    ap.add_argument("--view", required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--size", type=int, default=640)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = load_any(args.weights)
    scene = load_scene(args.project, workspace=Path(tempfile.mkdtemp()), config=SceneConfig(max_size=args.size))
    plan = plan_view(scene, args.view, ViewConfig(num_src=4, num_depth=48))
    out = infer_view(DepthEstimator(model, model.settings, torch.device("cpu")), scene, plan)
    d = out["refined_depth"]
    h, w = d.shape
    r = plan.depth
    colour = lambda x: cv2.applyColorMap((np.clip((x - r.depth_min) / (r.depth_max - r.depth_min), 0, 1) * 255)
                                         .astype(np.uint8), cv2.COLORMAP_TURBO)
    tiles = [cv2.resize(scene.load_image(plan.ref), (w, h)), colour(d)]
    gt_path = args.project / "gt" / "depth" / f"{stem_of(plan.ref.name)}.pfm"
    if gt_path.is_file():
        g = read_pfm(gt_path)
        tiles.append(colour(cv2.resize(g, (w, h), interpolation=cv2.INTER_NEAREST)))
    cv2.imwrite(str(args.out), np.concatenate(tiles, 1))
    print(f"{args.out}: depth range {r.depth_min:.4g}..{r.depth_max:.4g}")


if __name__ == "__main__":
    main()
