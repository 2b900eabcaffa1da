"""Sparse points with exact tracks, and the binary COLMAP model of a synthetic scene (via pycolmap).

Points are sampled at pixel centres of each view's visible surface (so in the view they come from,
their keypoint is a pixel centre and their z equals the GT depth there), then observed in every
view that sees them: inside the image, not occluded (a ray from that camera to the point reaches
it first) and not at a grazing angle. Keypoints are the exact projections (+0.5 convention).
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from fastmvs_cli.synthetic.cameras import centre_of
from fastmvs_cli.synthetic.render import Render, Renderer, pixel_rays


#: A point is seen from a camera when the first hit along the ray to it is within this share of its distance.
VISIBILITY_EPS = 1e-4


@dataclass
class SparsePoints:
    """Sparse 3D points and their observations (index-based; ids are assigned when writing)."""

    xyz: np.ndarray  # [N, 3] float64 world
    rgb: np.ndarray  # [N, 3] uint8
    obs_point: np.ndarray  # [O] int64 index into xyz
    obs_view: np.ndarray  # [O] int64 index into the views
    obs_uv: np.ndarray  # [O, 2] float64 keypoints (pixels, +0.5 convention)


def sample_points(renderer: Renderer, renders: list[Render], photos_bgr: list[np.ndarray], K: np.ndarray,
                  cam_from_world: np.ndarray, per_view: int, min_track: int, max_angle_deg: float,
                  keypoint_noise: float, rng: np.random.Generator) -> SparsePoints:
    """Sample ``per_view`` surface points per view and track them over all views. K: [V, 3, 3], poses [V, 4, 4]."""
    h, w = renders[0].depth.shape
    cos_max = np.cos(np.radians(max_angle_deg))
    xyz, rgb, normals, origin = [], [], [], []
    for v, r in enumerate(renders):
        ok = (r.depth.ravel() > 0)
        idx = np.nonzero(ok)[0]
        if idx.size == 0:
            continue
        idx = rng.choice(idx, size=min(per_view, idx.size), replace=False)
        centre, dirs = pixel_rays(K[v], cam_from_world[v], (h, w))
        d = dirs[idx].astype(np.float64)
        z = r.depth.ravel()[idx].astype(np.float64)
        zdir = d @ cam_from_world[v, 2, :3]
        xyz.append(centre + d * (z / zdir)[:, None])
        normals.append(r.normal.reshape(-1, 3)[idx].astype(np.float64))
        rgb.append(photos_bgr[v].reshape(-1, 3)[idx, ::-1])
        origin.append(np.full(idx.size, v))
    if not xyz:
        return SparsePoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), *(np.zeros(0, np.int64),) * 2, np.zeros((0, 2)))
    xyz, normals, rgb, origin = (np.concatenate(a) for a in (xyz, normals, rgb, origin))
    n = xyz.shape[0]
    obs_p, obs_v, obs_uv = [], [], []
    for v in range(len(renders)):
        R, t = cam_from_world[v, :3, :3], cam_from_world[v, :3, 3]
        cam = xyz @ R.T + t
        zc = cam[:, 2]
        uvw = cam @ K[v].T
        uv = uvw[:, :2] / np.where(zc > 0, zc, 1.0)[:, None]
        inside = (zc > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        c = centre_of(cam_from_world[v])
        ray = xyz - c
        cos_a = np.abs(np.sum(ray * normals, 1)) / np.linalg.norm(ray, axis=1)
        cand = np.nonzero(inside & (cos_a >= cos_max))[0]
        if cand.size:
            t_hit, _, _ = renderer.cast(c, ray[cand].astype(np.float32))
            # the first hit along the ray from this camera is the point itself (t = 1) unless occluded
            vis = cand[t_hit > 1.0 - VISIBILITY_EPS]
        else:
            vis = cand
        vis = np.union1d(vis, np.nonzero((origin == v) & inside)[0])  # the view a point comes from sees it
        obs_p.append(vis)
        obs_v.append(np.full(vis.size, v))
        obs_uv.append(uv[vis])
    obs_p, obs_v, obs_uv = (np.concatenate(a) for a in (obs_p, obs_v, obs_uv))
    track_len = np.bincount(obs_p, minlength=n)
    keep = track_len >= min_track
    new_index = np.cumsum(keep) - 1
    sel = keep[obs_p]
    obs_p, obs_v, obs_uv = new_index[obs_p[sel]], obs_v[sel], obs_uv[sel]
    if keypoint_noise > 0:
        obs_uv = obs_uv + rng.normal(scale=keypoint_noise, size=obs_uv.shape)
    return SparsePoints(xyz[keep], rgb[keep].astype(np.uint8), obs_p, obs_v, obs_uv)


def write_model(folder: Path, names: list[str], image_ids: list[int], K: np.ndarray, cam_from_world: np.ndarray,
                size: tuple[int, int], points: SparsePoints, camera_per_image: bool) -> pycolmap.Reconstruction:
    """Write a binary COLMAP model (PINHOLE cameras) into ``folder`` (replaced atomically). K: [V, 3, 3]."""
    w, h = size
    rec = pycolmap.Reconstruction()
    cam_ids = []
    for v in range(len(names)):
        if camera_per_image or v == 0:
            cid = len(cam_ids) + 1 if camera_per_image else 1
            k = K[v]
            rec.add_camera_with_trivial_rig(pycolmap.Camera(
                model="PINHOLE", width=w, height=h, params=[k[0, 0], k[1, 1], k[0, 2], k[1, 2]], camera_id=cid))
        cam_ids.append(cid)
    order = np.argsort(points.obs_view, kind="stable")
    ov, op, ouv = points.obs_view[order], points.obs_point[order], points.obs_uv[order]
    starts = np.searchsorted(ov, np.arange(len(names) + 1))
    point2d_idx = np.empty_like(op)
    for v, (name, iid) in enumerate(zip(names, image_ids)):
        a, b = starts[v], starts[v + 1]
        point2d_idx[a:b] = np.arange(b - a)
        image = pycolmap.Image(name=name, keypoints=np.ascontiguousarray(ouv[a:b], np.float64),
                               camera_id=cam_ids[v], image_id=int(iid))
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_world[v, :3, :3]), cam_from_world[v, :3, 3])
        rec.add_image_with_trivial_frame(image, pose)
    # tracks: for each point, its (image_id, point2D_idx) pairs
    by_point = np.argsort(op, kind="stable")
    p_sorted = op[by_point]
    bounds = np.searchsorted(p_sorted, np.arange(points.xyz.shape[0] + 1))
    img_of = np.asarray(image_ids, np.int64)[ov]
    for p in range(points.xyz.shape[0]):
        sel = by_point[bounds[p]:bounds[p + 1]]
        track = pycolmap.Track([pycolmap.TrackElement(int(i), int(j)) for i, j in zip(img_of[sel], point2d_idx[sel])])
        rec.add_point3D(points.xyz[p], track, points.rgb[p])
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        rec.write_binary(str(tmp))
        if folder.exists():
            shutil.rmtree(folder)
        tmp.rename(folder)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return rec
