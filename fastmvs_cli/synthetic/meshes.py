"""Triangle meshes with texture coordinates: planes, boxes, spheres, blobs, cylinders.

Every builder returns a :class:`Mesh` whose texture coordinates are in *tile repeats*: one unit of
``uv`` spans one texture tile (textures repeat seamlessly), and ``texel_scale`` says how many tile
repeats one scene unit spans (so a renderer can pick a mipmap level from a pixel's footprint).
World axes: z is up; the table or ground is the plane z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    """A triangle mesh with per-corner texture coordinates and a material per triangle."""

    vertices: np.ndarray  # [N, 3] float64
    triangles: np.ndarray  # [M, 3] int64 vertex indices (counter-clockwise seen from outside)
    uv: np.ndarray  # [M, 3, 2] float64 texture coordinates of each triangle corner (tile repeats)
    normals: np.ndarray  # [N, 3] float64 unit vertex normals (smooth shading)
    material: np.ndarray  # [M] int64 material index
    repeats_per_unit: np.ndarray  # [M] float64 tile repeats per scene unit (for mipmapping)

    @property
    def num_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def transformed(self, R: np.ndarray, t: np.ndarray, s: float = 1.0) -> "Mesh":
        """x -> s * R @ x + t (texture density is kept per scene unit, so it scales by 1/s)."""
        return Mesh(self.vertices @ (s * R).T + t, self.triangles.copy(), self.uv.copy(),
                    self.normals @ R.T, self.material.copy(), self.repeats_per_unit / s)

    def with_material(self, material: int) -> "Mesh":
        return Mesh(self.vertices, self.triangles, self.uv, self.normals,
                    np.full(self.num_triangles, material, dtype=np.int64), self.repeats_per_unit)


def merge(meshes: list[Mesh]) -> Mesh:
    """One mesh from several (vertex indices offset)."""
    offs = np.cumsum([0] + [m.vertices.shape[0] for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offs)]),
        np.concatenate([m.uv for m in meshes]),
        np.concatenate([m.normals for m in meshes]),
        np.concatenate([m.material for m in meshes]),
        np.concatenate([m.repeats_per_unit for m in meshes]),
    )


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals. vertices [N, 3], triangles [M, 3] -> [N, 3] unit."""
    v0, v1, v2 = (vertices[triangles[:, k]] for k in range(3))
    fn = np.cross(v1 - v0, v2 - v0)  # [M, 3], length = 2 * area
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, triangles[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def grid_surface(points: np.ndarray, uv: np.ndarray, material: int, repeats_per_unit: float,
                 normals: np.ndarray | None = None) -> Mesh:
    """Triangulate a regular grid of vertices. points: [R, C, 3], uv: [R, C, 2] -> Mesh of 2(R-1)(C-1) triangles.

    Triangles are counter-clockwise when rows run along +v and columns along +u of a right-handed
    surface frame (normal = du x dv).
    """
    r, c = points.shape[:2]
    idx = np.arange(r * c).reshape(r, c)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    d, e = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, e], 1), np.stack([a, e, d], 1)])
    verts = points.reshape(-1, 3).astype(np.float64)
    uvf = uv.reshape(-1, 2).astype(np.float64)
    if normals is None:
        normals = vertex_normals(verts, tris)
    else:
        normals = normals.reshape(-1, 3)
    return Mesh(verts, tris.astype(np.int64), uvf[tris], normals, np.full(len(tris), material, np.int64),
                np.full(len(tris), repeats_per_unit, np.float64))


def quad(origin: np.ndarray, du: np.ndarray, dv: np.ndarray, material: int, tile: float,
         uv_offset: tuple[float, float] = (0.0, 0.0)) -> Mesh:
    """Parallelogram origin + s*du + t*dv, s, t in [0, 1]; normal along du x dv; one tile per ``tile`` units."""
    origin, du, dv = (np.asarray(x, np.float64) for x in (origin, du, dv))
    s, t = np.meshgrid([0.0, 1.0], [0.0, 1.0], indexing="xy")  # [2, 2]: rows along dv
    pts = origin + s[..., None] * du + t[..., None] * dv
    uv = np.stack([s * np.linalg.norm(du), t * np.linalg.norm(dv)], -1) / tile + np.asarray(uv_offset)
    n = np.cross(du, dv)
    n = np.broadcast_to(n / np.linalg.norm(n), (2, 2, 3)).copy()
    return grid_surface(pts, uv, material, 1.0 / tile, normals=n)


def box(half: np.ndarray, material: int, tile: float, rng: np.random.Generator | None = None) -> Mesh:
    """Axis-aligned box centred at the origin with half-extents ``half`` [3]; flat-shaded faces, outward normals."""
    hx, hy, hz = (float(x) for x in half)
    off = (lambda: tuple(rng.uniform(0, 1, 2))) if rng is not None else (lambda: (0.0, 0.0))
    faces = [
        quad([-hx, -hy, hz], [2 * hx, 0, 0], [0, 2 * hy, 0], material, tile, off()),  # +z
        quad([-hx, hy, -hz], [2 * hx, 0, 0], [0, -2 * hy, 0], material, tile, off()),  # -z
        quad([hx, -hy, -hz], [0, 2 * hy, 0], [0, 0, 2 * hz], material, tile, off()),  # +x
        quad([-hx, hy, -hz], [0, -2 * hy, 0], [0, 0, 2 * hz], material, tile, off()),  # -x
        quad([hx, hy, -hz], [-2 * hx, 0, 0], [0, 0, 2 * hz], material, tile, off()),  # +y
        quad([-hx, -hy, -hz], [2 * hx, 0, 0], [0, 0, 2 * hz], material, tile, off()),  # -y
    ]
    return merge(faces)


def blob(radius: float, material: int, tile: float, rng: np.random.Generator | None = None,
         bumpiness: float = 0.0, squash: tuple[float, float, float] = (1.0, 1.0, 1.0),
         n_lat: int = 48, n_lon: int = 96, relief: float = 0.0) -> Mesh:
    """Sphere (bumpiness 0) or a smooth random blob centred at the origin; smooth normals.

    The radius is modulated by a few random low-frequency waves: r = radius * (1 + bumpiness * w(dir)).
    Texture coordinates follow longitude/latitude (arc length), with a seam column duplicated.
    """
    theta = np.linspace(0.0, np.pi, n_lat + 1)  # polar angle from +z
    phi = np.linspace(0.0, 2 * np.pi, n_lon + 1)
    th, ph = np.meshgrid(theta, phi, indexing="ij")  # [R, C]
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)  # [R, C, 3]
    r = np.ones(th.shape)
    if bumpiness > 0 and rng is not None:
        w = np.zeros(th.shape)
        for _ in range(6):
            k = rng.normal(size=3)
            k *= rng.uniform(1.0, 3.5) / np.linalg.norm(k)
            w += np.sin(d @ k + rng.uniform(0, 2 * np.pi)) / 6 ** 0.5
        r = 1.0 + bumpiness * w
    if relief > 0 and rng is not None:  # fine relief: many short waves (texture from shading alone)
        w = np.zeros(th.shape)
        for _ in range(24):
            k = rng.normal(size=3)
            k *= rng.uniform(8.0, 30.0) / np.linalg.norm(k)
            w += np.sin(d @ k + rng.uniform(0, 2 * np.pi)) / 24 ** 0.5
        r = r + relief * w
    pts = d * (radius * r)[..., None] * np.asarray(squash)
    pts[:, -1] = pts[:, 0]  # close the seam exactly
    uv = np.stack([ph * radius, (np.pi - th) * radius], -1) / tile  # rows along -theta: outward normals
    m = grid_surface(pts[::-1], uv[::-1], material, 1.0 / tile)
    # the poles collapse a row of triangles to zero area; drop them
    v0, v1, v2 = (m.vertices[m.triangles[:, k]] for k in range(3))
    keep = np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1) > 1e-12 * radius ** 2
    m.triangles, m.uv, m.material, m.repeats_per_unit = (
        m.triangles[keep], m.uv[keep], m.material[keep], m.repeats_per_unit[keep])
    # the seam vertices are duplicated: average their normals so shading has no visible seam
    m.normals = _seam_normals(m.vertices, m.triangles, n_lat + 1, n_lon + 1)
    return m


def _seam_normals(vertices: np.ndarray, triangles: np.ndarray, rows: int, cols: int, poles: bool = True) -> np.ndarray:
    n = vertex_normals(vertices, triangles).reshape(rows, cols, 3)
    s = n[:, 0] + n[:, -1]
    s /= np.maximum(np.linalg.norm(s, axis=1, keepdims=True), 1e-12)
    n[:, 0] = s
    n[:, -1] = s
    for row in ((0, rows - 1) if poles else ()):  # poles: one direction for the whole row
        p = n[row].sum(0)
        n[row] = p / max(np.linalg.norm(p), 1e-12)
    return n.reshape(-1, 3)


def cylinder(radius: float, height: float, material: int, tile: float, n_seg: int = 64) -> Mesh:
    """Upright cylinder, base at z = 0, with caps; smooth side normals, flat caps."""
    caps = [_disc(radius, height, +1.0, material, tile, n_seg), _disc(radius, 0.0, -1.0, material, tile, n_seg)]
    return merge([cylinder_side(radius, height, material, tile, n_seg)] + caps)


def cylinder_side(radius: float, height: float, material: int, tile: float, n_seg: int = 64,
                  inward: bool = False) -> Mesh:
    """The side of an upright cylinder, base at z = 0, no caps; smooth normals pointing out, or in
    (``inward``: the inside of a wall round the scene)."""
    phi = np.linspace(0.0, 2 * np.pi, n_seg + 1)
    z = np.array([height, 0.0] if inward else [0.0, height])  # rows in the order that makes du x dv point in / out
    ph, zz = np.meshgrid(phi, z, indexing="xy")
    d = np.stack([np.cos(ph), np.sin(ph), np.zeros_like(ph)], -1)
    pts = d * radius + np.stack([np.zeros_like(zz), np.zeros_like(zz), zz], -1)
    pts[:, -1] = pts[:, 0]
    uv = np.stack([ph * radius, zz], -1) / tile
    return grid_surface(pts, uv, material, 1.0 / tile, normals=-d if inward else d)


def column(radius: float, height: float, material: int, tile: float, flutes: int = 0, flute_depth: float = 0.0,
           n_seg: int = 192, n_rows: int = 2) -> Mesh:
    """Upright column, base at z = 0, with caps: a cylinder whose radius is cut by ``flutes`` grooves
    of depth ``flute_depth`` (share of the radius); normals from the geometry."""
    phi = np.linspace(0.0, 2 * np.pi, n_seg + 1)
    z = np.linspace(height, 0.0, n_rows)
    ph, zz = np.meshgrid(phi, z, indexing="xy")  # rows from the top down, so du x dv points outward
    r = radius * (1.0 - flute_depth * 0.5 * (1.0 - np.cos(flutes * ph)))  # [R, C]; flutes 0: a plain cylinder
    pts = np.stack([r * np.cos(ph), r * np.sin(ph), zz], -1)
    pts[:, -1] = pts[:, 0]
    uv = np.stack([ph * radius, zz], -1) / tile
    side = grid_surface(pts, uv, material, 1.0 / tile)
    side.normals = _seam_normals(side.vertices, side.triangles, n_rows, n_seg + 1, poles=False)
    caps = [_disc(radius, height, +1.0, material, tile, 64), _disc(radius, 0.0, -1.0, material, tile, 64)]
    return merge([side] + caps)


def _disc(radius: float, z: float, up: float, material: int, tile: float, n_seg: int) -> Mesh:
    phi = np.linspace(0.0, 2 * np.pi, n_seg, endpoint=False)
    ring = np.stack([radius * np.cos(phi), radius * np.sin(phi), np.full(n_seg, z)], 1)
    verts = np.concatenate([[[0.0, 0.0, z]], ring])
    i = np.arange(n_seg)
    tris = np.stack([np.zeros(n_seg, np.int64), 1 + i, 1 + (i + 1) % n_seg], 1)
    if up < 0:
        tris = tris[:, [0, 2, 1]]
    uv = verts[:, :2][tris] / tile
    normals = np.tile([0.0, 0.0, up], (n_seg + 1, 1))
    return Mesh(verts, tris, uv, normals, np.full(n_seg, material, np.int64), np.full(n_seg, 1.0 / tile))


def torus(major: float, minor: float, material: int, tile: float, n_major: int = 96, n_minor: int = 32) -> Mesh:
    """Torus around the z axis centred at the origin; smooth normals, seam columns duplicated."""
    a = np.linspace(0.0, 2 * np.pi, n_major + 1)  # around z
    b = np.linspace(0.0, 2 * np.pi, n_minor + 1)  # around the tube
    bb, aa = np.meshgrid(b, a, indexing="ij")  # rows along the tube angle
    ring = np.stack([np.cos(aa), np.sin(aa), np.zeros_like(aa)], -1)
    normal = ring * np.cos(bb)[..., None] + np.array([0.0, 0.0, 1.0]) * np.sin(bb)[..., None]
    pts = ring * major + normal * minor
    uv = np.stack([aa * major, bb * minor], -1) / tile
    return grid_surface(pts, uv, material, 1.0 / tile, normals=normal)  # du x dv points outwards here


def frustum(r_bottom: float, r_top: float, height: float, material: int, tile: float, n_seg: int = 64) -> Mesh:
    """Upright truncated cone (a cup, vase or lampshade shape), base at z = 0, with caps."""
    phi = np.linspace(0.0, 2 * np.pi, n_seg + 1)
    z = np.array([0.0, height])
    ph, zz = np.meshgrid(phi, z, indexing="xy")  # rows: bottom, top
    r = np.where(zz > 0, r_top, r_bottom)
    d = np.stack([np.cos(ph), np.sin(ph), np.zeros_like(ph)], -1)
    pts = d * r[..., None] + np.stack([np.zeros_like(zz), np.zeros_like(zz), zz], -1)
    pts[:, -1] = pts[:, 0]
    slope = (r_bottom - r_top) / height
    n = d + np.array([0.0, 0.0, slope])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    uv = np.stack([ph * 0.5 * (r_bottom + r_top), zz], -1) / tile
    side = grid_surface(pts, uv, material, 1.0 / tile, normals=n)
    caps = [_disc(r_top, height, +1.0, material, tile, n_seg), _disc(r_bottom, 0.0, -1.0, material, tile, n_seg)]
    return merge([side] + caps)


def rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation matrix [3, 3]."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def surface_area(mesh: Mesh) -> float:
    v0, v1, v2 = (mesh.vertices[mesh.triangles[:, k]] for k in range(3))
    return float(0.5 * np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1).sum())
