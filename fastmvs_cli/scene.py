"""A COLMAP project as network-ready pinhole views.

Reading (pycolmap only, binary or text): ``PROJECT`` is a project folder (``images/`` and
``sparse/0/`` or ``sparse/``) or a model folder itself, with ``images`` given separately. Only
registered images become views; ids may be non-contiguous, names may contain subfolders, every
image may have its own camera.

Cameras: SIMPLE_PINHOLE and PINHOLE are used as they are, and so are perspective models whose
distortion parameters are all exactly zero (their distortion is the identity). Any other model
is undistorted once with ``pycolmap.undistort_images`` into ``<workspace>/undistorted/``
(images + a PINHOLE model with undistorted 2D points) and reused on later runs while the source
model and images are unchanged (a fingerprint file marks a complete result); ``load_scene(write=False)``
(``fastmvs info``) writes nothing and gives such views the cameras and 2D points the undistorter will
give (``pycolmap.undistort_camera``). Spherical models
(EQUIRECTANGULAR) and fisheye models without distortion parameters (FISHEYE, SIMPLE_FISHEYE,
which pycolmap's undistorter copies unchanged) cannot become pinhole images: ProjectError.

Network size (see :class:`~fastmvs_cli.config.SceneConfig`): the image is resized so that its
longest side is ``max_size`` (bilinear, ``cv2.INTER_LINEAR``; never upscaled unless asked), to
``(W1, H1) = (round(W * s), round(H * s))`` with exact per-axis factors ``sx = W1 / W``,
``sy = H1 / H``. Then (``SceneConfig.pad``):

- ``"edge"`` / ``"reflect"`` (default, the whole frame gets depth): the view's network image is
  the resized image, filled up to even sides ``(Wc, Hc) = (W1 + W1 % 2, H1 + H1 % 2)`` by at most
  one replicated/mirrored column on the right and row at the bottom (``crop = (0, 0)``), so that
  the depth map (half the network image) is exactly ``(ceil(W1 / 2), ceil(H1 / 2))`` with K / 2.
  The depth stage pads it further to a multiple of ``multiple`` (:func:`input_padding`, offsets
  multiples of 8, about centred) and crops the network's outputs back (:mod:`fastmvs_cli.depth`).
- ``"crop"`` (the reference's way): centre-cropped to a multiple of ``multiple`` with offsets
  ``((W1 - Wc) // 2, (H1 - Hc) // 2)``; up to ``multiple - 1`` columns and rows get no depth.

K follows exactly (pixel centres at +0.5): ``crop_intrinsics(scale_intrinsics(K, sx, sy), x0, y0)``
(padding at the right and bottom leaves K as it is); 2D observations follow the same map.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from fastmvs_cli.config import DEFAULT_WORKSPACE_NAME, SceneConfig
from fastmvs_cli.errors import ProjectError, ViewError
from fastmvs_cli.geometry import crop_intrinsics, scale_intrinsics
from fastmvs_cli.images import check_image_files, image_size, imread
from fastmvs_cli.json_io import write_json

log = logging.getLogger("fastmvs")

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
#: Perspective models whose distortion is the identity when their extra parameters are all zero.
ZERO_IS_PINHOLE_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV", "SIMPLE_DIVISION", "DIVISION")
#: Models pycolmap's undistorter treats as undistorted and copies unchanged: no pinhole image possible.
NO_PINHOLE_MODELS = ("SIMPLE_FISHEYE", "FISHEYE", "EQUIRECTANGULAR")
MODEL_FILES = ("cameras", "images", "points3D")
UNDISTORTED_DIR = "undistorted"
UNDISTORT_MARKER = "fastmvs_undistort.json"


# --- data ----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """A pinhole camera: image size and K [3, 3] (pixel centres at +0.5)."""

    width: int
    height: int
    K: np.ndarray  # [3, 3] float64

    @property
    def params(self) -> list[float]:
        """[fx, fy, cx, cy] as COLMAP's PINHOLE model writes them."""
        return [float(self.K[0, 0]), float(self.K[1, 1]), float(self.K[0, 2]), float(self.K[1, 2])]

    @property
    def model(self) -> str:
        return "PINHOLE"

    @property
    def size(self) -> tuple[int, int]:
        """(W, H)."""
        return (self.width, self.height)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.height, self.width)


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


# --- network size --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Fit:
    """How an image of size (W, H) becomes the network image: resize to (W1, H1), then crop (or
    fill at the right and bottom) to (Wc, Hc)."""

    resized: tuple[int, int]  # (W1, H1)
    scale: tuple[float, float]  # (sx, sy) = (W1 / W, H1 / H)
    crop: tuple[int, int]  # (x0, y0); (0, 0) in the pad modes
    size: tuple[int, int]  # (Wc, Hc): multiples of config.multiple ('crop'), else (W1, H1) rounded up to even


PAD_MODES = ("edge", "reflect", "crop")


def network_fit(width: int, height: int, config: SceneConfig = SceneConfig()) -> Fit:
    """Network size of a (width x height) image: longest side max_size, then fill to even sides
    (pad modes) or a centre crop to a multiple (``pad='crop'``)."""
    check_config(config)
    s = config.max_size / max(width, height)
    if s > 1.0 and not config.upscale:
        s = 1.0
    if s == 1.0:
        w1, h1 = width, height
    else:
        w1, h1 = max(1, int(np.floor(width * s + 0.5))), max(1, int(np.floor(height * s + 0.5)))
    if config.pad != "crop":
        return Fit((w1, h1), (w1 / width, h1 / height), (0, 0), (w1 + w1 % 2, h1 + h1 % 2))
    m = config.multiple
    wc, hc = (w1 // m) * m, (h1 // m) * m
    if wc == 0 or hc == 0:
        raise ProjectError(
            f"a {width}x{height} image becomes {w1}x{h1} at --max-size {config.max_size}, smaller than "
            f"{m} px on one side; raise --max-size (or pass --upscale, or leave --pad at edge)")
    return Fit((w1, h1), (w1 / width, h1 / height), ((w1 - wc) // 2, (h1 - hc) // 2), (wc, hc))


def network_camera(camera: PinholeCamera, fit: Fit) -> PinholeCamera:
    """The camera after :func:`network_fit`'s resize and crop (exact for +0.5 pixel centres)."""
    K = crop_intrinsics(scale_intrinsics(camera.K, *fit.scale), *fit.crop)
    return PinholeCamera(fit.size[0], fit.size[1], K)


def pad_array(a: np.ndarray, left: int, top: int, right: int, bottom: int, mode: str) -> np.ndarray:
    """Pad the last two axes of ``a`` ([..., H, W]) by replicating ('edge') or mirroring without
    repeating the border ('reflect') its border pixels. -> [..., top + H + bottom, left + W + right]."""
    if not (left or top or right or bottom):
        return a
    width = [(0, 0)] * (a.ndim - 2) + [(top, bottom), (left, right)]
    if mode == "reflect" and min(a.shape[-2:]) < 2:
        mode = "edge"
    return np.ascontiguousarray(np.pad(a, width, mode="reflect" if mode == "reflect" else "edge"))


def input_padding(size: tuple[int, int], multiple: int) -> tuple[int, int, int, int]:
    """(left, top, right, bottom) that pad a network image of size (W, H) to the network input, a
    multiple of ``multiple`` on each side: about half on each side, left and top multiples of 8 so
    that every output stage (1/2, 1/4, 1/8) crops back exactly."""
    out = []
    for n in size:
        extra = -n % multiple
        lead = (extra // 2) // 8 * 8
        out.append((lead, extra - lead))
    (left, right), (top, bottom) = out
    return left, top, right, bottom


def fit_image(img: np.ndarray, view: View, pad: str = "edge") -> np.ndarray:
    """Resize (bilinear) and crop an image of the file's size to the view's network size, filling
    a missing last column/row (odd resized sides in the pad modes) by ``pad``.

    img: [H0, W0, C] -> [H, W, C] contiguous.
    """
    h0, w0 = img.shape[:2]
    sx, sy = view.scale
    w1, h1 = int(round(w0 * sx)), int(round(h0 * sy))
    if (w1, h1) != (w0, h0):
        img = cv2.resize(img, (w1, h1), interpolation=cv2.INTER_LINEAR)
    x0, y0 = view.crop
    w, h = view.camera.width, view.camera.height
    img = img[y0:y0 + h, x0:x0 + w]
    if img.shape[:2] != (h, w):
        img = np.moveaxis(pad_array(np.moveaxis(img, -1, 0), 0, 0, w - img.shape[1], h - img.shape[0], pad), 0, -1)
    return np.ascontiguousarray(img)


# --- locating and reading the model --------------------------------------------------------------


def _model_files(folder: Path) -> dict[str, Path | None]:
    out: dict[str, Path | None] = {}
    for name in MODEL_FILES:
        found = None
        for ext in (".bin", ".txt"):
            if (folder / f"{name}{ext}").is_file():
                found = folder / f"{name}{ext}"
                break
        out[name] = found
    return out


def locate_model(project: Path, images: Path | None = None) -> tuple[Path, Path]:
    """(model folder, image folder) of a project folder or a model folder. ProjectError if none."""
    project = Path(project)
    if not project.exists():
        raise ProjectError(f"{project}: folder not found; give a COLMAP project folder (images/ and sparse/0/) "
                           "or a model folder with --images")
    if not project.is_dir():
        raise ProjectError(f"{project}: not a folder; give a COLMAP project folder (images/ and sparse/0/)")
    candidates = [project, project / "sparse" / "0", project / "sparse"]
    sparse = project / "sparse"
    if sparse.is_dir():
        numbered = sorted((p for p in sparse.iterdir() if p.is_dir() and p.name.isdigit() and p.name != "0"),
                          key=lambda p: int(p.name))
        candidates += numbered
    model = None
    for c in candidates:
        files = _model_files(c)
        present = [k for k, v in files.items() if v is not None]
        if len(present) == len(MODEL_FILES):
            model = c
            break
        if present:
            missing = ", ".join(f"{k}.bin/.txt" for k, v in files.items() if v is None)
            raise ProjectError(f"{c}: incomplete COLMAP model, {missing} missing; export the whole model from COLMAP")
    if model is None:
        raise ProjectError(
            f"{project}: no COLMAP model (cameras, images, points3D as .bin or .txt) in it, in sparse/0/ or in "
            "sparse/; give the project folder or the model folder with --images")
    if images is not None:
        images = Path(images)
        if not images.is_dir():
            raise ProjectError(f"--images {images}: folder not found")
        return model, images
    search = [project / "images"] if model != project else [project.parent / "images", project.parent.parent / "images"]
    for s in search:
        if s.is_dir():
            return model, s
    raise ProjectError(f"{project}: no images/ folder found beside the model {model}; pass --images DIR")


def _read_reconstruction(model: Path):
    import pycolmap

    from fastmvs_cli.model_arrays import check_model

    check_model(model)  # names the file and record pycolmap would not (a truncated cameras.bin reads "fine")
    try:
        rec = pycolmap.Reconstruction()
        rec.read(str(model))
    except Exception as exc:  # pycolmap raises ValueError/RuntimeError with its own check text
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ProjectError(f"{model}: cannot read the COLMAP model: a file is corrupt, truncated or unsupported "
                           f"(pycolmap: {first}); re-export it from COLMAP") from None
    return rec


def camera_kind(camera) -> str:
    """'pinhole' (use as is), 'undistort' (pycolmap can make it pinhole) or 'impossible'."""
    name = camera.model.name
    if name in PINHOLE_MODELS:
        return "pinhole"
    if name in NO_PINHOLE_MODELS or camera.is_spherical() or not camera.is_perspective():
        return "impossible"
    extra = np.asarray(camera.params)[list(camera.extra_params_idxs())]
    if name in ZERO_IS_PINHOLE_MODELS and np.all(extra == 0):
        return "pinhole"
    if camera.is_undistorted():
        # pycolmap's undistorter would copy these images unchanged (e.g. a fisheye with zero coefficients)
        return "impossible"
    return "undistort"


def pinhole_of(camera) -> PinholeCamera:
    """PinholeCamera of a pycolmap camera whose kind is 'pinhole'."""
    K = np.array([[camera.focal_length_x, 0.0, camera.principal_point_x],
                  [0.0, camera.focal_length_y, camera.principal_point_y],
                  [0.0, 0.0, 1.0]], dtype=np.float64)
    return PinholeCamera(int(camera.width), int(camera.height), K)


def _registered(rec) -> list:
    return [rec.images[i] for i in rec.reg_image_ids()]


def _check_files(images_dir: Path, names: list[str], sizes: dict[str, tuple[int, int]] | None = None) -> None:
    """Every registered image present; with ``sizes`` (name -> the model's (W, H)) also complete
    and of that size (:func:`fastmvs_cli.images.check_image_files`)."""
    missing = [n for n in names if not (images_dir / n).is_file()]
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise ProjectError(f"{images_dir}: {len(missing)} registered image(s) missing on disk: {shown}; "
                           "pass the right folder with --images")
    if sizes is not None:
        check_image_files((images_dir / n, sizes.get(n)) for n in names)


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".jp2", ".pgm", ".ppm")


def image_files(folder: Path) -> list[str]:
    """Names (posix, relative to folder, subfolders included) of the image files in a folder."""
    out = []
    for dirpath, _, files in os.walk(folder):
        rel = Path(dirpath).relative_to(folder)
        out += [(rel / f).as_posix() for f in files if f.lower().endswith(IMAGE_SUFFIXES)]
    return out


def readable(path: Path) -> bool:
    """True when the image file is complete and readable (:func:`fastmvs_cli.images.image_size`)."""
    from fastmvs_cli.images import ImageFileError

    try:
        image_size(path)
    except ImageFileError:
        return False
    return True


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


# --- undistortion --------------------------------------------------------------------------------


@contextlib.contextmanager
def _native_output_to(log_path: Path) -> Iterator[None]:
    """Send what native code (pycolmap's glog) writes to stdout/stderr into a log file."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with open(log_path, "ab") as f:
        try:
            os.dup2(f.fileno(), 1)
            os.dup2(f.fileno(), 2)
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


def _fingerprint(model: Path, images_dir: Path, names: list[str]) -> dict:
    import pycolmap

    files = {}
    for k, p in _model_files(model).items():
        st = p.stat()
        files[p.name] = [st.st_size, st.st_mtime_ns]
    h = hashlib.sha1()
    for n in sorted(names):
        st = (images_dir / n).stat()
        h.update(f"{n}:{st.st_size}:{st.st_mtime_ns};".encode())
    return {"model": str(model.resolve()), "model_files": files, "images": str(images_dir.resolve()),
            "images_hash": h.hexdigest(), "num_images": len(names), "pycolmap": pycolmap.__version__}


def _previous_undistortion(out: Path, fingerprint: dict, names: list[str]) -> bool:
    marker = out / UNDISTORT_MARKER
    try:
        old = json.loads(marker.read_text())
    except (OSError, ValueError):
        return False
    if old != fingerprint:
        log.info("the undistorted images in %s are from another model or images; undistorting again", out)
        return False
    if not all(_model_files(out / "sparse").values()):
        return False
    return all((out / "images" / n).is_file() for n in names)


def check_writable(folder: Path) -> None:
    """ProjectError unless ``folder`` can be created/written: its nearest existing ancestor must be
    a folder with write permission bits (honoured even when running as root, so read-only data
    folders stay untouched)."""
    p = Path(folder).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    mode = p.stat().st_mode
    if not p.is_dir() or not (mode & 0o222) or not os.access(p, os.W_OK):
        raise ProjectError(f"{p} is read-only, so the workspace {folder} cannot be written there; pass --output DIR")


def undistort(model: Path, images_dir: Path, workspace: Path, names: list[str]) -> tuple[Path, Path, bool]:
    """Undistort the model's registered images into ``workspace/undistorted`` (once).

    Returns (model folder, image folder, reused) of the PINHOLE result. Writes to a temporary
    folder and renames it into place, so a complete result is recognised by its marker file.
    """
    import pycolmap

    out = workspace / UNDISTORTED_DIR
    fp = _fingerprint(model, images_dir, names)
    if _previous_undistortion(out, fp, names):
        return out / "sparse", out / "images", True
    check_writable(workspace)
    try:
        workspace.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".undistorted-", dir=workspace))
    except OSError as exc:
        raise ProjectError(f"{workspace}: cannot write the workspace ({exc.strerror}); pass a writable --output DIR") from None
    try:
        log.info("undistorting %d images into %s", len(names), out)
        try:
            with _native_output_to(workspace / "logs" / "undistort.log"):
                pycolmap.undistort_images(str(tmp), str(model), str(images_dir))
        except Exception as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ProjectError(f"{model}: pycolmap could not undistort the images ({first}); "
                               f"see {workspace / 'logs' / 'undistort.log'}") from None
        rec = _read_reconstruction(tmp / "sparse")
        for cam in rec.cameras.values():
            if cam.model.name not in PINHOLE_MODELS:
                raise ProjectError(f"{model}: camera {cam.camera_id} ({cam.model.name}) cannot be undistorted to a "
                                   "pinhole camera by pycolmap; undistort the images yourself")
        done = [n for n in names if (tmp / "images" / n).is_file()]
        if len(done) != len(names):
            lost = sorted(set(names) - set(done))
            raise ProjectError(f"{model}: pycolmap did not write undistorted image(s) {', '.join(lost[:5])}; "
                               f"see {workspace / 'logs' / 'undistort.log'}")
        write_json(tmp / UNDISTORT_MARKER, fp)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out / "sparse", out / "images", False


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


def check_config(config: SceneConfig) -> None:
    """Refuse scene options that cannot work, before any work."""
    if config.pad not in PAD_MODES:
        raise ProjectError(f"--pad {config.pad!r}: use one of {', '.join(PAD_MODES)}")
    if config.multiple < 8 or config.multiple % 8:
        raise ProjectError(f"SceneConfig.multiple {config.multiple}: must be a positive multiple of 8")
    if config.max_size < config.multiple:
        raise ProjectError(f"--max-size {config.max_size} is below {config.multiple}; the network needs at least {config.multiple} px")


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


def undistorted_cameras(rec, camera_ids) -> dict[int, object]:
    """The PINHOLE cameras pycolmap's undistorter makes of the given cameras of ``rec``, without
    touching an image (``pycolmap.undistort_camera`` with the options ``undistort_images`` uses)."""
    import pycolmap

    opts = pycolmap.UndistortCameraOptions()
    return {cid: pycolmap.undistort_camera(opts, rec.cameras[cid]) for cid in camera_ids}


def undistort_points(camera, pinhole, uv: np.ndarray) -> np.ndarray:
    """2D points of ``camera`` moved into its undistorted ``pinhole`` camera, as pycolmap's
    undistorter moves a model's 2D points. uv: [P, 2] -> [P, 2] (pixels, +0.5 convention)."""
    if len(uv) == 0:
        return uv.reshape(0, 2)
    xy = np.asarray(camera.cam_from_img(np.ascontiguousarray(uv, dtype=np.float64)), dtype=np.float64)  # [P, 2]
    fx, fy, cx, cy = (float(p) for p in pinhole.params[:4])
    return np.stack([fx * xy[:, 0] + cx, fy * xy[:, 1] + cy], axis=1)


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
    rec = _read_reconstruction(model)
    regs = _registered(rec)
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
    _check_files(images_dir, names, sizes if need_undistort else None)

    view_rec, view_model, view_images, undistorted, reused, pending = rec, model, images_dir, False, False, False
    if need_undistort:
        undistorted = True
        out = workspace / UNDISTORTED_DIR
        if write or _previous_undistortion(out, _fingerprint(model, images_dir, names), names):
            view_model, view_images, reused = undistort(model, images_dir, workspace, names)
            view_rec = _read_reconstruction(view_model)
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
    for im in sorted(_registered(view_rec), key=lambda im: im.name):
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
