"""Tiny exact scenes for the training tests, ray-cast analytically (no renderer needed).

A textured wall at z = 4 with a textured box face at z = 3 in front of it, seen by cameras near the
origin looking along +z. Written in the synthetic engine's layout (images/, sparse/0 via pycolmap,
gt/depth/<stem>.pfm) and in the MVSNet DTU training layout (Cameras/, Rectified/, Depths/).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap

from fastmvs_cli import depth_io
from fastmvs_cli.train.config import TrainConfig

#: Small training settings for the tests (128 x 128 crops, short logs, no timed checkpoints).
SMALL = TrainConfig(width=128, height=128, log_every=2, seed=3, checkpoint_minutes=60.0)


def look_along_z(centre, yaw_deg: float = 0.0) -> np.ndarray:
    """cam_from_world [4, 4] of a camera at ``centre`` looking along +z, turned by yaw about y."""
    a = np.deg2rad(yaw_deg)
    R = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(centre, float)
    return T


def _texture(seed: int, n: int = 256) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, size=(n // 4, n // 4, 3)).astype(np.uint8)
    return cv2.resize(small, (n, n), interpolation=cv2.INTER_CUBIC)


def _bilinear(tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping texture lookup at continuous texel coordinates. -> [N, 3] float32."""
    n = tex.shape[0]
    u0, v0 = np.floor(u - 0.5), np.floor(v - 0.5)
    fu, fv = (u - 0.5 - u0)[:, None], (v - 0.5 - v0)[:, None]
    a, b = u0.astype(int) % n, v0.astype(int) % n
    a1, b1 = (a + 1) % n, (b + 1) % n
    t = tex.astype(np.float32)
    return ((1 - fu) * (1 - fv) * t[b, a] + fu * (1 - fv) * t[b, a1] + (1 - fu) * fv * t[b1, a] + fu * fv * t[b1, a1])


def render(K: np.ndarray, cam_from_world: np.ndarray, h: int, w: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the wall + box. -> (BGR uint8 [h, w, 3], z-depth float32 [h, w])."""
    tex_wall, tex_box = _texture(seed), _texture(seed + 1)
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    C = -R.T @ t
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays_cam = np.linalg.inv(K) @ np.stack([jj.ravel(), ii.ravel(), np.ones(h * w)])
    rays = R.T @ rays_cam  # world directions, [3, N]
    best_t = np.full(h * w, np.inf)
    colour = np.zeros((h * w, 3), np.float32)
    for z0, half, tex, scale in ((4.0, 10.0, tex_wall, 40.0), (3.0, 0.6, tex_box, 120.0)):
        tt = (z0 - C[2]) / rays[2]
        x = C[0] + tt * rays[0]
        y = C[1] + tt * rays[1]
        hit = (tt > 0) & (np.abs(x) < half) & (np.abs(y) < half) & (tt < best_t)
        u = ((x[hit] + half) * scale).astype(np.float32)
        v = ((y[hit] + half) * scale).astype(np.float32)
        colour[hit] = _bilinear(tex, u, v)
        best_t[hit] = tt[hit]
    depth = np.where(np.isfinite(best_t), best_t * rays_cam[2], 0).astype(np.float32)
    return colour.reshape(h, w, 3).astype(np.uint8), depth.reshape(h, w)


def default_poses(n: int = 4) -> list[np.ndarray]:
    return [look_along_z([0.25 * (k - (n - 1) / 2), 0.05 * (k % 2), 0.0], yaw_deg=2.0 * (k - (n - 1) / 2))
            for k in range(n)]


def write_synthetic(root: Path, size=(256, 192), n: int = 4, seed: int = 0) -> Path:
    """A scene folder in the synthetic engine's layout. size = (W, H)."""
    root = Path(root)
    w, h = size
    K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(camera_id=1, model="PINHOLE", width=w, height=h,
                          params=np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]))
    rec.add_camera_with_trivial_rig(cam)
    (root / "images").mkdir(parents=True, exist_ok=True)
    poses = default_poses(n)
    depths = []
    for k, T in enumerate(poses):
        img, depth = render(K, T, h, w, seed)
        cv2.imwrite(str(root / "images" / f"view_{k:02d}.png"), img)
        depth_io.write_pfm(root / "gt" / "depth" / f"view_{k:02d}.pfm", depth)
        depths.append(depth)
    # sparse points: a pixel grid of view 0 on the true surface, observed where visible
    ii, jj = np.mgrid[4:h:12, 4:w:12]
    z = depths[0][ii, jj].ravel()
    uv1 = np.stack([jj.ravel() + 0.5, ii.ravel() + 0.5, np.ones(z.size)])
    R0, t0 = poses[0][:3, :3], poses[0][:3, 3:]
    xyz = (R0.T @ ((np.linalg.inv(K) @ uv1) * z - t0)).T  # [P, 3]
    tracks: dict[int, list] = {}
    for k, T in enumerate(poses):
        pc = xyz @ T[:3, :3].T + T[:3, 3]
        uv = (pc @ K.T)[:, :2] / pc[:, 2:]
        u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        ok[ok] &= np.abs(depths[k][v[ok], u[ok]] - pc[ok, 2]) < 1e-3 * pc[ok, 2]
        idx = np.flatnonzero(ok)
        im = pycolmap.Image(name=f"view_{k:02d}.png", keypoints=uv[idx], camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(T[:3, :4]))
        for j, p in enumerate(idx):
            tracks.setdefault(int(p), []).append(pycolmap.TrackElement(k + 1, j))
    for p, els in tracks.items():
        if len(els) >= 2:
            rec.add_point3D(xyz[p], pycolmap.Track(els), np.array([128, 128, 128], np.uint8))
    (root / "sparse" / "0").mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(root / "sparse" / "0"))
    return root


def write_dtu_layout(root: Path, scans=(1, 65), n: int = 4, size=(256, 192), depth_level: float = 0.25,
                     depth_min: float = 2.0, interval: float = 0.025) -> tuple[Path, np.ndarray, list[np.ndarray]]:
    """An MVSNet DTU training folder: cameras at ``depth_level`` of the image size (MVSNet: 1/4),
    depth maps at that size, images at full size for lights 0..1. -> (root, K at image size, poses)."""
    root = Path(root)
    w, h = size
    K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
    Kd = K.copy()
    Kd[:2] *= depth_level
    poses = default_poses(n)
    (root / "Cameras" / "train").mkdir(parents=True, exist_ok=True)
    lines = [str(n)]
    for k in range(n):
        others = [j for j in range(n) if j != k]
        others.sort(key=lambda j: abs(j - k))
        lines += [str(k), f"{len(others)} " + " ".join(f"{j} {100.0 - abs(j - k):.1f}" for j in others)]
        depth_io.write_cam_txt(root / "Cameras" / "train" / f"{k:08d}_cam.txt",
                               depth_io.DepthCamera(poses[k], Kd, depth_min, interval, 192, depth_min + 191 * interval))
    (root / "Cameras" / "pair.txt").write_text("\n".join(lines) + "\n")
    for s in scans:
        rect = root / "Rectified" / f"scan{s}_train"
        dep = root / "Depths" / f"scan{s}_train"
        rect.mkdir(parents=True, exist_ok=True)
        for k in range(n):
            img, _ = render(K, poses[k], h, w, seed=s)
            for light in range(2):
                cv2.imwrite(str(rect / f"rect_{k + 1:03d}_{light}_r5000.png"), (img * (0.6 + 0.4 * light)).astype(np.uint8))
            dh, dw = int(h * depth_level), int(w * depth_level)
            _, depth = render(Kd, poses[k], dh, dw, seed=s)
            depth_io.write_pfm(dep / f"depth_map_{k:04d}.pfm", depth)
    return root, K, poses
