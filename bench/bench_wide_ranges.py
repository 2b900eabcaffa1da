"""Wide depth ranges (issue 16.2), a measurement, not a test: depth hypotheses of the views whose
automatic range is wide (far / near large), linear vs inverse-depth planes vs a second pass over
the narrowed range, per scene and per view.

    python bench/bench_wide_ranges.py --scenes lund_door templeSparseRing --weights default official \
        --methods linear inverse second --out runs/wide --views all

Every scene at max side 640 with D = 48 (``--num-depth``) and 4 sources (the project's own view selection and
ranges); each view's refined depth is scored against the sparse points it observes (share within
1 % of their depth; on DTU also the median error in mm and the share beyond 10 mm) and, on
synthetic scenes, against the exact GT depth (share of pixels within 1 %, where the GT lies in the
view's first range). Synthetic scenes: ``room`` (make_scene kind room, its ranges as they come) and
``object_far`` (an object ring whose far ends are stretched 3x, as far background points do);
``NAME@farF``: any scene with the far ends stretched F times (``object@farF``: the object_far scene);
``backdrop_a`` / ``backdrop_b``: object rings seen from 5-15 degrees up with a textured wall and floor
4 camera distances out behind them (SyntheticConfig.backdrop), ranges about 4-25 as they come.
Methods (a suffix ``_sp``: the depth stage's spatial propagation after the network, at
SpatialPropagationConfig's defaults): ``linear`` (even planes), ``inverse`` (planes even in 1/d), ``second`` (linear, then a
second pass over the narrowed range, ViewConfig.second_pass_*), ``inverse_second``; a suffix ``_xK``
(``linear_x2``) takes K times the planes over the same range. ``--views
wide`` runs the non-linear methods only on the views with far/near >= --ratio (the others are
unchanged by 'auto' settings); per-view results are cached in OUT/<weights>/<scene>.json.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from fastmvs_cli.config import DEFAULT_WEIGHTS, NetworkConfig, SceneConfig, SpatialPropagationConfig, ViewConfig
from fastmvs_cli.depth import FeatureCache, infer_view
from fastmvs_cli.depth_choice import view_inputs
from fastmvs_cli.depth_io import read_pfm, stem_of
from fastmvs_cli.eval.metrics import sparse_pairs
from fastmvs_cli.geometry import scale_intrinsics
from fastmvs_cli.json_io import write_json
from fastmvs_cli.spatial_propagation import propagate
from fastmvs_cli.scene import load_scene
from fastmvs_cli.views import narrowed_range, plan_views
from fastmvs_cli.estimator import load_estimator

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
WEIGHTS = {"default": DEFAULT_WEIGHTS, "official": SHARED / "reference" / "fastmvsnet_official" / "pretrained.pth"}
REAL = ("dtu_scan65", "lund_door", "templeSparseRing", "castle-P30", "entry-P10")
SECOND = (2.0, 98.0, 0.1, 0.3)


def synthetic(root: Path, name: str) -> Path:
    from fastmvs_cli.synthetic import make_scene

    path = root / name
    if not (path / "gt" / "points.ply").is_file():  # the GT visible surface, for bench_backdrop's clouds
        backdrop = {"backdrop": 4.0, "elevation_deg": (5.0, 15.0)}  # a far wall behind the object, seen low
        kind, seed, opts = {"room": ("room", 9_100_001, {}), "object_far": ("object", 9_100_002, {}),
                            "backdrop_a": ("object", 9_100_002, backdrop),
                            "backdrop_b": ("object", 9_100_003, backdrop)}[name]
        make_scene(path, kind=kind, num_views=8, size=(640, 512), seed=seed, **opts)
    return path


def method_plan(plan, method: str):
    """The plan with ``method``'s hypotheses; a suffix ``_xK`` takes K times the planes over the same range
    (a suffix ``_sp``, the spatial propagation after the network, is the run's, not the plan's)."""
    method, _, times = method.removesuffix("_sp").partition("_x")
    r = plan.depth
    r = replace(r, sampling="inverse" if method.startswith("inverse") else "linear",
                second_pass=SECOND if method.endswith("second") else None)
    if times:
        d = int(times) * r.num_depth
        r = replace(r, num_depth=d, depth_interval=(r.depth_max - r.depth_min) / (d - 1))
    return replace(plan, depth=r)


def score(scene, plan, out, index, gt_dir: Path | None, first_range, dtu: bool) -> dict:
    ref = plan.ref
    ids = np.unique(ref.point3D_ids)
    ids = ids[[int(i) in index for i in ids]]
    xyz = scene.points_xyz[[index[int(i)] for i in ids]]
    pairs, _ = sparse_pairs(out["refined_depth"], scale_intrinsics(ref.camera.K, 0.5), ref.cam_from_world, xyz)
    err = np.abs(pairs.pred - pairs.true)
    res = {"n": int(err.size), "w1": int((err <= 0.01 * pairs.true).sum())}
    if dtu:
        res["err_mm"] = err.astype(np.float32).tolist()
    if gt_dir is not None:
        gt_full = read_pfm(gt_dir / f"{stem_of(ref.name)}.pfm")
        pred = out["refined_depth"]
        h, w = pred.shape
        sy, sx = gt_full.shape[0] // h, gt_full.shape[1] // w
        gt = gt_full[sy // 2::sy, sx // 2::sx][:h, :w]
        ok = (gt > first_range[0]) & (gt < first_range[1]) & np.isfinite(pred)
        rel = np.abs(pred[ok] - gt[ok]) / gt[ok]
        res.update(gt_n=int(ok.sum()), gt_w1=int((rel <= 0.01).sum()))
    return res


def run_scene(name: str, wname: str, methods, views_mode: str, ratio: float, out: Path, root: Path,
              num_depth: int = 48, max_size: int = 640, gn_steps: int = NetworkConfig.gn_steps) -> dict:
    f = out / wname / f"{name}.json"
    cache_res = json.loads(f.read_text()) if f.is_file() else {}
    far = 3.0 if name == "object_far" else 1.0
    if "@far" in name:  # NAME@farF: the far end of every range stretched F times (far background points)
        name, far = name.split("@far")[0], float(name.split("@far")[1])
        name = "object_far" if name == "object" else name
    if name in REAL:
        project, gt_dir = SHARED / "data" / name, None
    else:
        project = synthetic(root, name)
        gt_dir = project / "gt" / "depth"
    ws = root / f"ws_{name}_{max_size}"
    scene = load_scene(project, workspace=ws, config=SceneConfig(max_size=max_size))
    plans = plan_views(scene, ViewConfig(num_src=4, num_depth=num_depth))
    if far != 1.0:  # far background: the far end of every range stretched
        plans = [replace(p, depth=replace(p.depth, depth_max=far * p.depth.depth_max,
                                          depth_interval=(far * p.depth.depth_max - p.depth.depth_min)
                                          / (num_depth - 1)))
                 for p in plans]
    index = {int(pid): i for i, pid in enumerate(scene.point_ids)}
    model = load_estimator(str(WEIGHTS[wname]), "cpu", "float32", gn_steps=gn_steps)
    fc = FeatureCache(model, scene)
    for plan in plans:
        r = plan.depth
        rat = r.depth_max / r.depth_min
        vres = cache_res.setdefault(plan.ref.name, {"range": [r.depth_min, r.depth_max], "ratio": rat})
        for m in methods:
            if m in vres or (m != "linear" and views_mode == "wide" and rat < ratio):
                continue
            t0 = time.perf_counter()
            p = method_plan(plan, m)
            o = infer_view(model, scene, p, fc)
            narrow = narrowed_range(p.depth, o["refined_depth"], o["confidence"])
            if narrow is not None:
                o = infer_view(model, scene, replace(p, depth=narrow), fc)
            if m.endswith("_sp"):  # the depth stage's spatial propagation at its defaults
                o, _ = propagate(view_inputs(scene, p, o["refined_depth"].shape, fc), o, SpatialPropagationConfig())
            vres[m] = score(scene, p, o, index, gt_dir, (r.depth_min, r.depth_max), name == "dtu_scan65")
            if narrow is not None:
                vres[m]["narrow"] = [narrow.depth_min, narrow.depth_max]
            print(f"{wname} {name} {plan.ref.name} ratio {rat:.2f} {m}: {vres[m]['w1'] / max(vres[m]['n'], 1):.3f}"
                  f" ({time.perf_counter() - t0:.1f} s)", flush=True)
            f.parent.mkdir(parents=True, exist_ok=True)
            write_json(f, cache_res)
    return cache_res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=list(REAL) + ["room", "object_far"])
    ap.add_argument("--weights", nargs="+", default=["default", "official"])
    ap.add_argument("--methods", nargs="+", default=["linear", "inverse", "second"])
    ap.add_argument("--views", choices=("all", "wide"), default="all")
    ap.add_argument("--ratio", type=float, default=3.0, help="--views wide: far/near of the views run")
    ap.add_argument("--out", type=Path, default=Path("/tmp/fastmvs_wide"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--num-depth", type=int, default=48, help="D of every view (methods _xK: K times it)")
    ap.add_argument("--max-size", type=int, default=640, help="longest side of the network images")
    ap.add_argument("--gn-steps", type=int, default=NetworkConfig.gn_steps, help="Gauss-Newton steps")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    root = a.out / "scenes"
    for w in a.weights:
        for s in a.scenes:
            run_scene(s, w, a.methods, a.views, a.ratio, a.out, root, a.num_depth, a.max_size, a.gn_steps)


if __name__ == "__main__":
    main()
