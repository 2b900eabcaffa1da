"""Depth accuracy of one or more weights files on DTU scan65 and on held-out synthetic scenes.

    python bench/eval_weights.py --weights weights/fastmvsnet.safetensors \
        --weights ../shared/reference/fastmvsnet_official/pretrained.pth --json runs/eval.json

DTU scan65 (../shared/data/dtu_scan65): images resized to 640x480 and centre-cropped to 640x448
(``pad="crop"``, as the recorded numbers were made; the default now pads the whole frame),
D = 48, 4 source views per reference (the project's own view selection and depth ranges); the
refined depth (320x224) is compared with the triangulated sparse points each view observes
(ground-truth poses, so the points are a fair depth reference): median |error| in mm, share
within 1 / 2 mm, share off by more than 10 mm; also for the points inside every object mask.

Synthetic: scenes of the held-out seeds EVAL_SEEDS (never trained on;
training seeds start at TRAIN_SEED_START), default make_scene options, 10 views at 640x512, D = 48,
4 sources; the refined depth (320x256) against the exact GT depth where the GT lies inside the
view's depth range: median relative error and shares within 0.5 / 1 / 2 %.

Validation (``--validation``): the same measure on the scenes of VALIDATION_SEEDS, rendered with
the training variety (glossy and untextured materials, lighting and exposure changes, sensor
noise); for choosing between training runs, so that no choice is made on the test scenes above.
Wide ranges (``--widen F``): every automatic depth range widened F times about its middle, same D
(coarser intervals, more hypotheses in empty space), as a robustness check; the sixth session found
our weights lose more there than the official checkpoint (DTU beyond 10 mm at 2x: 4.6 vs 1.5 %).

Rolled (``--rolled``): a ring of 8 views (640x512, seed 5, 30 degrees apart) rendered with the
camera rolled 90 degrees and scored without turning the views (``upright=False``: a rolled photo
set whose up cannot be estimated, where the network must cope with sideways images) and turned;
and the ring with every other camera rolled 180 degrees (sources turned on their own). The fourth
session's weights: 0.94 % median error unturned; a run trained without turned samples lost this
(3.2 %) while its validation score rose, so a choice between runs looks at both.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from fastmvs_cli.config import SceneConfig, ViewConfig
from fastmvs_cli.depth import FeatureCache, infer_view
from fastmvs_cli.estimator import DepthEstimator
from fastmvs_cli.depth_io import read_pfm, stem_of
from fastmvs_cli.eval.metrics import sparse_pairs
from fastmvs_cli.geometry import scale_intrinsics
from fastmvs_cli.json_io import write_json
from fastmvs_cli.scene import load_scene
from fastmvs_cli.train.variety import scene_options
from fastmvs_cli.views import plan_views
from fastmvs_cli.weights import load_model

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
#: Held-out synthetic seeds of the evaluation (below TRAIN_SEED_START: never trained on), and their kinds.
EVAL_SEEDS = tuple(range(900, 906))
EVAL_KINDS = ("object", "object", "object", "object", "facade", "room")
#: Held-out synthetic seeds for choosing between training runs (never trained on, never reported as
#: a test): rendered with the training variety of scene_options, so they are as hard as training.
VALIDATION_SEEDS = tuple(range(800, 808)) + tuple(range(810, 818)) + tuple(range(820, 824))
#: Validation seeds drawn with the second variety; the last four with the cameras on their side or
#: upside down (training turns samples instead, TrainConfig.rotate_fraction).
VALIDATION_V2 = range(810, 824)
VALIDATION_ROLL = {820: 90.0, 821: 90.0, 822: 270.0, 823: 180.0}


def _stats_abs(err: np.ndarray) -> dict:
    if err.size == 0:
        return {"count": 0}
    return {"count": int(err.size), "median_mm": float(np.median(err)), "mean_mm": float(err.mean()),
            "within_1mm": float(np.mean(err <= 1)), "within_2mm": float(np.mean(err <= 2)),
            "beyond_10mm": float(np.mean(err > 10))}


def widened(plans, factor: float):
    """Plans with each automatic depth range widened ``factor`` times about its middle (same D; the
    near end kept above 1 % of the middle). For measuring robustness to wide ranges (coarse intervals)."""
    if factor == 1.0:
        return plans
    from dataclasses import replace

    from fastmvs_cli.views import DepthRange

    out = []
    for p in plans:
        r = p.depth
        mid, half = 0.5 * (r.depth_min + r.depth_max), 0.5 * (r.depth_max - r.depth_min) * factor
        lo, hi = max(mid - half, 0.01 * mid), mid + half
        out.append(replace(p, depth=DepthRange(lo, (hi - lo) / (r.num_depth - 1), r.num_depth, hi, "fixed", r.num_points)))
    return out


def eval_dtu(model, device, every: int = 1, workspace: Path | None = None, widen: float = 1.0) -> dict:
    project = SHARED / "data" / "dtu_scan65"
    ws = Path(workspace or tempfile.mkdtemp(prefix="fastmvs_eval_dtu_"))
    scene = load_scene(project, workspace=ws, config=SceneConfig(max_size=640, pad="crop"))
    plans = widened(plan_views(scene, ViewConfig(num_src=4, num_depth=48))[::every], widen)
    inside = set(np.loadtxt(project / "points3D_ids_inside_all_masks.txt", dtype=np.int64).ravel().tolist())
    index = {int(pid): i for i, pid in enumerate(scene.point_ids)}
    cache = FeatureCache(model, scene)
    errs, errs_mask = [], []
    t0 = time.perf_counter()
    for plan in plans:
        out = infer_view(model, scene, plan, cache)
        ref = plan.ref
        ids = np.unique(ref.point3D_ids)
        ids = ids[[int(i) in index for i in ids]]
        xyz = scene.points_xyz[[index[int(i)] for i in ids]]
        K2 = scale_intrinsics(ref.camera.K, 0.5)
        pairs, in_frame = sparse_pairs(out["refined_depth"], K2, ref.cam_from_world, xyz)
        e = np.abs(pairs.pred - pairs.true)
        errs.append(e)
        # the same pairs restricted to the points inside every mask
        m_ids = np.array([int(i) in inside for i in ids])
        pm, _ = sparse_pairs(out["refined_depth"], K2, ref.cam_from_world, xyz[m_ids])
        errs_mask.append(np.abs(pm.pred - pm.true))
    secs = time.perf_counter() - t0
    res = {"views": len(plans), "size": list(scene.views[0].camera.size), "num_depth": 48, "num_src": 4,
           "all_points": _stats_abs(np.concatenate(errs)), "mask_points": _stats_abs(np.concatenate(errs_mask)),
           "seconds_per_view": secs / max(1, len(plans))}
    return res


def synthetic_scene(root: Path, seed: int, kind: str) -> Path:
    from fastmvs_cli.synthetic import make_scene

    path = root / f"eval_{seed}_{kind}"
    if not (path / "gt" / "scene.json").is_file():
        make_scene(path, kind=kind, num_views=10, size=(640, 512), seed=seed, dense_points=False)
    return path


def validation_scene(root: Path, seed: int) -> Path:
    """Scene ``seed`` of VALIDATION_SEEDS with the training variety (scene_options)."""
    from fastmvs_cli.synthetic import make_scene

    opts = scene_options(seed, version=2 if seed in VALIDATION_V2 else 1)
    if seed in VALIDATION_ROLL:
        opts["roll_deg"] = VALIDATION_ROLL[seed]
    kind = opts.pop("kind")
    path = root / f"val_{seed}_{kind}"
    if not (path / "gt" / "scene.json").is_file():
        make_scene(path, kind=kind, num_views=10, size=(640, 512), seed=seed, **opts)
    return path


def rel_to_gt(path: Path, plan, pred: np.ndarray) -> np.ndarray:
    """|pred - gt| / gt of a refined depth map [h, w] against the scene's exact GT depth (the GT pixel
    under each output centre), where the GT lies inside the plan's depth range. -> [N]."""
    gt_full = read_pfm(path / "gt" / "depth" / f"{stem_of(plan.ref.name)}.pfm")
    h, w = pred.shape
    sy, sx = gt_full.shape[0] // h, gt_full.shape[1] // w
    gt = gt_full[sy // 2::sy, sx // 2::sx][:h, :w]
    r = plan.depth
    ok = (gt > r.depth_min) & (gt < r.depth_max) & np.isfinite(pred)
    return np.abs(pred[ok] - gt[ok]) / gt[ok]


def eval_synthetic(model, device, root: Path, every: int = 1, validation: bool = False, seeds=None,
                   widen: float = 1.0) -> dict:
    rels, per_scene = [], {}
    scenes = ([validation_scene(root, s) for s in (seeds or VALIDATION_SEEDS)] if validation
              else [synthetic_scene(root, s, k) for s, k in zip(EVAL_SEEDS, EVAL_KINDS)])
    for path in scenes:
        seed, kind = path.name.split("_")[1:3]
        with tempfile.TemporaryDirectory(prefix="fastmvs_eval_syn_") as ws:
            scene = load_scene(path, workspace=Path(ws), config=SceneConfig(max_size=640, pad="crop"))
            plans = widened(plan_views(scene, ViewConfig(num_src=4, num_depth=48))[::every], widen)
            cache = FeatureCache(model, scene)
            scene_rel = []
            for plan in plans:
                scene_rel.append(rel_to_gt(path, plan, infer_view(model, scene, plan, cache)["refined_depth"]))
        sr = np.concatenate(scene_rel)
        per_scene[f"{seed}_{kind}"] = {"median_rel": float(np.median(sr)), "within_1pct": float(np.mean(sr <= 0.01))}
        rels.append(sr)
    rel = np.concatenate(rels)
    return {"scenes": per_scene, "pixels": int(rel.size), "median_rel": float(np.median(rel)),
            "within_0.5pct": float(np.mean(rel <= 0.005)), "within_1pct": float(np.mean(rel <= 0.01)),
            "within_2pct": float(np.mean(rel <= 0.02)), "beyond_10pct": float(np.mean(rel > 0.1))}


ROLL_RING = dict(num_views=8, size=(640, 512), texture_size=256, seed=5, view_step_deg=30.0)


def eval_rolled(model, device, root: Path) -> dict:
    """Median relative error and share within 1 % on the rolled rings (see the module docstring)."""
    from dataclasses import replace

    from fastmvs_cli.synthetic import make_scene

    cases = {"rolled 90, unturned": ({"roll_deg": 90.0}, False), "rolled 90, turned": ({"roll_deg": 90.0}, True),
             "half of the views upside down": ({"half_turn_every": 2}, True)}
    out = {}
    for name, (opts, upright) in cases.items():
        path = root / ("roll_" + "_".join(f"{k}{v:g}" for k, v in opts.items()))
        if not (path / "gt" / "scene.json").is_file():
            make_scene(path, **ROLL_RING, **opts)
        with tempfile.TemporaryDirectory(prefix="fastmvs_eval_roll_") as ws:
            scene = load_scene(path, workspace=Path(ws), config=SceneConfig(max_size=640, pad="crop"))
            rel = [rel_to_gt(path, plan, infer_view(model, scene, plan)["refined_depth"])
                   for plan in plan_views(scene, replace(ViewConfig(num_src=2, num_depth=48), upright=upright))]
        rel = np.concatenate(rel)
        out[name] = {"median_rel": float(np.median(rel)), "within_1pct": float(np.mean(rel <= 0.01))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", action="append", required=True, help="weights file (repeat to compare)")
    ap.add_argument("--no-dtu", action="store_true")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--every", type=int, default=1, help="use every N-th reference view (faster, noisier)")
    ap.add_argument("--scenes", type=Path, default=Path("runs/eval_scenes"), help="cache of the held-out scenes")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--validation", action="store_true", help="score on VALIDATION_SEEDS (for choosing between "
                    "runs) instead of the test scenes; implies --no-dtu")
    ap.add_argument("--seeds", type=lambda t: [int(x) for x in t.split(",")], default=None,
                    help="with --validation: only these of VALIDATION_SEEDS (comma-separated)")
    ap.add_argument("--rolled", action="store_true", help="also score the rolled rings (see above)")
    ap.add_argument("--widen", type=float, default=1.0, help="widen every automatic depth range this many times "
                    "about its middle (same D: coarser intervals), for DTU and the synthetic scenes")
    args = ap.parse_args()
    if args.seeds and (not args.validation or set(args.seeds) - set(VALIDATION_SEEDS)):
        ap.error(f"--seeds needs --validation and seeds among {VALIDATION_SEEDS}")
    if args.validation:
        args.no_dtu = True
    torch.set_num_threads(args.threads)
    results = {}
    for w in args.weights:
        if w.endswith(".pt"):  # a training checkpoint (running BatchNorm statistics as they are)
            from fastmvs_cli.train.trainer import checkpoint_model

            net = checkpoint_model(Path(w)).to(args.device)
            settings = net.settings
        else:
            net, settings = load_model(w, args.device)
        model = DepthEstimator(net, settings, torch.device(args.device))
        r = {"settings": settings.__dict__}
        if not args.no_dtu:
            if not (SHARED / "data" / "dtu_scan65").is_dir():
                print(f"skipping DTU: {SHARED / 'data' / 'dtu_scan65'} missing")
            else:
                r["dtu_scan65"] = eval_dtu(model, torch.device(args.device), args.every, widen=args.widen)
                a, m = r["dtu_scan65"]["all_points"], r["dtu_scan65"]["mask_points"]
                print(f"{w}: DTU scan65 median {a['median_mm']:.3f} mm, <=1mm {a['within_1mm']:.1%}, "
                      f">10mm {a['beyond_10mm']:.1%} ({a['count']} pts); in masks median {m['median_mm']:.3f} mm, "
                      f">10mm {m['beyond_10mm']:.1%}", flush=True)
        if not args.no_synthetic:
            args.scenes.mkdir(parents=True, exist_ok=True)
            key = "validation" if args.validation else "synthetic"
            r[key] = eval_synthetic(model, torch.device(args.device), args.scenes, args.every, args.validation,
                                    args.seeds, args.widen)
            s = r[key]
            print(f"{w}: {key} median rel {s['median_rel']:.4f}, <=1% {s['within_1pct']:.1%}, "
                  f">10% {s['beyond_10pct']:.1%} ({s['pixels']} px)", flush=True)
        if args.rolled:
            args.scenes.mkdir(parents=True, exist_ok=True)
            r["rolled"] = eval_rolled(model, torch.device(args.device), args.scenes)
            print(f"{w}: " + "; ".join(f"{k}: median rel {v['median_rel']:.2%}, <=1% {v['within_1pct']:.1%}"
                                        for k, v in r["rolled"].items()), flush=True)
        results[str(w)] = r
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_json(args.json, results)


if __name__ == "__main__":
    main()
