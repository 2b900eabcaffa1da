"""Small, exact COLMAP projects for tests, written with pycolmap (no hand-written model files).

Cameras sit on a ring looking at the origin; 3D points are known, their 2D observations are the
exact projections (through each camera's own model, so distorted cameras are exact too).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from fastmvs_cli.synthetic.cameras import look_at as synthetic_look_at

#: Up in the builder's worlds: -y (rings of cameras lie in the plane y = height).
UP = np.array([0.0, -1.0, 0.0])


def look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world [4, 4] of a camera at ``centre`` looking at ``target``, up = -y
    (:func:`fastmvs_cli.synthetic.cameras.look_at`)."""
    return synthetic_look_at(centre, target, up=UP)


def ring_poses(n: int, radius: float = 4.0, height: float = 0.0, arc_deg: float = 360.0) -> list[np.ndarray]:
    """n cameras on a horizontal circle (y is down) around the origin, all looking at it."""
    out = []
    for k in range(n):
        a = np.deg2rad(arc_deg) * k / (n if arc_deg >= 360 else max(n - 1, 1))
        c = np.array([radius * np.sin(a), height, -radius * np.cos(a)])
        out.append(look_at(c, np.zeros(3)))
    return out


@dataclass
class CameraSpec:
    model: str = "PINHOLE"
    width: int = 320
    height: int = 240
    params: list[float] = field(default_factory=lambda: [300.0, 300.0, 160.0, 120.0])


@dataclass
class ImageSpec:
    name: str
    camera: int  # index into the camera list
    cam_from_world: np.ndarray | None  # None: unregistered
    image_id: int | None = None


def texture(h: int, w: int, seed: int) -> np.ndarray:
    """A smooth random colour texture [h, w, 3] uint8."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, size=(max(h // 8, 2), max(w // 8, 2), 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def write_project(
    root: Path,
    cameras: list[CameraSpec],
    images: list[ImageSpec],
    points_xyz: np.ndarray,
    *,
    text: bool = False,
    model_subdir: str = "sparse/0",
    write_images: bool = True,
    min_track: int = 2,
) -> pycolmap.Reconstruction:
    """Write root/images/<name> and root/<model_subdir>/ (binary or text). Returns the model."""
    root = Path(root)
    rec = pycolmap.Reconstruction()
    cams = []
    for ci, spec in enumerate(cameras):
        cam = pycolmap.Camera(
            camera_id=ci + 1, model=spec.model, width=spec.width, height=spec.height,
            params=np.asarray(spec.params, float),
        )
        rec.add_camera_with_trivial_rig(cam)
        cams.append(cam)
    points_xyz = np.asarray(points_xyz, float)
    # observations[image index] = (uv [M, 2], point index [M])
    obs_of: list[tuple[np.ndarray, np.ndarray]] = []
    for spec in images:
        if spec.cam_from_world is None:
            obs_of.append((np.zeros((0, 2)), np.zeros(0, int)))
            continue
        cam = cams[spec.camera]
        T = spec.cam_from_world
        xyz_cam = points_xyz @ T[:3, :3].T + T[:3, 3]
        front = xyz_cam[:, 2] > 1e-6
        uv = np.full((len(points_xyz), 2), -1.0)
        if front.any():
            uv[front] = cam.img_from_cam(xyz_cam[front])
        inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        idx = np.flatnonzero(inside)
        obs_of.append((uv[idx], idx))
    next_id = 1
    for k, spec in enumerate(images):
        iid = spec.image_id if spec.image_id is not None else next_id
        next_id = max(next_id, iid) + 1
        spec.image_id = iid
        uv, _ = obs_of[k]
        im = pycolmap.Image(name=spec.name, keypoints=uv.reshape(-1, 2), camera_id=spec.camera + 1, image_id=iid)
        if spec.cam_from_world is None:
            rec.add_image_with_trivial_frame(im)
        else:
            rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(spec.cam_from_world[:3, :4]))
    # tracks
    per_point: dict[int, list[pycolmap.TrackElement]] = {}
    for k, spec in enumerate(images):
        _, idx = obs_of[k]
        for j, p in enumerate(idx):
            per_point.setdefault(int(p), []).append(pycolmap.TrackElement(spec.image_id, j))
    for p in range(len(points_xyz)):
        els = per_point.get(p, [])
        if len(els) >= min_track:
            rec.add_point3D(points_xyz[p], pycolmap.Track(els), np.array([128, 128, 128], np.uint8))
    model_dir = root / model_subdir
    model_dir.mkdir(parents=True, exist_ok=True)
    if text:
        rec.write_text(str(model_dir))
    else:
        rec.write_binary(str(model_dir))
    if write_images:
        for k, spec in enumerate(images):
            cam = cameras[spec.camera]
            path = root / "images" / spec.name
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), texture(cam.height, cam.width, seed=k))
    return rec


def sphere_points(n: int, radius: float = 1.0, seed: int = 0) -> np.ndarray:
    """n points spread in a ball of the given radius around the origin. -> [n, 3]"""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p * radius * rng.uniform(0.3, 1.0, size=(n, 1))


def keep_observations(model_dir: Path, image_name: str, keep: int) -> pycolmap.Reconstruction:
    """Delete all but the first ``keep`` observations of one image of a written model (a thin
    model there) and write it back. -> the model."""
    rec = pycolmap.Reconstruction(str(model_dir))
    im = next(i for i in rec.images.values() if i.name == image_name)
    for idx in im.get_observation_point2D_idxs()[keep:]:
        rec.delete_observation(im.image_id, int(idx))
    rec.write_binary(str(model_dir))
    return rec


def ring_project(root: Path, n_views: int = 8, n_points: int = 400, camera: CameraSpec | None = None,
                 names: list[str] | None = None, ids: list[int] | None = None, **kw) -> pycolmap.Reconstruction:
    """The standard test project: n_views cameras on a ring of radius 4 around a ball of points."""
    camera = camera or CameraSpec()
    names = names or [f"view_{k:02d}.png" for k in range(n_views)]
    poses = ring_poses(n_views)
    imgs = [ImageSpec(names[k], 0, poses[k], None if ids is None else ids[k]) for k in range(n_views)]
    return write_project(root, [camera], imgs, sphere_points(n_points), **kw)
