"""A COLMAP project as network-ready pinhole views: :func:`load_scene` -> :class:`Scene`.

The stages live in their own modules: :mod:`fastmvs_cli.colmap_model` locates and reads the
model and its images, :mod:`fastmvs_cli.undistort` makes distorted cameras pinhole (once, into
the workspace), :mod:`fastmvs_cli.sizing` gives each view its network size, camera and pixels.
Their public names are importable from here too.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from fastmvs_cli.colmap_model import (camera_kind, check_files, image_files, locate_model, pinhole_of,
                                      read_reconstruction, registered)
from fastmvs_cli.config import DEFAULT_WORKSPACE_NAME, SceneConfig
from fastmvs_cli.errors import ProjectError, ViewError
from fastmvs_cli.images import check_image_files, imread
from fastmvs_cli.sizing import (PAD_MODES, Fit, PinholeCamera, check_config, fit_image, input_padding, network_camera,
                                network_fit, pad_array)
from fastmvs_cli.undistort import (UNDISTORTED_DIR, fingerprint, previous_undistortion, undistort, undistort_points,
                                   undistorted_cameras)
from fastmvs_cli.workspace import check_writable

log = logging.getLogger("fastmvs")


# --- data ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraInfo:
    """A camera of the user's model as it is (before undistortion), for reports."""

    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]


@dataclass(frozen=True, eq=False)
class View:
    """A registered image, ready for the network."""

    image_id: int
    name: str  # image name as in the model (may contain '/')
    path: Path  # pinhole image on disk (the undistorted copy if the camera was distorted)
    camera: PinholeCamera  # NETWORK-READY camera (after undistortion, resize and crop or fill to even sides)
    cam_from_world: np.ndarray  # [4, 4] float64 world->camera
    point3D_ids: np.ndarray  # [P] int64 ids of sparse points this image observes
    keypoints_uv: np.ndarray  # [P, 2] float64 the matching observations in NETWORK pixels (+0.5 convention)
    camera_id: int = 0  # camera id in the user's model
    image_camera: PinholeCamera | None = None  # pinhole camera of the image file on disk (before resize)
    scale: tuple[float, float] = (1.0, 1.0)  # (sx, sy) from the file on disk to the resized image
    crop: tuple[int, int] = (0, 0)  # (x0, y0) columns/rows cut on the left/top after resizing (pad modes: (0, 0))

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates [3]."""
        R, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -R.T @ t


@dataclass
class Scene:
    """A COLMAP project read for Fast-MVSNet."""

    project: Path
    workspace: Path  # output workspace (default PROJECT/fastmvs; never inside images/)
    views: list[View]  # registered images, sorted by name
    point_ids: np.ndarray  # [N] int64, ascending
    points_xyz: np.ndarray  # [N, 3] float64 (world, model units)
    undistorted: bool  # True if the views' images come from pycolmap's undistortion in the workspace
    model_path: Path = Path()  # the model folder read (the user's)
    images_dir: Path = Path()  # the user's image folder
    cameras: dict[int, CameraInfo] = field(default_factory=dict)  # the user's cameras, by id
    unregistered: list[str] = field(default_factory=list)  # images without a pose (in the folder, not registered)
    points_rgb: np.ndarray | None = None  # [N, 3] uint8
    points_error: np.ndarray | None = None  # [N] float64 reprojection error (px)
    track_length: np.ndarray | None = None  # [N] int64
    undistort_reused: bool = False  # the undistorted images of an earlier run were reused
    undistort_pending: bool = False  # load_scene(write=False): undistorted cameras computed, images not written yet
    config: SceneConfig = field(default_factory=SceneConfig)
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def view(self, key: str | int) -> View:
        """A view by image id (int, or a string of digits) or image name (or its unique stem)."""
        if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
            for v in self.views:
                if v.image_id == int(key):
                    return v
            raise ViewError(self._unknown(key))
        key = str(key).strip()
        for v in self.views:
            if v.name == key:
                return v
        stems = [v for v in self.views if v.name.rsplit(".", 1)[0] == key or Path(v.name).stem == key]
        if len(stems) == 1:
            return stems[0]
        if key.isdigit():
            for v in self.views:
                if v.image_id == int(key):
                    return v
        if len(stems) > 1:
            raise ViewError(f"view '{key}' is ambiguous ({', '.join(v.name for v in stems[:4])}); give the full image name")
        raise ViewError(self._unknown(key))

    def _unknown(self, key) -> str:
        if key in self.unregistered or str(key) in self.unregistered:
            return f"image '{key}' is not registered in {self.model_path} (it has no pose); pick a registered image"
        ex = self.views[0]
        return (f"no view '{key}' in {self.model_path}: give a registered image's id or name "
                f"(e.g. {ex.image_id} or {ex.name}; `fastmvs info` lists them)")

    def index(self, view: View | str | int) -> int:
        """Position of a view in ``views`` (the index of view_scores)."""
        v = view if isinstance(view, View) else self.view(view)
        return self.views.index(v)

    def load_image(self, view: View) -> np.ndarray:
        """The view's image at network size: [H, W, 3] uint8 BGR, H, W = view.camera.height, width."""
        img = imread(view.path, cv2.IMREAD_COLOR)  # EXIF Orientation ignored, as COLMAP does
        if img is None:
            raise ProjectError(f"{view.path}: cannot read this image (missing, corrupt or not an image); replace it or remove it from the model")
        cam0 = view.image_camera
        if cam0 is not None and (img.shape[1], img.shape[0]) != (cam0.width, cam0.height):
            raise ProjectError(
                f"{view.path}: image is {img.shape[1]}x{img.shape[0]} but its camera in the model is "
                f"{cam0.width}x{cam0.height}; use the images the model was made from")
        return fit_image(img, view, self.config.pad)


def verify_images(scene: Scene) -> None:
    """Check every view's image file before any work: complete (a truncated JPEG or PNG is
    refused), readable, and of its camera's size (as stored: EXIF Orientation ignored, as in
    COLMAP). Reads headers only, no pixels; ImageFileError (a ProjectError) naming the first bad file.
    While the undistortion is pending (``load_scene(write=False)``), the originals are checked instead."""
    if scene.undistort_pending:
        check_image_files((scene.images_dir / v.name, (scene.cameras[v.camera_id].width, scene.cameras[v.camera_id].height))
                          for v in scene.views)
        return
    check_image_files((v.path, v.image_camera.size if v.image_camera is not None else None) for v in scene.views)


# --- the scene -----------------------------------------------------------------------------------


def default_workspace(project: Path) -> Path:
    """The default workspace: PROJECT/fastmvs."""
    return Path(project) / DEFAULT_WORKSPACE_NAME


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def workspace_of(project: Path, images: Path | None = None, workspace: Path | None = None) -> Path:
    """The workspace a run on ``project`` writes (``--output`` or PROJECT/fastmvs), checked without
    writing anything: the project has a model and images, and the workspace is not inside images/."""
    _, images_dir = locate_model(Path(project), images)
    return _workspace_beside(Path(project), images_dir, workspace)


def _workspace_beside(project: Path, images_dir: Path, workspace: Path | None) -> Path:
    """``workspace`` or PROJECT/fastmvs, refused when it is inside the image folder."""
    ws = Path(workspace) if workspace is not None else default_workspace(project)
    if _inside(ws, images_dir):
        raise ProjectError(f"workspace {ws} is inside the image folder {images_dir}; pass another --output DIR")
    return ws


def load_scene(project: Path, images: Path | None = None, workspace: Path | None = None,
               config: SceneConfig = SceneConfig(), write: bool = True) -> Scene:
    """Read a COLMAP project into network-ready views (undistorting into the workspace if needed).

    write=False (``fastmvs info``): nothing is written. Distorted cameras then get the pinhole
    cameras and 2D points pycolmap's undistorter would give them (:func:`undistorted_cameras`), the
    images of an earlier undistortion are reused when they are still valid, and otherwise the views'
    ``path`` names where the undistorted images will be (``Scene.undistort_pending``).
    """
    from fastmvs_cli import model_arrays

    project = Path(project)
    check_config(config)
    model, images_dir = locate_model(project, images)
    workspace = _workspace_beside(project, images_dir, workspace)
    rec = read_reconstruction(model)
    regs = registered(rec)
    if not regs:
        raise ProjectError(f"{model}: the model has no registered images; run COLMAP's mapper first")
    if rec.num_points3D() == 0:
        raise ProjectError(f"{model}: the model has no 3D points; depth ranges and source views need the sparse "
                           "points (run COLMAP's point_triangulator)")
    cameras = {cid: CameraInfo(cid, c.model.name, int(c.width), int(c.height), tuple(float(p) for p in c.params))
               for cid, c in rec.cameras.items()}
    reg_ids = {im.image_id for im in regs}
    unregistered = sorted({im.name for im in rec.images.values() if im.image_id not in reg_ids}
                          | (set(image_files(images_dir)) - {im.name for im in rec.images.values()}))
    names = [im.name for im in regs]
    used_cams = {im.camera_id for im in regs}
    kinds = {cid: camera_kind(rec.cameras[cid]) for cid in used_cams}
    for cid, kind in sorted(kinds.items()):
        if kind == "impossible":
            c = rec.cameras[cid]
            raise ProjectError(f"{model}: camera {cid} is {c.model.name}, which pycolmap cannot undistort to a pinhole "
                               "image; convert those images to a perspective camera first")
    need_undistort = any(k == "undistort" for k in kinds.values())
    # pycolmap's undistorter reads the originals: check them first (a truncated one becomes a grey copy)
    sizes = {im.name: (int(rec.cameras[im.camera_id].width), int(rec.cameras[im.camera_id].height)) for im in regs}
    check_files(images_dir, names, sizes if need_undistort else None)

    view_rec, view_model, view_images, undistorted, reused, pending = rec, model, images_dir, False, False, False
    if need_undistort:
        undistorted = True
        out = workspace / UNDISTORTED_DIR
        if write or previous_undistortion(out, fingerprint(model, images_dir, names), names):
            view_model, view_images, reused = undistort(model, images_dir, workspace, names)
            view_rec = read_reconstruction(view_model)
            if reused:
                log.info("reusing the undistorted images in %s", view_images)
        else:  # the cameras and 2D points the undistorter will give, nothing written
            view_images, pending = out / "images", True

    pids, xyz, rgb, err, tlen = model_arrays.points(view_rec)
    observations = model_arrays.observations(view_rec, view_model)
    pinholes = undistorted_cameras(rec, used_cams) if pending else {}

    views: list[View] = []
    fits: dict[tuple[int, int], Fit] = {}
    seen, behind = 0, []  # views with sparse points, and those whose points are all behind them
    for im in sorted(registered(view_rec), key=lambda im: im.name):
        cam = pinholes.get(im.camera_id) or view_rec.cameras[im.camera_id]
        cam0 = pinhole_of(cam)
        key = (cam0.width, cam0.height)
        if key not in fits:
            fits[key] = network_fit(cam0.width, cam0.height, config)
        fit = fits[key]
        T = np.eye(4)
        T[:3, :4] = im.cam_from_world().matrix()
        if not np.isfinite(T).all():
            raise ProjectError(f"{view_model}: image {im.name} has a non-finite pose; register it again in COLMAP or "
                               "remove it from the model")
        ids, uv = observations[int(im.image_id)]
        ok = np.isin(ids, pids)
        ids, uv = ids[ok], uv[ok]
        z = xyz[np.searchsorted(pids, ids)] @ T[2, :3] + T[2, 3]  # depth of the view's own points
        seen += bool(len(ids))
        if len(ids) and not (z > 0).any():
            behind.append(im.name)
        if pending:
            uv = undistort_points(rec.cameras[im.camera_id], cam, uv)
        uv = uv * np.array(fit.scale) - np.array(fit.crop, dtype=np.float64)
        views.append(View(
            image_id=int(im.image_id), name=im.name, path=view_images / im.name,
            camera=network_camera(cam0, fit), cam_from_world=T, point3D_ids=ids, keypoints_uv=uv,
            camera_id=int(im.camera_id), image_camera=cam0, scale=fit.scale, crop=fit.crop,
        ))
    if behind:  # COLMAP triangulates only in front of the cameras: the poses do not fit the points
        every = "every view's" if len(behind) == seen else f"{len(behind)} view(s)' ({', '.join(behind[:3])})"
        raise ProjectError(f"{view_model}: {every} sparse points are all behind the camera (depth <= 0), so no depth "
                           "range can be found; the poses are not COLMAP's world-to-camera ones (mirrored or inverted?): "
                           "export the model again from COLMAP")
    return Scene(project=project, workspace=workspace, views=views, point_ids=pids, points_xyz=xyz,
                 undistorted=undistorted, model_path=model, images_dir=images_dir, cameras=cameras,
                 unregistered=unregistered, points_rgb=rgb, points_error=err, track_length=tlen,
                 undistort_reused=reused, undistort_pending=pending, config=config)


__all__ = [
    "PinholeCamera", "CameraInfo", "View", "Scene", "Fit", "load_scene", "locate_model", "network_fit",
    "network_camera", "fit_image", "pad_array", "input_padding", "PAD_MODES", "verify_images", "undistort",
    "camera_kind", "default_workspace", "check_writable", "check_config", "workspace_of", "undistorted_cameras",
    "undistort_points",
]
