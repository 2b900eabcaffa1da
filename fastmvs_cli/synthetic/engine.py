"""Render a synthetic scene into a real COLMAP project with exact ground truth.

Layout written by :func:`make_scene` into ``out_dir``::

    images/<name>            000000.png, 000001.png, ... (.jpg with ``jpeg_quality``), name order = path order
    sparse/0/*.bin           binary COLMAP model: PINHOLE camera(s), images with 2D keypoints, points3D with tracks
    gt/depth/<stem>.pfm      z-depth at full resolution, float32, 0 where no surface (stem = depth_io.stem_of(name))
    gt/mesh.ply              the scene mesh (vertex colours = mean albedo of each material)
    gt/points.ply            dense GT cloud: unprojected GT depth maps (every 2nd pixel), voxel-downsampled, coloured
    gt/scene.json            kind, seed, options, and per view: name, image_id, K, cam_from_world, light, exposure

Exactness: rays go through pixel centres (+0.5), depth is z along the optical axis (float32), and
every keypoint is the exact projection of its 3D point (unless ``keypoint_noise_px``). An
observation exists only where a ray from that camera reaches the point unoccluded (ray cast, not a
depth-map comparison), inside the image and within ``max_view_angle_deg`` of the surface normal.
Photos may be blurred, noisy, JPEG-compressed or supersampled; the ground truth never is.
Defaults: PINHOLE, one shared camera, ids 1..V in name order (``shuffle_ids`` / ``camera_per_image``
give dtu_scan65-like models), a principal point up to 1 % off the image centre, world z up.
gt/points.ply holds every surface point seen by at least one view (voxel size = two median pixel
footprints), so surfaces seen by a single view are in it too.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from fastmvs_cli.config import from_dict
from fastmvs_cli.depth_io import atomic_file, read_pfm, stem_of, write_pfm
from fastmvs_cli.errors import FastMVSError
from fastmvs_cli.images import imread
from fastmvs_cli.json_io import write_json
from fastmvs_cli.synthetic.colmap_writer import SparsePoints, sample_points, write_model
from fastmvs_cli.synthetic.config import SyntheticConfig
from fastmvs_cli.synthetic.render import Light, Renderer
from fastmvs_cli.synthetic.scenes import KINDS, SceneLayout, build
from fastmvs_cli.synthetic.sensor import Exposure, draw_exposure, encode, to_photo

log = logging.getLogger("fastmvs")

SCENE_JSON = "gt/scene.json"


@dataclass
class SyntheticScene:
    """A rendered synthetic COLMAP project and its ground truth (views in name order)."""

    path: Path
    kind: str
    seed: int
    size: tuple[int, int]  # (W, H)
    names: list[str]  # image names, sorted (= render order)
    image_ids: list[int]  # COLMAP image id of each name
    K: np.ndarray  # [V, 3, 3] float64
    cam_from_world: np.ndarray  # [V, 4, 4] float64 world -> camera
    point_ids: np.ndarray  # [N] int64 COLMAP point3D ids
    points_xyz: np.ndarray  # [N, 3] float64 sparse points (world)
    config: SyntheticConfig
    timings: dict[str, float]  # seconds per stage of the rendering (empty when loaded from disk)

    @property
    def images_dir(self) -> Path:
        return self.path / "images"

    @property
    def sparse_dir(self) -> Path:
        return self.path / "sparse" / "0"

    @property
    def mesh_path(self) -> Path:
        return self.path / "gt" / "mesh.ply"

    @property
    def points_path(self) -> Path:
        return self.path / "gt" / "points.ply"

    @property
    def num_views(self) -> int:
        return len(self.names)

    def index(self, key: str | int) -> int:
        """Position of a view given its name or COLMAP image id."""
        if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
            if int(key) in self.image_ids:
                return self.image_ids.index(int(key))
        elif key in self.names:
            return self.names.index(key)
        raise FastMVSError(f"{self.path}: no synthetic view {key!r}; names are {self.names[0]} .. {self.names[-1]}")

    def depth_path(self, key: str | int) -> Path:
        return self.path / "gt" / "depth" / f"{stem_of(self.names[self.index(key)])}.pfm"

    def depth(self, key: str | int) -> np.ndarray:
        """GT z-depth [H, W] float32 of a view (name or image id), 0 where no surface."""
        return read_pfm(self.depth_path(key))

    def image(self, key: str | int) -> np.ndarray:
        """The rendered photo [H, W, 3] uint8 BGR."""
        return imread(self.images_dir / self.names[self.index(key)], cv2.IMREAD_COLOR)


def make_config(config: SyntheticConfig | None = None, **options) -> SyntheticConfig:
    """``config`` (default SyntheticConfig()) with ``options`` applied (None too: it means "the kind's
    default" for some options); unknown names are a ConfigError (a FastMVSError)."""
    base = config if config is not None else SyntheticConfig()
    return from_dict(SyntheticConfig, {**asdict(base), **options}, "synthetic scene options")


def auto_texture_size(width: int) -> int:
    """Texture tile side for images ``width`` pixels wide: the power of two nearest 0.8 * width, in 64 .. 1024.

    A tile spans roughly 100-300 pixels of the image, so this keeps about one to four texels per pixel.
    """
    return int(np.clip(2 ** np.round(np.log2(0.8 * width)), 64, 1024))


def _draw_light(rng: np.random.Generator, cam_from_world: np.ndarray, cfg: SyntheticConfig) -> Light:
    """A directional light above and behind the camera, moved by a random angle up to light_jitter_deg."""
    fwd = cam_from_world[2, :3]
    base = -fwd + np.array([0.0, 0.0, 1.0])
    base /= np.linalg.norm(base)
    axis, u, strength = rng.normal(size=3), rng.uniform(), rng.uniform(*cfg.light_strength)  # always drawn
    if cfg.light_jitter_deg > 0:
        axis -= axis.dot(base) * base
        axis /= np.linalg.norm(axis)
        a = np.radians(u * cfg.light_jitter_deg)
        base = base * np.cos(a) + np.cross(axis, base) * np.sin(a)
    if base[2] < 0.15:  # keep the light above the horizon
        base[2] = 0.15
        base /= np.linalg.norm(base)
    return Light(base, float(strength), cfg.ambient)


def _image_ids(num_views: int, shuffle: bool, rng: np.random.Generator) -> list[int]:
    if not shuffle:
        return list(range(1, num_views + 1))
    ids = rng.choice(np.arange(1, 4 * num_views + 1), size=num_views, replace=False)
    return [int(i) for i in ids]


def make_scene(out_dir: str | Path, kind: str = "object", num_views: int = 10, size: tuple[int, int] = (640, 512),
               seed: int = 0, config: SyntheticConfig | None = None, **options) -> SyntheticScene:
    """Render a random scene of ``kind`` ("object", "facade", "room") into a COLMAP project in ``out_dir``.

    size = (W, H). ``options`` are SyntheticConfig fields (they override ``config``). Deterministic
    for a given (kind, num_views, size, seed, options). Existing files in out_dir are overwritten.
    """
    cfg = make_config(config, **options)
    w, h = (int(x) for x in size)
    if w < 8 or h < 8:
        raise FastMVSError(f"synthetic image size {size} is too small; give (W, H) of at least 8 x 8")
    if kind not in KINDS:
        raise FastMVSError(f"unknown synthetic scene kind {kind!r}; use one of {', '.join(KINDS)}")
    if cfg.texture_size is None:
        cfg = replace(cfg, texture_size=auto_texture_size(w))
    elif cfg.texture_size < 8 or cfg.texture_size & (cfg.texture_size - 1):
        raise FastMVSError(f"texture_size {cfg.texture_size} must be a power of two (e.g. 512)")
    out = Path(out_dir)
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    layout_seed, view_seed, point_seed, id_seed = np.random.SeedSequence(int(seed)).spawn(4)
    layout: SceneLayout = build(kind, num_views, (w, h), layout_seed, cfg)
    renderer = Renderer(layout.mesh, layout.materials, cfg.background)
    times["layout"] = time.perf_counter() - t0

    ext = ".jpg" if cfg.jpeg_quality is not None else ".png"
    names = [f"{i:06d}{ext}" for i in range(num_views)]
    image_ids = _image_ids(num_views, cfg.shuffle_ids, np.random.default_rng(id_seed))
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "gt" / "depth").mkdir(parents=True, exist_ok=True)
    renders, photos, lights, exposures = [], [], [], []
    t_render = t_write = 0.0
    for v, view_rng in enumerate(np.random.default_rng(s) for s in view_seed.spawn(num_views)):
        t1 = time.perf_counter()
        light = _draw_light(view_rng, layout.cam_from_world[v], cfg)
        exposure: Exposure = draw_exposure(view_rng, cfg)
        r = renderer.render(layout.K[v], layout.cam_from_world[v], (h, w), light, cfg.shadows, cfg.supersample)
        photo = to_photo(r.colour, exposure, view_rng)
        t2 = time.perf_counter()
        data, _ = encode(photo, exposure)
        img_path = out / "images" / names[v]
        with atomic_file(img_path) as tmp:
            tmp.write_bytes(data)
        write_pfm(out / "gt" / "depth" / f"{stem_of(names[v])}.pfm", r.depth)
        if exposure.jpeg_quality is not None:  # the sparse colours come from what is on disk
            photo = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        t_render += t2 - t1
        t_write += time.perf_counter() - t2
        renders.append(r)
        photos.append(photo)
        lights.append(light)
        exposures.append(exposure)
    times["render"], times["write_images"] = t_render, t_write

    t1 = time.perf_counter()
    pts: SparsePoints = sample_points(renderer, renders, photos, layout.K, layout.cam_from_world, cfg.points_per_view,
                                      cfg.min_track, cfg.max_view_angle_deg, cfg.keypoint_noise_px,
                                      np.random.default_rng(point_seed))
    times["sparse"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    write_model(out / "sparse" / "0", names, image_ids, layout.K, layout.cam_from_world, (w, h), pts,
                cfg.camera_per_image)
    times["write_model"] = time.perf_counter() - t1

    t1 = time.perf_counter()
    _write_mesh(out / "gt" / "mesh.ply", layout)
    if cfg.dense_points:
        _write_dense_points(out / "gt" / "points.ply", renders, photos, layout)
    times["write_gt"] = time.perf_counter() - t1
    point_ids = np.arange(1, pts.xyz.shape[0] + 1, dtype=np.int64)
    scene = SyntheticScene(out, kind, int(seed), (w, h), names, image_ids, layout.K, layout.cam_from_world,
                           point_ids, pts.xyz, cfg, times)
    _write_json(scene, lights, exposures, layout)
    _usual_modes([out / "images" / n for n in names], out / "gt", out / "sparse" / "0")
    times["total"] = time.perf_counter() - t0
    log.info("synthetic %s scene: %d views %dx%d, %d points, %.2fs", kind, num_views, w, h, len(point_ids), times["total"])
    return scene


def _write_mesh(path: Path, layout: SceneLayout) -> None:
    m = layout.mesh
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertices), o3d.utility.Vector3iVector(m.triangles.astype(np.int32)))
    mean = np.array([mat.albedo.reshape(-1, 3).mean(0) for mat in layout.materials])
    col = np.zeros((m.vertices.shape[0], 3))
    col[m.triangles.ravel()] = np.repeat(mean[m.material], 3, axis=0)
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(col, 0, 1) ** (1 / 2.2))
    mesh.vertex_normals = o3d.utility.Vector3dVector(m.normals)
    with atomic_file(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):
            raise FastMVSError(f"{path}: could not write the GT mesh; check the folder is writable")


def _write_dense_points(path: Path, renders, photos, layout: SceneLayout, stride: int = 2) -> None:
    xyz, rgb, foot = [], [], []
    for r, photo, K, T in zip(renders, photos, layout.K, layout.cam_from_world):
        d = r.depth[::stride, ::stride]
        i, j = np.nonzero(d > 0)
        z = d[i, j].astype(np.float64)
        u, v = j * stride + 0.5, i * stride + 0.5
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
        xyz.append((cam - T[:3, 3]) @ T[:3, :3])  # R^T (x - t)
        rgb.append(photo[::stride, ::stride][i, j, ::-1] / 255.0)
        if z.size:
            foot.append(np.median(z) / K[0, 0])
    xyz, rgb = np.concatenate(xyz), np.concatenate(rgb)
    if foot:
        xyz, rgb = voxel_average(xyz, rgb, float(np.median(foot)) * stride)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.colors = o3d.utility.Vector3dVector(rgb)
    with atomic_file(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
            raise FastMVSError(f"{path}: could not write the GT point cloud; check the folder is writable")


def _usual_modes(files: list[Path], *trees: Path) -> None:
    """Give written files and folders the modes the umask allows (temporary files start as 0600 / 0700)."""
    umask = os.umask(0)
    os.umask(umask)
    paths = list(files) + [p for t in trees for p in [t, *t.rglob("*")]]
    for p in paths:
        try:
            os.chmod(p, (0o777 if p.is_dir() else 0o666) & ~umask)
        except OSError:
            pass


def voxel_average(xyz: np.ndarray, rgb: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel: the mean position and colour of its points. xyz, rgb: [N, 3] -> [M, 3] each."""
    q = np.floor((xyz - xyz.min(0)) / voxel).astype(np.int64)
    dims = q.max(0) + 1
    key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    _, inv, count = np.unique(key, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    out = [np.stack([np.bincount(inv, a[:, k]) for k in range(3)], 1) / count[:, None] for a in (xyz, rgb)]
    return out[0], out[1]


def _write_json(scene: SyntheticScene, lights, exposures, layout: SceneLayout) -> None:
    doc = {
        "kind": scene.kind,
        "seed": scene.seed,
        "size": list(scene.size),
        "options": asdict(scene.config),
        "materials": [{"kind": m.kind, "specular": m.specular} for m in layout.materials],
        "num_points3D": int(scene.point_ids.size),
        "views": [
            {"name": n, "image_id": i, "K": K.tolist(), "cam_from_world": T.tolist(),
             "light": {"direction": lt.direction.tolist(), "strength": lt.strength, "ambient": lt.ambient},
             "exposure": ex.to_dict()}
            for n, i, K, T, lt, ex in zip(scene.names, scene.image_ids, scene.K, scene.cam_from_world, lights, exposures)
        ],
    }
    path = scene.path / SCENE_JSON
    write_json(path, doc)


def load_scene(path: str | Path) -> SyntheticScene:
    """Open a scene written by :func:`make_scene` (reads gt/scene.json and the sparse points of the model)."""
    import pycolmap

    path = Path(path)
    meta = path / SCENE_JSON
    if not meta.is_file():
        raise FastMVSError(f"{path}: not a synthetic scene (no {SCENE_JSON}); render it with make_scene first")
    doc = json.loads(meta.read_text())
    cfg = make_config(None, **doc["options"])
    rec = pycolmap.Reconstruction(str(path / "sparse" / "0"))
    ids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
    xyz = np.array([rec.points3D[int(i)].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
    views = doc["views"]
    return SyntheticScene(path, doc["kind"], int(doc["seed"]), tuple(doc["size"]), [v["name"] for v in views],
                          [int(v["image_id"]) for v in views], np.array([v["K"] for v in views]),
                          np.array([v["cam_from_world"] for v in views]), ids, xyz, cfg, {})
