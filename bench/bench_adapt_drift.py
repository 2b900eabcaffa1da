"""Untextured regions under scene adaptation (issue 20 item 2; not a test): depth against the exact
ground truth of a synthetic scene with flat materials, split by pixel texture, for the base
weights and for adaptations with each prior weight (AdaptConfig.prior_weight).

    python bench/bench_adapt_drift.py --out runs/drift --priors 0 1 4 [--smooth 0 0.2] [--steps 80] [--seed 5]

Scene: make_scene(kind="object", 10 views 320x256, ``untextured_fraction`` 0.6, --seed). Pixels of
each depth map (half resolution) are "untextured" where the 7x7 standard deviation of the grey
reference image is below 3 levels, else "textured"; only pixels with GT depth count. Reported per
class: share within 1 % of the GT depth and the median relative error; and the held-out loss the
adaptation ended with. Each run adapts for exactly --steps steps (no time budget, patience off).
--smooth: more runs without a prior, with TrainConfig.self_smooth (the edge-aware smoothness
weight, default 0.05) set to each value instead.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from fastmvs_cli.api import adapt_model, compute_depth_maps, load_model, load_scene
from fastmvs_cli.config import AdaptConfig, SceneConfig
from fastmvs_cli.depth_io import read_pfm, stem_of


def classes(image_path: Path, shape: tuple[int, int]) -> np.ndarray:
    """[h, w] bool: True where the reference is untextured at the depth map's size."""
    grey = cv2.cvtColor(cv2.imread(str(image_path)), cv2.COLOR_BGR2GRAY).astype(np.float32)
    grey = cv2.resize(grey, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    mean = cv2.blur(grey, (7, 7))
    var = cv2.blur(grey * grey, (7, 7)) - mean * mean
    return np.sqrt(np.maximum(var, 0)) < 3.0


def score(scene, project: Path, depth_dir: Path) -> dict:
    out = {}
    rel_by = {"untextured": [], "textured": []}
    for v in scene.views:
        stem = stem_of(v.name)
        pred = read_pfm(depth_dir / f"{stem}.pfm")
        gt_full = read_pfm(project / "gt" / "depth" / f"{stem}.pfm")
        h, w = pred.shape
        sy, sx = gt_full.shape[0] // h, gt_full.shape[1] // w
        gt = gt_full[sy // 2::sy, sx // 2::sx][:h, :w]
        flat = classes(project / "images" / v.name, (h, w))
        ok = (gt > 0) & np.isfinite(gt) & np.isfinite(pred) & (pred > 0)
        rel = np.abs(pred - gt) / np.where(gt > 0, gt, 1)
        rel_by["untextured"].append(rel[ok & flat])
        rel_by["textured"].append(rel[ok & ~flat])
    for k, parts in rel_by.items():
        r = np.concatenate(parts)
        out[k] = {"pixels": int(r.size), "within_1%": 100 * float(np.mean(r <= 0.01)),
                  "median_rel_%": 100 * float(np.median(r))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/drift"))
    ap.add_argument("--priors", type=float, nargs="+", default=[0.0, 1.0, 4.0])
    ap.add_argument("--smooth", type=float, nargs="*", default=[])
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--weights", default=None)
    a = ap.parse_args()
    from fastmvs_cli.synthetic import make_scene

    project = a.out / f"scene_{a.seed}"
    if not (project / "sparse").is_dir():
        make_scene(project, kind="object", num_views=10, size=(320, 256), seed=a.seed, untextured_fraction=0.6)
    model = load_model(a.weights, "cpu", "float32")
    rows = {}
    ws = a.out / "base"
    scene = load_scene(project, workspace=ws, config=SceneConfig(max_size=320))
    compute_depth_maps(scene, model, ws)
    rows["base"] = score(scene, project, ws / "depth")
    print("base", json.dumps(rows["base"]), flush=True)
    import fastmvs_cli.adapt as adapt_module

    recipe = adapt_module.train_config
    runs = [(f"prior {p:g}", f"prior_{p:g}", p, None) for p in a.priors]
    runs += [(f"smooth {w:g}", f"smooth_{w:g}", 0.0, w) for w in a.smooth]
    for label, folder, prior, smooth in runs:
        ws = a.out / folder
        scene = load_scene(project, workspace=ws, config=SceneConfig(max_size=320))
        cfg = replace(AdaptConfig(), minutes=60.0, max_steps=a.steps, patience=10**6, min_gain=0.0,
                      prior_weight=prior)
        # the smoothness weight is TrainConfig's (not an AdaptConfig field): set it in the recipe
        adapt_module.train_config = (recipe if smooth is None else
                                     lambda *args, _w=smooth, **kw: replace(recipe(*args, **kw), self_smooth=_w))
        try:
            res = adapt_model(scene, model, ws, config=cfg)
        finally:
            adapt_module.train_config = recipe
        compute_depth_maps(scene, res.estimator, ws)
        held = res.record.get("held_out", {})
        rows[label] = {**score(scene, project, ws / "depth"), "adapted": res.adapted,
                       "held_out": [held.get("base"), held.get("best")], "steps": res.record.get("steps"),
                       "seconds": res.record.get("seconds")}
        print(label, json.dumps(rows[label]), flush=True)
    (a.out / "drift.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
