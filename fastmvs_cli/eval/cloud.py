"""Point cloud vs ground-truth cloud or mesh: accuracy, completeness, precision/recall/F-score.

accuracy: distance of every estimated point to the ground truth (the mesh surface when there is
one, else the nearest GT point); completeness: distance of every GT point to the nearest
estimated point. precision@t / recall@t are the shares of those distances <= t (scene units);
F = 2 P R / (P + R). Distances come from open3d (KD-tree nearest neighbour; Embree for meshes).

Relative scores (``relative``, given the camera centres): the same shares with each distance
divided by that point's distance to the nearest camera centre, so t = 0.01 asks for 1 % of how far
the point was seen from. Depth errors grow with distance; absolute thresholds set from the median
depth judge a far background (a wall 4x farther than the object) by the object's tolerance.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from fastmvs_cli.errors import FastMVSError


class CloudFileError(FastMVSError):
    """A point cloud or mesh file is missing, unreadable or empty."""


def read_points(path: Path) -> np.ndarray:
    """Vertices of a PLY (or any open3d-readable) point cloud -> xyz [N, 3] float64."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise CloudFileError(f"{path}: point cloud missing; run `fastmvs fuse` first or pass the right file")
    pcd = o3d.io.read_point_cloud(str(path))
    xyz = np.asarray(pcd.points, dtype=np.float64)
    if xyz.size == 0:
        raise CloudFileError(f"{path}: no points could be read; check it is a valid point cloud (PLY)")
    return xyz


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A triangle mesh -> (vertices [V, 3] float64, triangles [F, 3] int64)."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise CloudFileError(f"{path}: mesh missing; pass an existing mesh file")
    mesh = o3d.io.read_triangle_mesh(str(path))
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.triangles, dtype=np.int64)
    if v.size == 0 or f.size == 0:
        raise CloudFileError(f"{path}: no triangles could be read; check it is a valid triangle mesh (PLY)")
    return v, f


def nearest_distances(query: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Distance of each query point [N, 3] to its nearest target point [M, 3] -> [N] float64."""
    import open3d as o3d

    if len(query) == 0:
        return np.zeros(0)
    if len(target) == 0:
        return np.full(len(query), np.inf)
    q = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(query, dtype=np.float64)))
    t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target, dtype=np.float64)))
    return np.asarray(q.compute_point_cloud_distance(t), dtype=np.float64)


def mesh_distances(query: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Distance of each query point [N, 3] to a triangle mesh's surface -> [N] float64.

    Computed in float32 by open3d; the mesh is shifted to its centroid first so the precision is
    relative to the object's size, not to its distance from the origin.
    """
    import open3d as o3d

    if len(query) == 0:
        return np.zeros(0)
    centre = vertices.mean(axis=0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((vertices - centre).astype(np.float32)),
                        o3d.core.Tensor(triangles.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor((np.asarray(query) - centre).astype(np.float32)))
    return d.numpy().astype(np.float64)


def sample_mesh(vertices: np.ndarray, triangles: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """``count`` points uniformly distributed over a mesh's area (seeded) -> [count, 3] float64."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if area.sum() <= 0:
        raise CloudFileError("the ground-truth mesh has zero area; check the mesh file")
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(triangles), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)  # uniform barycentric weights
    return w[:, :1] * a[tri] + w[:, 1:2] * b[tri] + w[:, 2:3] * c[tri]


def shares(accuracy: np.ndarray, completeness: np.ndarray, thresholds: Sequence[float]) -> dict:
    """{precision, recall, fscore}: {t: share} of accuracy [N] and completeness [M] distances <= t."""
    nan = math.nan
    out: dict = {"precision": {}, "recall": {}, "fscore": {}}
    for t in thresholds:
        p = float(np.mean(accuracy <= t)) if accuracy.size else nan
        r = float(np.mean(completeness <= t)) if completeness.size else nan
        out["precision"][float(t)] = p
        out["recall"][float(t)] = r
        out["fscore"][float(t)] = 2 * p * r / (p + r) if (p + r) > 0 else (0.0 if p == p and r == r else nan)
    return out


def cloud_scores(accuracy: np.ndarray, completeness: np.ndarray, thresholds: Sequence[float]) -> dict:
    """Scores from distances (JSON-ready; NaN where empty).

    accuracy: [N] estimated -> GT distances; completeness: [M] GT -> estimated distances.
    Keys: pred_points, gt_points, accuracy_mean/median, completeness_mean/median, overall
    (mean of the two means, as DTU reports), and per threshold t: precision[t], recall[t], fscore[t].
    """
    nan = math.nan

    def mean(x):
        return float(np.mean(x)) if x.size else nan

    def median(x):
        return float(np.median(x)) if x.size else nan

    out = {
        "pred_points": int(accuracy.size), "gt_points": int(completeness.size),
        "accuracy_mean": mean(accuracy), "accuracy_median": median(accuracy),
        "completeness_mean": mean(completeness), "completeness_median": median(completeness),
    }
    out["overall"] = (out["accuracy_mean"] + out["completeness_mean"]) / 2
    out.update(shares(accuracy, completeness, thresholds))
    return out


def evaluate_cloud(pred_xyz: np.ndarray, gt_xyz: np.ndarray, thresholds: Sequence[float],
                   gt_mesh: tuple[np.ndarray, np.ndarray] | None = None, centres: np.ndarray | None = None,
                   rel_thresholds: Sequence[float] = ()) -> dict:
    """Scores of an estimated cloud [N, 3] against GT points [M, 3] (and the GT mesh for accuracy);
    with camera centres [V, 3], also ``relative`` shares at rel_thresholds (fractions of each point's
    distance to the nearest camera)."""
    acc = mesh_distances(pred_xyz, *gt_mesh) if gt_mesh is not None else nearest_distances(pred_xyz, gt_xyz)
    comp = nearest_distances(gt_xyz, pred_xyz)
    out = cloud_scores(acc, comp, thresholds)
    if centres is not None and len(rel_thresholds):
        out["relative"] = shares(acc / camera_distances(pred_xyz, centres),
                                 comp / camera_distances(gt_xyz, centres), rel_thresholds)
    return out


def camera_distances(xyz: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Distance of each point [N, 3] to the nearest camera centre [V, 3] -> [N] (at least 1e-12)."""
    return np.maximum(nearest_distances(xyz, centres), 1e-12)
