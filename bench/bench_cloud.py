"""Cloud benchmark (not a test): the fused point cloud on every kind of capture, the table every
fusion change is judged by.

    python bench/bench_cloud.py                          # both weights, every scene, the three columns
    python bench/bench_cloud.py --scenes templeSparseRing syn_ring --weights official
    python bench/bench_cloud.py --sweep                  # + candidate fusion settings (choosing defaults)

Scenes (each reconstructed with the default view planning and network settings, as a user runs it):

- synthetic, fresh seeds 9_100_001.. (training renders 100_000 upwards, bench_quality 9_000_001..,
  eval_weights 900-905), 640x512, exact GT: ``syn_table`` an object on a table (16 views, 10 degree
  steps, DTU-like), ``syn_ring`` objects on a dark background from a sparse ring (16 views 22.5
  degrees apart, no table), ``syn_ring_thin`` the same with a thin sparse model (about 40 points a
  view), ``syn_facade`` a facade walk, ``syn_room`` a room, ``syn_lowtex`` a low-texture object,
  ``syn_backdrop`` an object with a textured wall and floor 4 camera distances behind it, seen from
  5-15 degrees up (12 views; its views' points span about 4-25 units, as a hand-held capture with
  far background). Scores: precision (estimated points within t of the GT mesh), recall (GT
  visible-surface points, ``gt/points.ply``, within t of an estimated point) and F-score at t = 0.25
  / 0.5 / 1 % of the median GT depth; for syn_backdrop 0.25 / 0.5 / 1 % of each point's distance
  to the nearest camera (the median depth would judge the wall by the object's tolerance);
- real, ../shared/data: templeSparseRing, dtu_scan65 (1280x960, D=96), lund_door, castle-P30,
  entry-P10. Scores against the sparse points observed in >= 3 images: the share with a cloud point
  within 0.5 % of their depth (the median z over the views observing them), the median relative
  sparse-to-cloud distance, point counts; DTU also the points inside every object mask (recall at
  1 mm and the median distance in mm).

Columns: ``default`` (FuseConfig()), ``paper`` (``--eta 0.12 --views 3``), ``colmap``
(``pycolmap.stereo_fusion`` with its defaults on the same maps exported by ``fastmvs export``) and,
with ``--sweep``, candidate settings. Depth maps are cached per (weights, scene) under ``--out``
(default runs/bench_cloud); fusion runs in memory (no PLY). Writes OUT/results.json and OUT/table.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fastmvs_cli.config import DEFAULT_WEIGHTS, FuseConfig, NetworkConfig, SceneConfig, ViewConfig, to_dict
from fastmvs_cli.depth_io import read_pfm
from fastmvs_cli.eval import cloud as cloud_mod
from fastmvs_cli.eval.masks import read_point_ids
from fastmvs_cli.json_io import write_json

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
OFFICIAL = SHARED / "reference" / "fastmvsnet_official" / "pretrained.pth"
GT_FRACTIONS = (0.0025, 0.005, 0.01)
log = logging.getLogger("fastmvs")


@dataclass(frozen=True)
class Scene:
    name: str
    project: str | None = None  # real: folder in ../shared/data
    kind: str = "object"  # synthetic: make_scene kind
    seed: int = 0
    views: int = 16
    options: tuple[tuple[str, object], ...] = ()
    relative: bool = False  # synthetic: thresholds as fractions of each point's distance to the nearest camera

    @property
    def synthetic(self) -> bool:
        return self.project is None


LOW_TEXTURE = (("texture_richness", 0.2), ("untextured_fraction", 0.5), ("glossy_fraction", 0.3))
RING = (("table", False), ("view_step_deg", 22.5))
SCENES = [
    Scene("syn_table", kind="object", seed=9_100_001),
    Scene("syn_ring", kind="object", seed=9_100_002, options=RING),
    Scene("syn_ring_thin", kind="object", seed=9_100_008, options=RING + (("points_per_view", 40),)),
    Scene("syn_facade", kind="facade", seed=9_100_004, views=12),
    Scene("syn_room", kind="room", seed=9_100_005, views=12),
    Scene("syn_lowtex", kind="object", seed=9_100_006, views=12, options=LOW_TEXTURE),
    Scene("syn_backdrop", kind="object", seed=9_100_009, views=12,
          options=(("backdrop", 4.0), ("elevation_deg", (5.0, 15.0))), relative=True),
    Scene("templeSparseRing", project="templeSparseRing"),
    Scene("dtu_scan65", project="dtu_scan65"),
    Scene("lund_door", project="lund_door"),
    Scene("castle-P30", project="castle-P30"),
    Scene("entry-P10", project="entry-P10"),
]

#: Fusion settings compared by --sweep (name -> FuseConfig fields over the defaults).
SWEEP = {
    "rel0.5%": dict(rel_depth=0.005),
    "rel2%": dict(rel_depth=0.02),
    "v1": dict(views=1),
    "v3": dict(views=3),
    "chk8": dict(check_views=8),
    "p0.05": dict(prob=0.05),
    "p0.2": dict(prob=0.2),
    "eta1_v2": dict(eta=1.0, views=2),
    "defaults_until_2026_12": dict(eta=0.12, views=3, prob=0.2),  # the paper's rule at --prob 0.2
}


def project_dir(spec: Scene, out: Path) -> Path:
    """The scene's COLMAP project (synthetic ones rendered once into OUT/scenes/<name>)."""
    if not spec.synthetic:
        return SHARED / "data" / spec.project
    from fastmvs_cli.synthetic import make_scene

    p = out / "scenes" / spec.name
    if not (p / "sparse").is_dir():
        make_scene(p, kind=spec.kind, num_views=spec.views, size=(640, 512), seed=spec.seed, **dict(spec.options))
    return p


def depth_stage(spec: Scene, weights: Path, label: str, out: Path, view_config: ViewConfig = ViewConfig(),
                spatial_propagation: bool = NetworkConfig.spatial_propagation):
    """(scene, plans, workspace) with every view's depth maps in WORKSPACE/depth (cached)."""
    from fastmvs_cli.devices import resolve_device
    from fastmvs_cli.reconstruct import compute_depth_maps
    from fastmvs_cli.scene import load_scene
    from fastmvs_cli.views import plan_views
    from fastmvs_cli.estimator import load_estimator

    ws = out / label / spec.name
    scene = load_scene(project_dir(spec, out), workspace=ws, config=SceneConfig())
    plans = plan_views(scene, view_config)
    device = resolve_device("auto")
    model = load_estimator(weights, device, NetworkConfig().precision, spatial_propagation=spatial_propagation)
    t = time.perf_counter()
    run = compute_depth_maps(scene, plans, model, ws)
    if run.computed:
        log.warning("%s / %s: %d depth maps in %.1f s", label, spec.name, len(run.computed), time.perf_counter() - t)
    return scene, plans, ws


def fuse_cloud(scene, plans, ws: Path, config: FuseConfig):
    """FusedCloud of the workspace's maps with ``config`` (neighbours: the sources, as reconstruct)."""
    from fastmvs_cli.fusion import fuse_views, neighbour_stems, plan_neighbours, scene_inputs

    nbs = plan_neighbours(plans) if config.check_views is None else neighbour_stems(scene, config)
    return fuse_views(scene_inputs(scene, ws / "depth", nbs), config, "cpu")


def colmap_cloud(scene, plans, ws: Path) -> tuple[np.ndarray, float]:
    """pycolmap.stereo_fusion (its defaults) on the maps exported as a COLMAP workspace -> (xyz, seconds)."""
    from colmap_fusion import colmap_fuse

    from fastmvs_cli.export import run_export
    from fastmvs_cli.fusion import plan_neighbours

    exp = run_export(scene, FuseConfig(), ws, device="cpu", neighbours=plan_neighbours(plans))
    t = time.perf_counter()
    xyz, _ = colmap_fuse(exp, ws / "colmap_fused.ply")
    return xyz, time.perf_counter() - t


class Truth:
    """What a scene's clouds are scored against."""

    def __init__(self, spec: Scene, scene, project: Path):
        self.spec = spec
        if spec.synthetic:
            self.mesh = cloud_mod.read_mesh(project / "gt" / "mesh.ply")
            self.gt_points = cloud_mod.read_points(project / "gt" / "points.ply")
            depths = [read_pfm(p)[::4, ::4] for p in sorted((project / "gt" / "depth").glob("*.pfm"))]
            d = np.concatenate([x[x > 0] for x in depths])
            self.thresholds = tuple(f * float(np.median(d)) for f in GT_FRACTIONS)
            self.centres = np.stack([v.centre for v in scene.views]) if spec.relative else None  # [V, 3]
            return
        track = scene.track_length
        good = track >= 3
        z_lists: dict[int, list[float]] = {}
        index = {int(p): k for k, p in enumerate(scene.point_ids.tolist())}
        for v in scene.views:
            ids = [index[int(i)] for i in v.point3D_ids.tolist() if int(i) in index]
            if not ids:
                continue
            T = v.cam_from_world
            z = scene.points_xyz[ids] @ T[2, :3] + T[2, 3]
            for k, zz in zip(ids, z.tolist()):
                z_lists.setdefault(k, []).append(zz)
        depth = np.array([np.median(z_lists[k]) if k in z_lists else np.nan for k in range(len(scene.point_ids))])
        good &= np.isfinite(depth) & (depth > 0)
        self.sparse = scene.points_xyz[good]
        self.sparse_depth = depth[good]
        self.mask_sparse = None
        ids_file = next((f for f in (project / "points3D_ids_inside_all_masks.txt",
                                     project / "masks" / "points3D_ids_inside_all_masks.txt") if f.is_file()), None)
        if ids_file is not None:
            self.mask_sparse = scene.points_xyz[np.isin(scene.point_ids, read_point_ids(ids_file))]

    def score(self, xyz: np.ndarray) -> dict:
        out: dict = {"points": int(len(xyz))}
        if self.spec.synthetic:
            if self.centres is not None:  # thresholds: the fractions of each point's distance to the cameras
                s, ts = cloud_mod.evaluate_cloud(xyz, self.gt_points, (), self.mesh, self.centres,
                                                 GT_FRACTIONS)["relative"], GT_FRACTIONS
            else:
                s, ts = cloud_mod.evaluate_cloud(xyz, self.gt_points, self.thresholds, self.mesh), self.thresholds
            for f, t in zip(GT_FRACTIONS, ts):
                key = f"{100 * f:g}%"
                out[f"P@{key}"], out[f"R@{key}"], out[f"F@{key}"] = (
                    100 * s["precision"][float(t)], 100 * s["recall"][float(t)], 100 * s["fscore"][float(t)])
            return out
        d = cloud_mod.nearest_distances(self.sparse, xyz)
        rel = d / self.sparse_depth
        out["cover@0.5%"] = 100 * float(np.mean(rel <= 0.005))
        out["sparse_to_cloud_rel_median_%"] = 100 * float(np.median(rel))
        if self.mask_sparse is not None:
            dm = cloud_mod.nearest_distances(self.mask_sparse, xyz)
            out["mask_R@1mm"] = 100 * float(np.mean(dm <= 1.0))
            out["mask_median_mm"] = float(np.median(dm))
        return out


def weights_list(which: list[str]) -> list[tuple[str, Path]]:
    out = []
    for w in which:
        if w == "official":
            if not OFFICIAL.is_file():
                sys.exit(f"{OFFICIAL}: the official checkpoint is needed (../shared beside the repository)")
            out.append(("official", OFFICIAL))
        elif w == "ours":
            out.append(("ours", DEFAULT_WEIGHTS))
        else:
            out.append((Path(w).stem, Path(w)))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="*", default=[s.name for s in SCENES])
    ap.add_argument("--weights", nargs="*", default=["official", "ours"], help="official, ours or paths")
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench_cloud")
    ap.add_argument("--sweep", action="store_true", help="also fuse with the candidate settings in SWEEP")
    ap.add_argument("--no-colmap", action="store_true", help="skip pycolmap.stereo_fusion")
    ap.add_argument("--only", nargs="*", help="fusion columns to run (default: all)")
    ap.add_argument("--planes-per-640", type=int, help="ViewConfig.planes_per_640 (default: ViewConfig's); "
                    "the weights' label gets '@pN'")
    ap.add_argument("--spatial-propagation", action=argparse.BooleanOptionalAction,
                    default=NetworkConfig.spatial_propagation,
                    help="the depth stage's spatial propagation (off: the weights' label gets '-nosp')")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    specs = [s for s in SCENES if s.name in a.scenes]
    columns = {"default": FuseConfig(), "paper": FuseConfig(eta=0.12, views=3)}
    if a.sweep:
        columns.update({k: replace(FuseConfig(), **v) for k, v in SWEEP.items()})
    if a.only:
        columns = {k: v for k, v in columns.items() if k in a.only}
    results_path = a.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    view_config = ViewConfig() if a.planes_per_640 is None else ViewConfig(planes_per_640=a.planes_per_640)
    for label, weights in weights_list(a.weights):
        if a.planes_per_640 is not None:
            label = f"{label}@p{a.planes_per_640}"
        if not a.spatial_propagation:
            label = f"{label}-nosp"
        for spec in specs:
            scene, plans, ws = depth_stage(spec, weights, label, a.out, view_config, a.spatial_propagation)
            truth = Truth(spec, scene, project_dir(spec, a.out))
            row = results.setdefault(label, {}).setdefault(spec.name, {})
            for col, cfg in columns.items():
                try:
                    cloud = fuse_cloud(scene, plans, ws, cfg)
                except Exception as e:  # a failed setting is a result too (e.g. too few neighbours)
                    row[col] = {"error": str(e)}
                    continue
                t = cloud.totals()
                row[col] = {**truth.score(cloud.xyz), "seconds": cloud.seconds,
                            "photometric": t["photometric"], "config": to_dict(cfg)}
                print(label, spec.name, col, json.dumps({k: v for k, v in row[col].items() if k != "config"}), flush=True)
            if not a.no_colmap and (not a.only or "colmap" in a.only):
                xyz, secs = colmap_cloud(scene, plans, ws)
                row["colmap"] = {**truth.score(xyz), "seconds": secs}
                print(label, spec.name, "colmap", json.dumps(row["colmap"]), flush=True)
            a.out.mkdir(parents=True, exist_ok=True)
            write_json(results_path, results)
    (a.out / "table.md").write_text(table(results))
    print(table(results))


MAIN_COLUMNS = ("default", "paper", "colmap", "defaults_until_2026_12")


def _cell(r: dict | None) -> str:
    if r is None:
        return ""
    if "error" in r:
        return "error"
    if "F@0.5%" in r:
        f = r["F@0.5%"]
        return "-" if f != f else f"F {f:.1f} (P {r['P@0.5%']:.1f} / R {r['R@0.5%']:.1f}), {r['points']:,}"
    extra = f"; mask R@1mm {r['mask_R@1mm']:.1f} %, median {r['mask_median_mm']:.3f} mm" if "mask_R@1mm" in r else ""
    return f"{r['cover@0.5%']:.1f} %, {r['points']:,}{extra}"


def table(results: dict) -> str:
    """Markdown: per weights, the main columns per scene (synthetic: F-score at 0.5 % with precision /
    recall and points; real: sparse points covered within 0.5 % and points), then every column's
    mean synthetic F@0.5 % and mean real coverage (the sweep)."""
    lines = []
    for label, scenes in results.items():
        lines += [f"\n### {label}\n", "| scene | " + " | ".join(MAIN_COLUMNS) + " |", "|---" * (len(MAIN_COLUMNS) + 1) + "|"]
        for name, row in scenes.items():
            lines.append(f"| {name} | " + " | ".join(_cell(row.get(c)) for c in MAIN_COLUMNS) + " |")
        cols = sorted({c for r in scenes.values() for c in r}, key=lambda c: (c not in MAIN_COLUMNS, c))
        lines += ["", "| column | mean synthetic F@0.5 % | mean real cover@0.5 % | seconds (all scenes) |", "|---|---|---|---|"]
        for c in cols:
            f = [r[c]["F@0.5%"] for r in scenes.values() if "F@0.5%" in r.get(c, {})]
            cov = [r[c]["cover@0.5%"] for r in scenes.values() if "cover@0.5%" in r.get(c, {})]
            sec = sum(r[c].get("seconds", 0.0) for r in scenes.values() if c in r)
            fm = sum(0.0 if x != x else x for x in f) / len(f) if f else float("nan")
            cm = sum(cov) / len(cov) if cov else float("nan")
            lines.append(f"| {c} | {fm:.1f} | {cm:.1f} | {sec:.1f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
