"""Pictures of results: a point splat of a coloured cloud seen from a camera.

Written by hand because open3d's renderers need a display or EGL; a z-buffered splat in numpy
is enough to look at a cloud and works anywhere.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from fastmvs_cli import depth_io


def read_cloud(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(xyz [N, 3] float64, rgb [N, 3] uint8) of a PLY cloud (open3d)."""
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(path))
    xyz = np.asarray(pcd.points)
    rgb = (np.asarray(pcd.colors) * 255 + 0.5).clip(0, 255).astype(np.uint8) if pcd.has_colors() else \
        np.full_like(xyz, 200, dtype=np.uint8)
    return xyz, rgb


def splat(xyz: np.ndarray, rgb: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int],
          radius: int = 1, background: int = 255) -> np.ndarray:
    """Render points as (2 radius + 1)^2 squares, nearest on top. -> BGR uint8 [H, W, 3].

    xyz: [N, 3] world; rgb: [N, 3] RGB uint8; K: [3, 3]; cam_from_world: [4, 4]; size: (W, H).
    """
    w, h = size
    xc = xyz @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = xc[:, 2]
    keep = z > 1e-9
    xc, z, col = xc[keep], z[keep], rgb[keep]
    uv = (xc @ K.T)[:, :2] / z[:, None]
    j = np.floor(uv[:, 0]).astype(np.int64)  # pixel (row i, col j) covers u in [j, j + 1)
    i = np.floor(uv[:, 1]).astype(np.int64)
    order = np.argsort(-z)  # far first, near last: later writes win
    j, i, z, col = j[order], i[order], z[order], col[order]
    img = np.full((h, w, 3), background, np.uint8)
    zbuf = np.full((h, w), np.inf)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            jj, ii = j + dx, i + dy
            ok = (jj >= 0) & (jj < w) & (ii >= 0) & (ii < h)
            jj, ii, zz, cc = jj[ok], ii[ok], z[ok], col[ok]
            closer = zz <= zbuf[ii, jj]
            jj, ii, zz, cc = jj[closer], ii[closer], zz[closer], cc[closer]
            zbuf[ii, jj] = zz  # duplicates: the last (nearest) write wins
            img[ii, jj] = cc[:, ::-1]
    return img


def render_cloud_png(ply: Path, depth_dir: Path, stem: str, out: Path, scale: float = 2.0, radius: int = 1) -> Path:
    """Splat a PLY as seen by the camera of one depth map (``depth_dir/<stem>_cam.txt``), at
    ``scale`` times the depth map's size."""
    from fastmvs_cli.geometry import scale_intrinsics

    xyz, rgb = read_cloud(ply)
    cam = depth_io.read_cam_txt(Path(depth_dir) / f"{stem}_cam.txt")
    h, w = depth_io.read_pfm(Path(depth_dir) / f"{stem}.pfm").shape
    size = (int(round(w * scale)), int(round(h * scale)))
    img = splat(xyz, rgb, scale_intrinsics(cam.K, size[0] / w, size[1] / h), cam.cam_from_world, size, radius)
    with depth_io.atomic_file(Path(out)) as tmp:
        cv2.imwrite(str(tmp), img)
    return Path(out)
