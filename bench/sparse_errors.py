"""Where two (or more) sets of depth maps miss the sparse points: per view and by image region.

    python bench/sparse_errors.py ../shared/data/templeSparseRing \\
        --workspace official=runs/bench_quality/official-.../templeSparseRing-.../workspace \\
        --workspace ours=runs/bench_quality/fastmvsnet-.../templeSparseRing-.../workspace

Every workspace is scored on the same points (track >= EvalConfig.min_track, seen by the view),
sampled as ``fastmvs eval`` samples them (:func:`fastmvs_cli.eval.metrics.sparse_pairs`). Each
point is described in the user's original image: distance to the nearest dark pixel (intensity
below --dark; the black background of an object photographed on black) and the local gradient
magnitude (Sobel, mean over 9x9 px). Printed: share within --rel of the depth (and beyond 5 %) per
view and per bin of those two features, and how the first workspace differs from each other one on
the same pairs (the pairs only one gets, a sign test, an interval from resampling views). Used to
find where the temple gap was (sixth session) and to weigh issue 20's last differences.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import cv2
import numpy as np

from fastmvs_cli.config import EvalConfig, SceneConfig
from fastmvs_cli.depth_io import read_cam_txt, read_pfm, stem_of
from fastmvs_cli.eval.inputs import colmap_camera, img_from_cam
from fastmvs_cli.eval.masks import read_point_ids
from fastmvs_cli.eval.metrics import sample_depth
from fastmvs_cli.scene import load_scene

DIST_BINS = (0, 3, 6, 10, 20, 40, np.inf)
GRAD_BINS = (0, 20, 40, 80, 160, np.inf)


def point_errors(scene, workspaces: dict[str, Path], dark: float, ids: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per (view, point): view index, distance to dark, gradient, and |rel error| per workspace;
    ids: only these sparse points (fastmvs eval's object points), else every long-enough track."""
    cfg = EvalConfig()
    good = scene.point_ids[scene.track_length >= cfg.min_track]
    if ids is not None:
        good = good[np.isin(good, ids)]
    index = dict(zip(scene.point_ids.tolist(), range(len(scene.point_ids))))
    cols: dict[str, list] = {"view": [], "dist": [], "grad": [], "z": [], **{k: [] for k in workspaces}}
    for vi, view in enumerate(scene.views):
        ids = view.point3D_ids[np.isin(view.point3D_ids, good)]
        if not len(ids):
            continue
        xyz = scene.points_xyz[[index[int(i)] for i in ids]]  # [N, 3] world
        T = view.cam_from_world
        xyz_cam = xyz @ T[:3, :3].T + T[:3, 3]  # [N, 3]
        cam0 = colmap_camera(scene.cameras[view.camera_id])
        uv0 = img_from_cam(cam0)(xyz_cam)  # [N, 2] original image pixels
        img = cv2.imread(str(scene.images_dir / view.name), cv2.IMREAD_GRAYSCALE).astype(np.float32)
        dist = cv2.distanceTransform((img >= dark).astype(np.uint8), cv2.DIST_L2, 5)
        gx, gy = cv2.Sobel(img, cv2.CV_32F, 1, 0), cv2.Sobel(img, cv2.CV_32F, 0, 1)
        grad = cv2.blur(np.sqrt(gx * gx + gy * gy), (9, 9))
        x = np.clip(uv0[:, 0].astype(np.int64), 0, img.shape[1] - 1)
        y = np.clip(uv0[:, 1].astype(np.int64), 0, img.shape[0] - 1)
        errs, inside = {}, np.ones(len(ids), bool)
        for name, ws in workspaces.items():
            stem = stem_of(view.name)
            depth = read_pfm(ws / "depth" / f"{stem}.pfm").astype(np.float64)
            cam = read_cam_txt(ws / "depth" / f"{stem}_cam.txt")
            pc = xyz @ cam.cam_from_world[:3, :3].T + cam.cam_from_world[:3, 3]  # [N, 3] in the map's camera
            uvw = pc @ cam.K.T
            uv = uvw[:, :2] / uvw[:, 2:]
            h, w = depth.shape
            inside &= (pc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            est = sample_depth(depth, uv, cfg.edge_tolerance, nearest_fallback=True)
            errs[name] = np.where(est > 0, np.abs(est - pc[:, 2]) / pc[:, 2], np.inf)  # no estimate: a miss
            z = pc[:, 2]  # the point's depth (the same pose in every workspace)
        # points outside the map (cropped borders) are no samples, as in eval's sparse_pairs
        cols["view"].append(np.full(int(inside.sum()), vi))
        cols["dist"].append(dist[y, x][inside])
        cols["grad"].append(grad[y, x][inside])
        cols["z"].append(z[inside])
        for name in workspaces:
            cols[name].append(errs[name][inside])
    return {k: np.concatenate(v) for k, v in cols.items()}


def paired(e: dict[str, np.ndarray], a: str, b: str, hit, what: str, draws: int = 2000, seed: int = 0) -> str:
    """How workspaces ``a`` and ``b`` differ on the same pairs: pairs only one gets ``hit`` (a test
    of a workspace's errors -> bool per pair), the exact two-sided sign test of those (McNemar's),
    and a 95 % interval of the difference in share (points of a) from resampling whole views
    (pairs within a view are not independent: one wrong patch misses many points at once)."""
    ha, hb = hit(e[a]), hit(e[b])
    only_a, only_b = int((ha & ~hb).sum()), int((hb & ~ha).sum())
    n, k = only_a + only_b, min(only_a, only_b)
    # two-sided exact binomial p at 1/2, summed in logs (n may be thousands)
    logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2) for i in range(k + 1)]
    p = min(1.0, 2 * sum(math.exp(x) for x in logs)) if n else 1.0
    views, at = np.unique(e["view"], return_inverse=True)
    gain = np.bincount(at, weights=ha.astype(float) - hb)  # [views] pairs only a minus pairs only b
    count = np.bincount(at).astype(float)  # [views] pairs
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(views), size=(draws, len(views)))
    diff = 100 * gain[pick].sum(1) / count[pick].sum(1)
    lo, hi = np.percentile(diff, [2.5, 97.5])
    return (f"{what}, {a} - {b}: {100 * (ha.mean() - hb.mean()):+.2f} points ({only_a} pairs only {a}, {only_b} only {b}; "
            f"sign test p = {p:.2g}; 95 % interval over views {lo:+.2f} .. {hi:+.2f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("project", type=Path)
    ap.add_argument("--workspace", action="append", required=True, help="LABEL=DIR (a workspace with depth/)")
    ap.add_argument("--max-size", type=int, default=640, help="as the depth maps were made (for undistortion)")
    ap.add_argument("--rel", type=float, default=0.01, help="relative error counted as a hit")
    ap.add_argument("--dark", type=float, default=30.0, help="intensity (0-255) below which a pixel is background")
    ap.add_argument("--beyond", type=float, default=None,
                    help="also compare the shares of pairs whose error exceeds this (scene units; DTU: 10 mm)")
    ap.add_argument("--point-ids", type=Path, default=None,
                    help="only these sparse points (default: the project's points3D_ids_inside_all_masks.txt "
                         "when it has one, as fastmvs eval)")
    args = ap.parse_args()
    workspaces = {}
    for item in args.workspace:
        label, _, path = item.partition("=")
        workspaces[label] = Path(path)
    scene = load_scene(args.project, workspace=next(iter(workspaces.values())),
                       config=SceneConfig(max_size=args.max_size))
    ids_file = args.point_ids or args.project / "points3D_ids_inside_all_masks.txt"
    ids = read_point_ids(ids_file) if ids_file.is_file() else None
    if ids is not None:
        print(f"points: those listed in {ids_file}")
    e = point_errors(scene, workspaces, args.dark, ids)
    names = list(workspaces)
    print(f"{len(e['view'])} (view, point) pairs; within {100 * args.rel:g} %: "
          + ", ".join(f"{n} {100 * np.mean(e[n] < args.rel):.1f} %" for n in names))

    def row(label: str, m: np.ndarray) -> str:
        hits = "  ".join(f"{n} {100 * np.mean(e[n][m] < args.rel):5.1f}" for n in names)
        far = "  ".join(f"{100 * np.mean(e[n][m] > 0.05):4.1f}" for n in names)
        return f"  {label:<18} n={int(m.sum()):6d}   within: {hits}   beyond 5 %: {far}"

    for other in names[1:]:
        print(paired(e, names[0], other, lambda err: err < args.rel, f"within {100 * args.rel:g} %"))
        if args.beyond is not None:
            print(paired(e, names[0], other, lambda err: err * e["z"] > args.beyond, f"beyond {args.beyond:g} (scene units)"))
    print("per view")
    for vi in np.unique(e["view"]):
        print(row(scene.views[int(vi)].name, e["view"] == vi))
    for key, bins, title in (("dist", DIST_BINS, "distance to a dark pixel (px, original image)"),
                             ("grad", GRAD_BINS, "gradient magnitude (mean over 9x9 px)")):
        print(title)
        for lo, hi in zip(bins[:-1], bins[1:]):
            m = (e[key] >= lo) & (e[key] < hi)
            if m.any():
                print(row(f"[{lo:g}, {hi:g})", m))


if __name__ == "__main__":
    main()
