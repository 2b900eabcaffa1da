"""Which photometric threshold (``--prob``) fuses better? Measured on a workspace's depth maps.

    python bench/fuse_prob.py ../shared/data/dtu_scan65 --workspace /tmp/scan65_ws --probs 0.1 0.2 0.3 0.5 0.7

For each threshold (eta, V fixed) it fuses the depth maps and scores the result against the
project's sparse points (on DTU: true poses, points triangulated with them; the 5,251 ids of
``points3D_ids_inside_all_masks.txt`` when present, else all with track >= 3):

- accuracy of what the cloud is made of: at every (view, pixel) where a sparse point projects and
  the pixel survived both filters, the depth error |D - z_sparse| (median, share above 1 and 2
  units: mm on DTU);
- completeness: the share of sparse points with a fused point within 0.5 / 1 / 2 units;
- the number of fused points.
A better threshold keeps completeness without letting more bad pixels into the cloud.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from fastmvs_cli.config import FuseConfig, SceneConfig
from fastmvs_cli.depth_io import read_cam_txt, read_pfm
from fastmvs_cli.fusion import fuse_views, neighbour_stems, scene_inputs
from fastmvs_cli.json_io import write_json
from fastmvs_cli.scene import load_scene


def sparse_reference(scene, project: Path, min_track: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(ids [P], xyz [P, 3]) of the sparse points used as reference."""
    ids_file = project / "points3D_ids_inside_all_masks.txt"
    ids = np.asarray(scene.point_ids)
    if ids_file.is_file():
        keep = np.isin(ids, np.loadtxt(ids_file, dtype=np.int64).reshape(-1))
    else:
        counts = {}
        for v in scene.views:
            for pid in np.asarray(v.point3D_ids).tolist():
                counts[pid] = counts.get(pid, 0) + 1
        keep = np.array([counts.get(int(i), 0) >= min_track for i in ids])
    return ids[keep], np.asarray(scene.points_xyz)[keep]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("project", type=Path)
    ap.add_argument("--workspace", type=Path, default=None)
    ap.add_argument("--max-size", type=int, default=SceneConfig.max_size, help="as used for the depth maps")
    ap.add_argument("--probs", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.5, 0.7])
    ap.add_argument("--eta", type=float, default=FuseConfig.eta)
    ap.add_argument("--min-views", dest="min_views", type=int, default=FuseConfig.views)
    ap.add_argument("--thresholds", type=float, nargs=3, default=[0.5, 1.0, 2.0],
                    help="distances in scene units (mm on DTU) for the error shares and recalls")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()

    import open3d as o3d

    scene = load_scene(a.project, workspace=a.workspace, config=SceneConfig(max_size=a.max_size))
    ws = Path(scene.workspace)
    nbs = neighbour_stems(scene, FuseConfig())
    items = scene_inputs(scene, ws / "depth", nbs)
    ids, xyz = sparse_reference(scene, a.project)
    id_set = set(ids.tolist())
    xyz_of = dict(zip(np.asarray(scene.point_ids).tolist(), np.asarray(scene.points_xyz)))
    # per view: (flat depth-map pixel, sparse depth) of the reference points it observes
    obs = []
    for it, v in zip(items, scene.views):
        cam = read_cam_txt(it.camera)
        h, w = read_pfm(it.depth).shape
        pids = [p for p in np.asarray(v.point3D_ids).tolist() if p in id_set]
        if not pids:
            obs.append((np.zeros(0, np.int64), np.zeros(0)))
            continue
        X = np.stack([xyz_of[p] for p in pids])
        xc = X @ cam.cam_from_world[:3, :3].T + cam.cam_from_world[:3, 3]
        uv = xc @ cam.K.T
        u, vv, z = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2], xc[:, 2]
        col, row = np.floor(u).astype(int), np.floor(vv).astype(int)
        ok = (z > 0) & (col >= 0) & (row >= 0) & (col < w) & (row < h)
        obs.append((row[ok] * w + col[ok], z[ok]))
    print(f"{len(scene.views)} views, {len(ids)} reference sparse points, "
          f"{sum(len(o[0]) for o in obs)} observations in the depth maps")
    ref_pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))

    t0, t1, t2 = a.thresholds
    rows = []
    for prob in a.probs:
        cfg = FuseConfig(prob=prob, eta=a.eta, views=a.min_views)
        t = time.perf_counter()
        cloud = fuse_views(items, cfg, "cpu")
        secs = time.perf_counter() - t
        errs = []
        for i, it in enumerate(items):
            pix, z = obs[i]
            if not len(pix):
                continue
            kept = cloud.pixel_index[cloud.view_index == i]
            m = np.isin(pix, kept)
            d = read_pfm(it.depth).reshape(-1)[pix[m]]
            errs.append(np.abs(d - z[m]))
        e = np.concatenate(errs) if errs else np.zeros(0)
        fused = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz.astype(np.float64)))
        comp = np.asarray(ref_pcd.compute_point_cloud_distance(fused))
        row = {"prob": prob, "points": cloud.num_points, "photometric_kept": cloud.totals()["photometric"],
               "pixels_at_sparse_kept": int(len(e)), "depth_err_median": float(np.median(e)) if len(e) else None,
               "share_err_gt_t1": float((e > t1).mean()) if len(e) else None,
               "share_err_gt_t2": float((e > t2).mean()) if len(e) else None,
               "recall_t0": float((comp < t0).mean()), "recall_t1": float((comp < t1).mean()),
               "recall_t2": float((comp < t2).mean()), "seconds": secs}
        rows.append(row)
        print(f"prob {prob:4.2f}: {row['points']:>9,} points, {row['pixels_at_sparse_kept']:>6} sparse pixels kept, "
              f"depth err median {row['depth_err_median']:.3g}, >{t1:g}: {100 * row['share_err_gt_t1']:.1f} %, "
              f">{t2:g}: {100 * row['share_err_gt_t2']:.1f} %; recall@{t0:g}/{t1:g}/{t2:g}: "
              f"{100 * row['recall_t0']:.1f} / {100 * row['recall_t1']:.1f} / {100 * row['recall_t2']:.1f} %"
              f"  ({secs:.1f} s)")
    if a.json:
        write_json(a.json, {"eta": a.eta, "views": a.min_views, "thresholds": a.thresholds, "rows": rows})


if __name__ == "__main__":
    main()
