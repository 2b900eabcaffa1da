"""Depth-map scores on plain arrays: resampling ground truth into a depth map's camera, sampling
a depth map at projected points, and error statistics.

A comparison is a :class:`DepthPairs`: estimated and true depths of the samples that have both,
plus how many true samples there were (so completeness = pairs / true samples). Pairs of many
views are pooled with :meth:`DepthPairs.concat` before :func:`summarize`, so medians are over
all pixels (or points), not averages of per-view medians.

Pixel centres are at +0.5 (see fastmvs_cli.geometry): pixel (i, j) of a map is sampled at
(u, v) = (j + 0.5, i + 0.5), and a continuous (u, v) lies between the centres
floor(u - 0.5) + 0.5 and that + 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch

from fastmvs_cli.geometry import pixel_grid, project, transform

#: Projects camera-frame points [N, 3] to image pixels [N, 2] (a pinhole K, or a pycolmap camera).
ImgFromCam = Callable[[np.ndarray], np.ndarray]


def pinhole_img_from_cam(K: np.ndarray) -> ImgFromCam:
    """Projection of a pinhole camera K [3, 3]: xyz_cam [N, 3] -> uv [N, 2]."""
    K = np.asarray(K, dtype=np.float64)

    def img_from_cam(xyz_cam: np.ndarray) -> np.ndarray:
        p = xyz_cam @ K.T
        return p[:, :2] / p[:, 2:3]

    return img_from_cam


def depth_map_pixels_in_image(K_depth: np.ndarray, shape: tuple[int, int], img_from_cam: ImgFromCam) -> np.ndarray:
    """Where each pixel centre of a depth map falls in another image of the same camera pose.

    K_depth: [3, 3] of the depth map, shape (h, w); img_from_cam: the other image's projection
    (its own intrinsics, possibly distorted). Returns uv [h, w, 2] float64 in that image's pixels.
    Both images share the pose, so a pixel's ray (and the depth z along it) is the same in both.
    """
    h, w = shape
    grid = pixel_grid(h, w, dtype=torch.float64).numpy()  # [3, h*w]
    rays = np.linalg.solve(np.asarray(K_depth, dtype=np.float64), grid).T  # [h*w, 3], z = 1
    return np.asarray(img_from_cam(rays), dtype=np.float64).reshape(h, w, 2)


def sample_depth(depth: np.ndarray, uv: np.ndarray, edge_tolerance: float, nearest_fallback: bool) -> np.ndarray:
    """Depth at continuous pixel positions. depth: [H, W] (<= 0 or non-finite = none), uv: [..., 2] -> [...].

    Bilinear in inverse depth (exact for planes, since 1/z is affine in the pixel coordinates)
    where all four neighbouring pixels are valid and their depths agree within
    ``edge_tolerance`` (max / min - 1); elsewhere the nearest pixel's depth if
    ``nearest_fallback`` (for estimates), else 0 (for ground truth: depth edges are ambiguous).
    Positions outside the map give 0.
    """
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    u = uv[..., 0].astype(np.float64) - 0.5
    v = uv[..., 1].astype(np.float64) - 0.5
    finite = np.isfinite(u) & np.isfinite(v)
    u = np.where(finite, u, -10.0)
    v = np.where(finite, v, -10.0)
    x0 = np.floor(u).astype(np.int64)
    y0 = np.floor(v).astype(np.int64)
    ax, ay = u - x0, v - y0

    def at(y: np.ndarray, x: np.ndarray) -> np.ndarray:
        inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
        d = depth[np.clip(y, 0, H - 1), np.clip(x, 0, W - 1)]
        return np.where(inside & np.isfinite(d) & (d > 0), d, 0.0)

    d00, d01 = at(y0, x0), at(y0, x0 + 1)
    d10, d11 = at(y0 + 1, x0), at(y0 + 1, x0 + 1)
    stack = np.stack([d00, d01, d10, d11])
    all_valid = (stack > 0).all(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        spread = stack.max(axis=0) / stack.min(axis=0) - 1.0
        inv = ((1 - ay) * ((1 - ax) / d00 + ax / d01) + ay * ((1 - ax) / d10 + ax / d11))
        bilinear = 1.0 / inv
    smooth = all_valid & (spread <= edge_tolerance)
    out = np.where(smooth, bilinear, 0.0)
    if nearest_fallback:
        nearest = at(np.floor(v + 0.5).astype(np.int64), np.floor(u + 0.5).astype(np.int64))
        out = np.where(smooth, out, nearest)
    return np.where(finite, out, 0.0)


def sample_mask(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest-pixel lookup of a boolean mask [H, W] at positions uv [..., 2] -> bool [...] (outside: False)."""
    H, W = mask.shape
    u, v = uv[..., 0], uv[..., 1]
    ok = np.isfinite(u) & np.isfinite(v)
    x = np.floor(np.where(ok, u, -1.0)).astype(np.int64)
    y = np.floor(np.where(ok, v, -1.0)).astype(np.int64)
    inside = ok & (x >= 0) & (x < W) & (y >= 0) & (y < H)
    return inside & mask[np.clip(y, 0, H - 1), np.clip(x, 0, W - 1)].astype(bool)


@dataclass
class DepthPairs:
    """Estimated vs true depths of the samples (pixels or points) that have both."""

    pred: np.ndarray  # [M] float64 estimated depth
    true: np.ndarray  # [M] float64 true depth
    reference_count: int  # number of true samples (M <= reference_count)

    @staticmethod
    def concat(parts: Sequence["DepthPairs"]) -> "DepthPairs":
        if not parts:
            return DepthPairs(np.zeros(0), np.zeros(0), 0)
        return DepthPairs(np.concatenate([p.pred for p in parts]), np.concatenate([p.true for p in parts]),
                          sum(p.reference_count for p in parts))


def _valid_estimate(pred: np.ndarray, conf: np.ndarray | None, min_confidence: float | None) -> np.ndarray:
    ok = np.isfinite(pred) & (pred > 0)
    if min_confidence is not None and conf is not None:
        ok &= np.isfinite(conf) & (conf >= min_confidence)
    return ok


def dense_pairs(pred: np.ndarray, gt: np.ndarray, conf: np.ndarray | None = None,
                min_confidence: float | None = None, mask: np.ndarray | None = None) -> DepthPairs:
    """Pairs of a depth map and ground truth in the same camera. pred, gt, conf, mask: [h, w].

    The true samples are the pixels with gt > 0 (and inside ``mask`` when given); an estimate is
    valid where pred > 0 and finite (and conf >= min_confidence when both are given).
    """
    if pred.shape != gt.shape:
        raise ValueError(f"depth map {pred.shape} and ground truth {gt.shape} differ in shape")
    ref = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        ref &= mask.astype(bool)
    both = ref & _valid_estimate(pred, conf, min_confidence)
    return DepthPairs(pred[both].astype(np.float64), gt[both].astype(np.float64), int(ref.sum()))


def sparse_pairs(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, xyz_world: np.ndarray,
                 conf: np.ndarray | None = None, min_confidence: float | None = None,
                 edge_tolerance: float = 0.05) -> tuple[DepthPairs, np.ndarray]:
    """Pairs of a depth map and 3D points projected with the depth map's own camera.

    depth, conf: [h, w]; K: [3, 3] at the depth map's resolution; cam_from_world: [4, 4];
    xyz_world: [N, 3]. The true depth of a point is its z in this camera; the estimate is the
    depth map sampled at its projection (:func:`sample_depth` with nearest fallback; the
    confidence is looked up at the nearest pixel). Points behind the camera or outside the map
    are not true samples. Returns (pairs, in_frame [N] bool).
    """
    h, w = depth.shape
    xyz = torch.as_tensor(np.asarray(xyz_world, dtype=np.float64).T[None])  # [1, 3, N]
    xyz_cam = transform(torch.as_tensor(cam_from_world, dtype=torch.float64)[None], xyz)
    uv, z = project(xyz_cam, torch.as_tensor(K, dtype=torch.float64)[None])
    uv = uv[0].T.numpy()  # [N, 2]
    z = z[0, 0].numpy()  # [N]
    in_frame = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    est = sample_depth(depth, uv[in_frame], edge_tolerance, nearest_fallback=True)
    c = None
    if conf is not None:
        c = conf[np.clip(np.floor(uv[in_frame, 1]).astype(np.int64), 0, h - 1),
                 np.clip(np.floor(uv[in_frame, 0]).astype(np.int64), 0, w - 1)]
    ok = _valid_estimate(est, c, min_confidence)
    return DepthPairs(est[ok], z[in_frame][ok].astype(np.float64), int(in_frame.sum())), in_frame


def _share(x: np.ndarray, t: float) -> float:
    return float(np.mean(x <= t)) if x.size else math.nan


def summarize(pairs: DepthPairs, rel_thresholds: Sequence[float], abs_thresholds: Sequence[float]) -> dict:
    """Error statistics of pooled pairs (JSON-ready; NaN where there is nothing to measure).

    Keys: count (pairs), reference_count, completeness (count / reference_count), mean_abs,
    median_abs (scene units), mean_rel, median_rel (|d - d_true| / d_true), within_rel
    {threshold: share of pairs}, within_abs {threshold: share}, beyond_abs (share farther than
    the largest absolute threshold). Shares count ``error <= threshold``.
    """
    abs_err = np.abs(pairs.pred - pairs.true)
    rel_err = abs_err / pairs.true if abs_err.size else abs_err
    nan = math.nan
    out = {
        "count": int(abs_err.size),
        "reference_count": int(pairs.reference_count),
        "completeness": abs_err.size / pairs.reference_count if pairs.reference_count else nan,
        "mean_abs": float(abs_err.mean()) if abs_err.size else nan,
        "median_abs": float(np.median(abs_err)) if abs_err.size else nan,
        "mean_rel": float(rel_err.mean()) if abs_err.size else nan,
        "median_rel": float(np.median(rel_err)) if abs_err.size else nan,
        "within_rel": {float(t): _share(rel_err, t) for t in rel_thresholds},
        "within_abs": {float(t): _share(abs_err, t) for t in abs_thresholds},
    }
    out["beyond_abs"] = (float(np.mean(abs_err > max(abs_thresholds))) if abs_err.size else nan) if abs_thresholds else nan
    return out


def round_nice(x: float) -> float:
    """The nearest (in ratio) number of the 1-2-5 series: 0.000825 -> 0.001, 1.95 -> 2, 9.75 -> 10, 0.0069 -> 0.005."""
    if not np.isfinite(x) or x <= 0:
        return float(x)
    e = math.floor(math.log10(x))
    cands = [m * 10.0 ** k for k in (e - 1, e, e + 1) for m in (1, 2, 5)]
    best = min(cands, key=lambda c: abs(math.log(x / c)))
    return float(f"{best:.12g}")


def auto_thresholds(median_depth: float, fractions: Sequence[float]) -> tuple[float, ...]:
    """Absolute thresholds as fractions of the median true depth, each rounded to the 1-2-5 series."""
    return tuple(round_nice(median_depth * f) for f in fractions)
