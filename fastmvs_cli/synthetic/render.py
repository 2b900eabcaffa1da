"""Ray-cast rendering of a textured mesh with open3d's RaycastingScene: colour and exact z-depth.

Rays go through pixel centres (u, v) = (j + 0.5, i + 0.5) (see ``fastmvs_cli.geometry``) with
direction ``R^T K^-1 [u, v, 1]``, whose camera-frame z is 1, so the ray parameter of a hit is its
z-depth. Shading: Lambertian with ambient light, a directional light per view (optional cast
shadows) and an optional Blinn-Phong highlight; textures are sampled trilinearly from mipmaps at
a level chosen from the pixel's footprint on the surface (anti-aliasing without supersampling).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from fastmvs_cli.synthetic.meshes import Mesh
from fastmvs_cli.synthetic.textures import Material, mipmaps


@dataclass
class Light:
    """A directional light with ambient fill."""

    direction: np.ndarray  # [3] unit vector from the surface towards the light (world)
    strength: float = 1.0
    ambient: float = 0.35


@dataclass
class Render:
    """Result of rendering one view at (H, W)."""

    colour: np.ndarray  # [H, W, 3] float32 linear RGB (before exposure and tone mapping)
    depth: np.ndarray  # [H, W] float32 z-depth, 0 where no surface
    normal: np.ndarray  # [H, W, 3] float32 unit world normals facing the camera (0 where no surface)


def pixel_rays(K: np.ndarray, cam_from_world: np.ndarray, shape: tuple[int, int],
               offsets: tuple[float, float] = (0.5, 0.5)) -> tuple[np.ndarray, np.ndarray]:
    """Rays through pixel positions (j + ox, i + oy). -> (origin [3] float64, dirs [H*W, 3] float32 world).

    The directions have camera-frame z = 1 (before the float32 cast), so t_hit is the z-depth.
    """
    h, w = shape
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    centre = -R.T @ t
    Kinv = np.linalg.inv(K)
    A = R.T @ Kinv  # world direction = A @ [u, v, 1]
    u = np.arange(w, dtype=np.float64) + offsets[0]
    v = np.arange(h, dtype=np.float64) + offsets[1]
    dirs = np.empty((h, w, 3), np.float32)
    dirs[:] = (v[:, None, None] * A[:, 1] + A[:, 2])  # [H, 1, 3] broadcast over columns
    dirs += (u[:, None] * A[:, 0]).astype(np.float32)[None]
    return centre, dirs.reshape(-1, 3)


class Renderer:
    """A mesh and its materials, ready to be ray cast from any camera."""

    def __init__(self, mesh: Mesh, materials: list[Material], background: tuple[float, float, float]):
        self.mesh = mesh
        self.materials = materials
        self.background = np.asarray(background, np.float32)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                 o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
        self.levels = mipmaps(materials)
        self.tex_size = self.levels[0].shape[1]
        # per-triangle corner attributes [M, 3, 5]: texture coordinates (shifted by whole tiles to stay
        # small, so float32 keeps sub-texel precision) and vertex normals
        uv = mesh.uv - np.floor(mesh.uv.min(axis=1, keepdims=True))
        corners = np.concatenate([uv, mesh.normals[mesh.triangles]], axis=2)  # [M, 3, 5]
        self._corners = np.ascontiguousarray(corners.reshape(-1, 15), np.float32)
        self._density = (mesh.repeats_per_unit * self.tex_size).astype(np.float32)  # texels per scene unit
        self.specular = np.array([m.specular for m in materials], np.float32)
        self.shininess = np.array([m.shininess for m in materials], np.float32)

    # -- ray casting ----------------------------------------------------------------------------------------
    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """origins: [3] or [N, 3], dirs: [N, 3] -> (t [N] float32 (inf: miss), prim [N] int64 (-1: miss), bary [N, 2])."""
        rays = np.empty((dirs.shape[0], 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        prim = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), -1)
        return t, prim, ans["primitive_uvs"].numpy()

    def occluded(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Whether rays hit anything at all. origins: [N, 3], dirs: [N, 3] or [3] -> [N] bool."""
        rays = np.empty((origins.shape[0], 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        return np.isfinite(self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy())

    def surface(self, prim: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated (texcoords [N, 2], unit normals [N, 3]) at hits (prim >= 0), float32."""
        w = np.empty((prim.shape[0], 3), np.float32)
        w[:, 1:] = bary
        w[:, 0] = 1.0 - bary[:, 0] - bary[:, 1]
        k = np.take(self._corners, prim, axis=0).reshape(-1, 3, 5)  # u, v, nx, ny, nz at the 3 corners
        c = np.einsum("nk,nkc->nc", w, k)
        n = c[:, 2:]
        n /= np.maximum(np.sqrt(np.einsum("ij,ij->i", n, n)), 1e-12)[:, None]
        return c[:, :2], n

    # -- texture lookup -------------------------------------------------------------------------------------
    def _sample(self, material: int, level: int, tc: np.ndarray) -> np.ndarray:
        """Bilinear, wrapping lookups in one texture at one mip level. tc: [n, 2] in [0, 1) -> [n, 3]."""
        tex = self.levels[level][material]  # [s, s, 3]
        s = tex.shape[0]
        n = tc.shape[0]
        cols = 4096
        rows = -(-n // cols)
        maps = np.zeros((2, rows * cols), np.float32)
        maps[:, :n] = tc.T * s - 0.5  # texel centres at (i + 0.5) / s
        out = cv2.remap(tex, maps[0].reshape(rows, cols), maps[1].reshape(rows, cols), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_WRAP)
        return out.reshape(-1, 3)[:n]

    def albedo(self, prim: np.ndarray, tc: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Trilinear mipmapped albedo. tc: [N, 2], footprint: [N] pixel size on the surface (scene units) -> [N, 3]."""
        nl = len(self.levels)
        mat = self.mesh.material[prim]
        lod = np.clip(np.log2(np.maximum(footprint * self._density[prim], 1e-6)), 0.0, nl - 1.0)
        lo = lod.astype(np.int64)
        frac = (lod - lo).astype(np.float32)[:, None]
        tcf = tc - np.floor(tc)
        key = mat * nl + lo
        order = np.argsort(key, kind="stable")
        keys, starts = np.unique(key[order], return_index=True)
        bounds = np.append(starts, key.shape[0])
        out = np.empty((prim.shape[0], 3), np.float32)
        for k, a, b in zip(keys, bounds[:-1], bounds[1:]):
            m, level = divmod(int(k), nl)
            idx = order[a:b]
            x = tcf[idx]
            col = self._sample(m, level, x)
            if level + 1 < nl:
                col += frac[idx] * (self._sample(m, level + 1, x) - col)
            out[idx] = col
        return out

    # -- one view -------------------------------------------------------------------------------------------
    def render(self, K: np.ndarray, cam_from_world: np.ndarray, shape: tuple[int, int], light: Light,
               shadows: bool = True, supersample: int = 1) -> Render:
        """Render colour, z-depth and normals of one view. K: [3, 3], cam_from_world: [4, 4], shape (H, W)."""
        h, w = shape
        R = cam_from_world[:3, :3]
        centre, dirs = pixel_rays(K, cam_from_world, shape)
        t, prim, bary = self.cast(centre, dirs)
        hit = np.nonzero(prim >= 0)[0]
        depth = np.zeros(h * w, np.float32)
        # z-depth = t * (camera z of the float32 direction), which is 1 up to float32 rounding
        depth[hit] = t[hit] * (dirs[hit] @ R[2].astype(np.float32))
        normal = np.zeros((h * w, 3), np.float32)
        f = 0.5 * (K[0, 0] + K[1, 1])
        if supersample <= 1:
            colour, normal[hit] = self._shade(centre, dirs, t, prim, bary, hit, f, light, shadows)
        else:
            colour = np.zeros((h * w, 3), np.float32)
            s = supersample
            for a in range(s):
                for b in range(s):
                    _, d2 = pixel_rays(K, cam_from_world, shape, ((a + 0.5) / s, (b + 0.5) / s))
                    t2, p2, b2 = self.cast(centre, d2)
                    colour += self._shade(centre, d2, t2, p2, b2, np.nonzero(p2 >= 0)[0], f * s, light, shadows)[0]
            colour /= s * s
            if hit.size:
                _, n = self.surface(prim[hit], bary[hit])
                normal[hit] = n * -np.sign(np.einsum("ij,ij->i", n, dirs[hit]) + 1e-20)[:, None]
        return Render(colour.reshape(h, w, 3), depth.reshape(h, w), normal.reshape(h, w, 3))

    def _shade(self, centre, dirs, t, prim, bary, hit, focal: float, light: Light,
               shadows: bool) -> tuple[np.ndarray, np.ndarray]:
        """Colour of every ray [N, 3] and the camera-facing normals of the hits [len(hit), 3]."""
        out = np.empty((dirs.shape[0], 3), np.float32)
        out[:] = self.background
        if hit.size == 0:
            return out, np.zeros((0, 3), np.float32)
        d = dirs[hit]
        th = t[hit]
        p, b = prim[hit], bary[hit]
        tc, n = self.surface(p, b)
        dlen = np.sqrt(np.einsum("ij,ij->i", d, d))
        cos_v = np.einsum("ij,ij->i", n, d) / dlen
        n *= np.where(cos_v > 0, np.float32(-1), np.float32(1))[:, None]  # face the camera
        cos_v = np.abs(cos_v)
        # pixel footprint on the surface: distance / focal, stretched by the slant (capped)
        dist = th * dlen
        footprint = dist / (focal * np.maximum(cos_v, 0.3))
        alb = self.albedo(p, tc, footprint)
        L = np.asarray(light.direction, np.float32)
        lit = np.clip(n @ L, 0.0, None)
        if shadows:
            # from just off the surface towards the light (float32 is enough: the offset is far above its rounding)
            start = centre.astype(np.float32) + th[:, None] * d
            start += (1e-4 * dist + 1e-6)[:, None] * n
            lit[self.occluded(start, L)] = 0.0
        col = alb * (light.ambient + light.strength * lit)[:, None]
        mat = self.mesh.material[p]
        ks = self.specular[mat]
        if np.any(ks > 0):
            g = np.nonzero((ks > 0) & (lit > 0))[0]
            hv = L - d[g] / dlen[g, None]
            hv /= np.maximum(np.sqrt(np.einsum("ij,ij->i", hv, hv)), 1e-12)[:, None]
            spec = ks[g] * np.clip(np.einsum("ij,ij->i", n[g], hv), 0.0, None) ** self.shininess[mat[g]]
            col[g] += (light.strength * spec)[:, None]
        out[hit] = col
        return out, n
