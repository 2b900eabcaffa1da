"""Far background (issue 16.2), a measurement, not a test: object rings rendered with a textured wall
and floor 4 camera distances out (SyntheticConfig.backdrop), seen from 5-15 degrees up, so a view's
sparse points span about 4-25 scene units as on a hand-held capture with far background.

    python bench/bench_backdrop.py --weights default official --out /tmp/fastmvs_backdrop

Every view at 640x512 with the project's own plans under each ViewConfig variant below; each view's
refined depth against the exact GT depth over the whole image (share of pixels within 1 %, split
into the object and table, GT < 12, and the far wall and floor, GT >= 12) and against its own sparse
points (share within 1 %). Variants: ``default``; ``no_end_margin`` (inverse_end_margin 0, the rule
before it); ``trim_tails`` (tail_keep_area 2: every separated tail trimmed, whatever its image area, the
rule before ViewConfig.tail_keep_area); ``keep_tails`` (tail_fraction 0: no view drops its far points);
``keep_tails_no_end_margin``.

``--cloud``: also `reconstruct` each (weights, scene, variant) at 640 px with the default fusion and
score the fused cloud relative to each point's distance from the nearest camera (1 %): precision
against the GT mesh, recall of the GT surface the views see (make_scene's gt/points.ply), near
(< 12 units) and far apart.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_wide_ranges import WEIGHTS, score, synthetic  # noqa: E402

from fastmvs_cli.config import SceneConfig, ViewConfig  # noqa: E402
from fastmvs_cli.depth import FeatureCache, infer_view  # noqa: E402
from fastmvs_cli.depth_io import read_pfm, stem_of  # noqa: E402
from fastmvs_cli.estimator import load_estimator  # noqa: E402
from fastmvs_cli.json_io import write_json  # noqa: E402
from fastmvs_cli.scene import load_scene  # noqa: E402
from fastmvs_cli.views import plan_views  # noqa: E402

VARIANTS = {"default": {}, "no_end_margin": {"inverse_end_margin": 0.0}, "trim_tails": {"tail_keep_area": 2.0},
            "keep_tails": {"tail_fraction": 0.0},
            "keep_tails_no_end_margin": {"tail_fraction": 0.0, "inverse_end_margin": 0.0}}
FAR = 12.0  # GT depth between the object (< 7) and the wall and floor behind it (> 14)


def score_view(scene, plan, out, gt_full: np.ndarray, index: dict) -> np.ndarray:
    """[8] counts: object px, within 1 %; far px, within 1 %; all px, within 1 %; sparse n, within 1 %."""
    pred = out["refined_depth"]
    h, w = pred.shape
    sy, sx = gt_full.shape[0] // h, gt_full.shape[1] // w
    gt = gt_full[sy // 2::sy, sx // 2::sx][:h, :w]  # the GT at the network's half-size pixel centres
    ok = gt > 0
    good = ok & (np.abs(pred - gt) <= 0.01 * np.maximum(gt, 1e-9))
    obj, far = ok & (gt < FAR), ok & (gt >= FAR)
    sparse = score(scene, plan, out, index, None, None, False)  # the view's own sparse points
    return np.array([obj.sum(), (good & obj).sum(), far.sum(), (good & far).sum(), ok.sum(), good.sum(),
                     sparse["n"], sparse["w1"]], np.float64)


def score_cloud(project: Path, scene, ply: Path) -> dict:
    """Cloud scores at 1 % of the camera distance, near / far / all (see the module docstring)."""
    from fastmvs_cli.eval import cloud

    centres = np.stack([v.centre for v in scene.views])
    pred, gt = cloud.read_points(ply), cloud.read_points(project / "gt" / "points.ply")  # the visible GT surface
    dp, dg = cloud.camera_distances(pred, centres), cloud.camera_distances(gt, centres)
    acc = cloud.mesh_distances(pred, *cloud.read_mesh(project / "gt" / "mesh.ply")) / dp
    comp = cloud.nearest_distances(gt, pred) / dg
    out = {}
    for part, mp, mg in (("near", dp < FAR, dg < FAR), ("far", dp >= FAR, dg >= FAR), ("all", dp > 0, dg > 0)):
        p = float(np.mean(acc[mp] <= 0.01)) if mp.any() else float("nan")
        r = float(np.mean(comp[mg] <= 0.01)) if mg.any() else float("nan")
        out[part] = {"points": int(mp.sum()), "precision": p, "recall": r,
                     "fscore": 2 * p * r / (p + r) if p + r > 0 else 0.0}
    return out


def run_clouds(a, results: dict) -> None:
    from fastmvs_cli import api

    for wname in a.weights:
        model = api.load_model(str(WEIGHTS[wname]), "cpu", "float32")
        for name in a.scenes:
            project = synthetic(a.out / "scenes", name)
            for variant in a.variants:
                ws = a.out / f"cloud_{wname}_{name}_{variant}"
                api.reconstruct(project, ws, model=model, scene_config=SceneConfig(max_size=640),
                                view_config=ViewConfig(**VARIANTS[variant]))
                scene = load_scene(project, workspace=ws, config=SceneConfig(max_size=640))
                row = score_cloud(project, scene, ws / "fused.ply")
                results[f"cloud/{wname}/{name}/{variant}"] = row
                print(f"cloud {wname} {name} {variant}: " + "; ".join(
                    f"{k} {v['points']:,} points P/R/F {100 * v['precision']:.1f} / {100 * v['recall']:.1f} / "
                    f"{100 * v['fscore']:.1f}" for k, v in row.items()), flush=True)
                write_json(a.out / "results.json", results)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["backdrop_a", "backdrop_b"])
    ap.add_argument("--weights", nargs="+", default=["default", "official"])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--out", type=Path, default=Path("/tmp/fastmvs_backdrop"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cloud", action="store_true", help="also reconstruct and score the fused clouds")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    results = {}
    for wname in a.weights:
        model = load_estimator(str(WEIGHTS[wname]), "cpu", "float32")
        for name in a.scenes:
            project = synthetic(a.out / "scenes", name)
            scene = load_scene(project, workspace=a.out / f"ws_{name}", config=SceneConfig(max_size=640))
            index = {int(pid): i for i, pid in enumerate(scene.point_ids)}
            cache = FeatureCache(model, scene)
            for variant in a.variants:
                tot, views = np.zeros(8), {}
                for plan in plan_views(scene, ViewConfig(num_src=4, **VARIANTS[variant])):
                    r = plan.depth
                    c = score_view(scene, plan, infer_view(model, scene, plan, cache),
                                   read_pfm(project / "gt" / "depth" / f"{stem_of(plan.ref.name)}.pfm"), index)
                    tot += c
                    views[plan.ref.name] = {"range": [r.depth_min, r.depth_max], "sampling": r.sampling,
                                            "object": c[1] / max(c[0], 1), "far": c[3] / max(c[2], 1)}
                row = {"object": tot[1] / tot[0], "far": tot[3] / max(tot[2], 1), "all": tot[5] / tot[4],
                       "sparse": tot[7] / max(tot[6], 1), "inverse_views": sum(v["sampling"] == "inverse"
                                                                                  for v in views.values()),
                       "views": views}
                results[f"{wname}/{name}/{variant}"] = row
                print(f"{wname} {name} {variant}: GT within 1 % object {100 * row['object']:.1f}, far "
                      f"{100 * row['far']:.1f}, all {100 * row['all']:.1f}; sparse {100 * row['sparse']:.1f}; "
                      f"{row['inverse_views']} inverse views", flush=True)
                write_json(a.out / "results.json", results)
    if a.cloud:
        run_clouds(a, results)


if __name__ == "__main__":
    main()
