"""Random scene layouts: geometry, materials and camera paths for each scene kind.

- ``object``: one to three objects (blobs, spheres, boxes, cylinders, optionally small colonnades and
  fine relief) on a table (or floating over the background), seen from rings of views about 10
  degrees apart (or a hemisphere) with a ~30 degree field of view, like DTU.
- ``facade``: a house front with windows, frames, balconies and pilasters over a street, seen while
  walking past it.
- ``room``: the inside of a room with furniture and pictures, seen from a camera that walks a short
  arc while turning.

Lengths are in scene units before ``SyntheticConfig.scale`` (object ~1 unit across, camera ~5 away).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fastmvs_cli.synthetic.config import SyntheticConfig
from fastmvs_cli.errors import FastMVSError
from fastmvs_cli.synthetic import meshes as M
from fastmvs_cli.synthetic.cameras import hemisphere_positions, intrinsics, look_at, ring_positions
from fastmvs_cli.synthetic.textures import Material, list_photos, random_material

KINDS = ("object", "facade", "room")
DEFAULT_FOV = {"object": 30.0, "facade": 55.0, "room": 65.0}


@dataclass
class SceneLayout:
    """What to render: one mesh with its materials, and the cameras."""

    mesh: M.Mesh
    materials: list[Material]
    K: np.ndarray  # [V, 3, 3] float64
    cam_from_world: np.ndarray  # [V, 4, 4] float64


class _Materials:
    """Collects materials as builders ask for them (index = position)."""

    def __init__(self, rng: np.random.Generator, cfg: SyntheticConfig):
        self.rng, self.cfg = rng, cfg
        self.photos = list_photos(cfg.photos)
        self.items: list[Material] = []

    def new(self, kind: str | None = None, richness: float | None = None, glossy: bool | None = None) -> int:
        c = self.cfg
        mat = random_material(self.rng, c.texture_size, c.texture_richness if richness is None else richness,
                              c.untextured_fraction, c.glossy_fraction, c.specular, self.photos, kind,
                              c.photo_fraction)
        ks = float(self.rng.uniform(*c.specular))  # drawn always, so other materials do not depend on `glossy`
        if glossy and mat.specular == 0.0:
            mat.specular = ks
        self.items.append(mat)
        return len(self.items) - 1


def build(kind: str, num_views: int, size: tuple[int, int], seed: np.random.SeedSequence,
          cfg: SyntheticConfig) -> SceneLayout:
    """A random layout of the given kind with ``num_views`` cameras for W x H images (size = (W, H))."""
    if kind not in KINDS:
        raise FastMVSError(f"unknown synthetic scene kind {kind!r}; use one of {', '.join(KINDS)}")
    if num_views < 2:
        raise FastMVSError(f"a synthetic scene needs at least 2 views (got {num_views})")
    geo_rng, mat_rng, cam_rng = (np.random.default_rng(s) for s in seed.spawn(3))
    mats = _Materials(mat_rng, cfg)
    fov = cfg.fov_deg if cfg.fov_deg is not None else DEFAULT_FOV[kind]
    mesh, poses = {"object": _object, "facade": _facade, "room": _room}[kind](geo_rng, cam_rng, mats, num_views, cfg)
    if cfg.roll_deg:
        roll = np.eye(4)
        roll[:3, :3] = M.rotation_z(np.radians(cfg.roll_deg))
        poses = roll @ poses  # about each camera's own z (optical) axis
    if cfg.half_turn_every:
        poses = poses.copy()
        poses[::cfg.half_turn_every] = np.diag([-1.0, -1.0, 1.0, 1.0]) @ poses[::cfg.half_turn_every]
    s = cfg.scale
    if s != 1.0:
        mesh = mesh.transformed(np.eye(3), np.zeros(3), s)
        poses = poses.copy()
        poses[:, :3, 3] *= s
    K = np.stack([intrinsics(size, fov, tuple(cam_rng.uniform(-0.01, 0.01, 2) * np.array(size))) for _ in poses])
    if not cfg.camera_per_image:
        K[:] = K[0]
    return SceneLayout(mesh, mats.items, K, poses)


# -- object on a table ------------------------------------------------------------------------------------

def _object(rng, cam_rng, mats: _Materials, num_views: int, cfg: SyntheticConfig):
    parts = []
    half = rng.uniform(2.5, 4.0)
    table = M.box(np.array([half, half, 0.1]), mats.new(), tile=rng.uniform(0.8, 2.0), rng=rng)
    if cfg.table:  # drawn either way, so the objects of a seed do not depend on the table
        parts.append(table.transformed(np.eye(3), np.array([0.0, 0.0, -0.1])))
    n = cfg.num_objects if cfg.num_objects is not None else int(rng.integers(1, 4))
    tops = []
    for i in range(n):
        if i == 0:
            xy = rng.uniform(-0.1, 0.1, 2)
            size = rng.uniform(0.55, 0.85)
        else:
            a = rng.uniform(0, 2 * np.pi)
            xy = rng.uniform(0.8, 1.3) * np.array([np.cos(a), np.sin(a)])
            size = rng.uniform(0.3, 0.6)
        part = _random_object(rng, mats, size, cfg)
        zmin = part.vertices[:, 2].min()
        part = part.transformed(M.rotation_z(rng.uniform(0, 2 * np.pi)), np.array([xy[0], xy[1], -zmin - 0.02 * size]))
        tops.append(part.vertices[:, 2].max())
        parts.append(part)
    dist = cfg.distance if cfg.distance is not None else 5.0
    if cfg.backdrop > 0:  # drawn after everything else, so the scene in front stays that of the seed
        parts += _backdrop(rng, mats, cfg.backdrop * dist, floor_z=-0.2 if cfg.table else -0.01)
    mesh = M.merge(parts)
    target = np.array([0.0, 0.0, 0.45 * tops[0]])
    pos_fn = hemisphere_positions if cfg.hemisphere else ring_positions
    elev = {} if cfg.elevation_deg is None else {"elevations_deg": tuple(cfg.elevation_deg)}
    centres = pos_fn(num_views, dist, cfg.view_step_deg, cam_rng, **elev) + target
    poses = np.stack([look_at(c, target + cam_rng.normal(scale=0.05, size=3), cam_rng.uniform(-2, 2)) for c in centres])
    return mesh, poses


def _backdrop(rng, mats: _Materials, radius: float, floor_z: float) -> list[M.Mesh]:
    """A textured wall of ``radius`` round the origin (0.3 x radius high) standing on a textured floor
    at ``floor_z`` that reaches it. Textures tile about every 0.15-0.3 radius, so at that distance they
    are as fine in the image as the table's are near."""
    floor, wall = mats.new(), mats.new()
    parts = [M.quad(np.array([-radius, -radius, floor_z]), np.array([2 * radius, 0.0, 0.0]),
                    np.array([0.0, 2 * radius, 0.0]), floor, radius * rng.uniform(0.1, 0.2))]
    side = M.cylinder_side(radius, 0.3 * radius, wall, radius * rng.uniform(0.15, 0.3), 256, inward=True)
    parts.append(side.transformed(np.eye(3), np.array([0.0, 0.0, floor_z])))
    return parts


def _random_object(rng, mats: _Materials, size: float, cfg: SyntheticConfig) -> M.Mesh:
    """An object about ``size`` in radius, centred near the origin (not yet on the table)."""
    kind = rng.choice(["blob", "blob", "sphere", "box", "cylinder", "torus", "frustum"])
    # the options below draw random numbers only when they are on, so older scenes stay the same
    if cfg.colonnade_fraction > 0 and rng.uniform() < cfg.colonnade_fraction:
        kind = "colonnade"
    tile = size * rng.uniform(0.6, 2.0)
    mat = mats.new()
    if kind == "colonnade":
        return _colonnade(rng, mat, size, tile, cfg.relief)
    if kind == "blob":  # random orientation, so the texture's poles are not always on top
        squash = tuple(rng.uniform(0.7, 1.2, 3))
        extra = {"relief": cfg.relief * rng.uniform(0.3, 1.0), "n_lat": 128, "n_lon": 256} if cfg.relief > 0 else {}
        b = M.blob(size, mat, tile, rng, bumpiness=rng.uniform(0.08, 0.25), squash=squash, **extra)
        return b.transformed(M.random_rotation(rng), np.zeros(3))
    if kind == "sphere":
        return M.blob(size * 0.9, mat, tile).transformed(M.random_rotation(rng), np.zeros(3))
    if kind == "box":
        b = M.box(size * rng.uniform(0.4, 0.8, 3), mat, tile, rng)
        return b.transformed(M.rotation_z(rng.uniform(0, np.pi)), np.zeros(3))
    if kind == "torus":  # lying on the table or standing up
        t = M.torus(size * 0.7, size * rng.uniform(0.15, 0.3), mat, tile)
        if rng.uniform() < 0.5:
            c, s_ = np.cos(np.pi / 2), np.sin(np.pi / 2)
            t = t.transformed(np.array([[1.0, 0, 0], [0, c, -s_], [0, s_, c]]), np.zeros(3))
        return t
    if kind == "frustum":
        rb, rt = size * rng.uniform(0.3, 0.7, 2)
        return M.frustum(rb, rt, size * rng.uniform(0.8, 2.0), mat, tile)
    r = size * rng.uniform(0.4, 0.7)
    return M.cylinder(r, size * rng.uniform(1.0, 2.2), mat, tile)


def _colonnade(rng, mat: int, size: float, tile: float, relief: float) -> M.Mesh:
    """A small temple: stepped base, rows of (fluted) columns along both long sides, a two-layer
    roof; about ``size`` in radius, base at z = 0, long axis along x. One material for all."""
    length = 2 * size * rng.uniform(0.9, 1.2)
    width = length * rng.uniform(0.4, 0.65)
    parts, z = [], 0.0

    def slab(scale: float) -> None:  # a box of the footprint times ``scale`` on top of what is built
        nonlocal z
        h = size * rng.uniform(0.04, 0.08)
        parts.append(M.box(np.array([length / 2 * scale, width / 2 * scale, h / 2]), mat, tile).transformed(
            np.eye(3), np.array([0.0, 0.0, z + h / 2])))
        z += h

    for k in range(int(rng.integers(1, 4))):  # steps, each a little smaller
        slab(1.0 - 0.06 * k)
    n_cols = int(rng.integers(5, 11))
    r_col = length / (n_cols * rng.uniform(3.5, 5.0))
    h_col = size * rng.uniform(0.8, 1.4)
    flutes = int(rng.integers(8, 21))
    depth = rng.uniform(0.04, 0.12) if relief > 0 else 0.0
    xs = (np.arange(n_cols) - (n_cols - 1) / 2) * (length * 0.85 / max(n_cols - 1, 1))
    for y in (-width / 2 * 0.78, width / 2 * 0.78):
        for x in xs:
            parts.append(M.column(r_col, h_col, mat, tile, flutes, depth).transformed(np.eye(3), np.array([x, y, z])))
    z += h_col
    cornice = rng.uniform(0.85, 0.97)  # drawn before the two heights, as the scenes were rendered
    slab(1.0)  # architrave
    slab(cornice)
    return M.merge(parts).transformed(np.eye(3), np.array([0.0, 0.0, -z / 2]))


# -- facade seen while walking past --------------------------------------------------------------------------

def _facade(rng, cam_rng, mats: _Materials, num_views: int, cfg: SyntheticConfig):
    parts = []
    width = rng.uniform(18, 26)
    height = rng.uniform(7, 10)
    wall = mats.new()
    parts.append(M.quad([-width / 2, 0.0, 0.0], [width, 0, 0], [0, 0, height], wall, rng.uniform(1.0, 3.0)))
    # normal of that quad is x cross z = -y: it faces the street (y < 0)
    ground = mats.new()
    parts.append(M.quad([-width / 2, -16.0, 0.0], [width, 0, 0], [0, 16.0, 0], ground, rng.uniform(1.0, 3.0)))
    glass = mats.new(kind="flat", glossy=True)
    frame = mats.new(kind="flat" if rng.uniform() < 0.6 else None)
    mats.items[glass].albedo = np.ascontiguousarray(mats.items[glass].albedo * 0.2)
    ncol = int(rng.integers(4, 8))
    nrow = int(rng.integers(2, 4))
    win_w, win_h = rng.uniform(0.9, 1.5), rng.uniform(1.2, 1.8)
    xs = (np.arange(ncol) - (ncol - 1) / 2) * (width / (ncol + 0.5))
    zs = 1.2 + np.arange(nrow) * (height - 1.5) / nrow
    for x in xs:
        for z in zs:
            parts.append(M.quad([x - win_w / 2, -0.02, z], [win_w, 0, 0], [0, 0, win_h], glass, 1.0))
            t = 0.08
            for cx, cz, hx, hz in ((x, z - t, win_w / 2 + t, t), (x, z + win_h + t, win_w / 2 + t, t),
                                   (x - win_w / 2 - t, z + win_h / 2, t, win_h / 2), (x + win_w / 2 + t, z + win_h / 2, t, win_h / 2)):
                d = rng.uniform(0.06, 0.15)
                parts.append(M.box(np.array([hx, d, hz]), frame, 0.5).transformed(np.eye(3), np.array([cx, -d, cz])))
    balcony = mats.new()
    for x in xs[rng.uniform(size=len(xs)) < 0.35]:
        z = zs[-1] - 0.2 if len(zs) > 1 else zs[0] - 0.2
        parts.append(M.box(np.array([win_w, 0.5, 0.1]), balcony, 1.0).transformed(np.eye(3), np.array([x, -0.5, z])))
        parts.append(M.box(np.array([win_w, 0.03, 0.45]), balcony, 1.0).transformed(np.eye(3), np.array([x, -1.0, z + 0.5])))
    pil = mats.new()
    for x in np.linspace(-width / 2, width / 2, int(rng.integers(2, 5))):
        parts.append(M.box(np.array([0.25, 0.2, height / 2]), pil, 1.5).transformed(np.eye(3), np.array([x, -0.2, height / 2])))
    street = mats.new()
    for _ in range(int(rng.integers(2, 6))):
        x, y = rng.uniform(-width / 2 + 1, width / 2 - 1), rng.uniform(-3.5, -0.8)
        if rng.uniform() < 0.5:
            parts.append(M.cylinder(rng.uniform(0.05, 0.3), rng.uniform(0.8, 3.0), street, 0.5).transformed(np.eye(3), np.array([x, y, 0])))
        else:
            h = rng.uniform(0.2, 0.6, 3)
            parts.append(M.box(h, street, 0.8, rng).transformed(M.rotation_z(rng.uniform(0, 1)), np.array([x, y, h[2]])))
    mesh = M.merge(parts)
    dist = cfg.distance if cfg.distance is not None else rng.uniform(6.0, 9.0)
    step = rng.uniform(0.35, 0.6)
    xs_cam = (np.arange(num_views) - (num_views - 1) / 2) * step
    yaw0 = cam_rng.uniform(-20, 20)
    poses = []
    for i, x in enumerate(xs_cam):
        c = np.array([x, -dist, cam_rng.uniform(1.5, 1.8)])
        yaw = np.radians(yaw0 + cam_rng.normal(scale=3.0) - 15 * (i / max(num_views - 1, 1) - 0.5))
        pitch = np.radians(cam_rng.uniform(5, 15))
        fwd = np.array([np.sin(yaw) * np.cos(pitch), np.cos(yaw) * np.cos(pitch), np.sin(pitch)])
        poses.append(look_at(c, c + fwd, cam_rng.uniform(-2, 2)))
    return mesh, np.stack(poses)


# -- inside a room --------------------------------------------------------------------------------------------

def _room(rng, cam_rng, mats: _Materials, num_views: int, cfg: SyntheticConfig):
    W, D, H = rng.uniform(5, 8), rng.uniform(4, 6.5), rng.uniform(2.6, 3.2)
    # walls (one or two materials), floor and ceiling (often plain white): quads facing inwards
    wall_a = mats.new()
    wall_b = mats.new() if rng.uniform() < 0.5 else wall_a
    ceiling = mats.new(kind="flat" if rng.uniform() < 0.7 else None)
    floor = mats.new()
    tile = rng.uniform(0.8, 2.0)
    parts = [
        M.quad([-W / 2, D / 2, 0], [W, 0, 0], [0, 0, H], wall_a, tile),  # y = +D/2, normal -y
        M.quad([W / 2, -D / 2, 0], [-W, 0, 0], [0, 0, H], wall_a, tile),  # y = -D/2, normal +y
        M.quad([W / 2, D / 2, 0], [0, -D, 0], [0, 0, H], wall_b, tile),  # x = +W/2, normal -x
        M.quad([-W / 2, -D / 2, 0], [0, D, 0], [0, 0, H], wall_b, tile),  # x = -W/2, normal +x
        M.quad([-W / 2, -D / 2, 0], [W, 0, 0], [0, D, 0], floor, rng.uniform(0.5, 1.5)),  # normal +z
        M.quad([-W / 2, D / 2, H], [W, 0, 0], [0, -D, 0], ceiling, 2.0),  # normal -z
    ]
    for _ in range(int(rng.integers(3, 7))):  # furniture along the walls
        side = rng.integers(4)
        hx, hy, hz = rng.uniform(0.3, 0.9), rng.uniform(0.25, 0.5), rng.uniform(0.3, 1.0)
        along = rng.uniform(-0.35, 0.35)
        if side < 2:
            c = np.array([along * W, (D / 2 - hy - 0.05) * (1 if side == 0 else -1), hz])
            R = np.eye(3)
        else:
            c = np.array([(W / 2 - hy - 0.05) * (1 if side == 2 else -1), along * D, hz])
            R = M.rotation_z(np.pi / 2)
        parts.append(M.box(np.array([hx, hy, hz]), mats.new(), rng.uniform(0.4, 1.2), rng).transformed(R, c))
        if rng.uniform() < 0.5:  # something on top
            s = rng.uniform(0.12, 0.25)
            o = M.blob(s, mats.new(), s, rng, bumpiness=0.15) if rng.uniform() < 0.5 else M.cylinder(s * 0.6, 2 * s, mats.new(), s)
            zmin = o.vertices[:, 2].min()
            parts.append(o.transformed(np.eye(3), c + np.array([0, 0, hz - zmin])))
    for _ in range(int(rng.integers(2, 5))):  # pictures on the walls
        side = rng.integers(4)
        pw, ph = rng.uniform(0.4, 1.2), rng.uniform(0.3, 0.9)
        z = rng.uniform(1.3, H - 0.5)
        along = rng.uniform(-0.3, 0.3)
        if side < 2:
            c = np.array([along * W, (D / 2 - 0.02) * (1 if side == 0 else -1), z])
            R = np.eye(3)
        else:
            c = np.array([(W / 2 - 0.02) * (1 if side == 2 else -1), along * D, z])
            R = M.rotation_z(np.pi / 2)
        parts.append(M.box(np.array([pw / 2, 0.015, ph / 2]), mats.new(kind=None if rng.uniform() < 0.5 else "strokes"), pw, rng).transformed(R, c))
    mesh = M.merge(parts)
    # the camera walks a short arc around the room centre while turning outwards
    yaw0 = cam_rng.uniform(0, 2 * np.pi)
    step = np.radians(cam_rng.uniform(4.0, 7.0))
    r = min(W, D) * cam_rng.uniform(0.08, 0.18)
    poses = []
    for i in range(num_views):
        a = yaw0 + (i - (num_views - 1) / 2) * step
        c = np.array([r * np.cos(a), r * np.sin(a), cam_rng.uniform(1.35, 1.65)])
        yaw = a + cam_rng.normal(scale=0.03)
        pitch = np.radians(cam_rng.uniform(-12, 5))
        fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
        poses.append(look_at(c, c + fwd, cam_rng.uniform(-2, 2)))
    return mesh, np.stack(poses)
