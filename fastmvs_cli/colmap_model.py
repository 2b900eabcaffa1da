"""Locating and reading a COLMAP model (pycolmap only, binary or text) and its images.

``PROJECT`` is a project folder (``images/`` and ``sparse/0/`` or ``sparse/``) or a model folder
itself, with ``images`` given separately. Only registered images become views; ids may be
non-contiguous, names may contain subfolders, every image may have its own camera.

Cameras: SIMPLE_PINHOLE and PINHOLE are used as they are, and so are perspective models whose
distortion parameters are all exactly zero (their distortion is the identity); pycolmap can
undistort any other perspective model (:mod:`fastmvs_cli.undistort`). Spherical models
(EQUIRECTANGULAR) and fisheye models without distortion parameters (FISHEYE, SIMPLE_FISHEYE,
which pycolmap's undistorter copies unchanged) cannot become pinhole images (:func:`camera_kind`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from fastmvs_cli.errors import ProjectError
from fastmvs_cli.images import check_image_files, image_size
from fastmvs_cli.sizing import PinholeCamera

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
#: Perspective models whose distortion is the identity when their extra parameters are all zero.
ZERO_IS_PINHOLE_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV", "SIMPLE_DIVISION", "DIVISION")
#: Models pycolmap's undistorter treats as undistorted and copies unchanged: no pinhole image possible.
NO_PINHOLE_MODELS = ("SIMPLE_FISHEYE", "FISHEYE", "EQUIRECTANGULAR")
MODEL_FILES = ("cameras", "images", "points3D")


def model_files(folder: Path) -> dict[str, Path | None]:
    """The model's three files in ``folder`` (.bin before .txt), None for a missing one."""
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
        files = model_files(c)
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


def read_reconstruction(model: Path):
    """The pycolmap Reconstruction in ``model``; ProjectError naming the folder when it cannot be read."""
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


def registered(rec) -> list:
    """The registered pycolmap Images of ``rec``."""
    return [rec.images[i] for i in rec.reg_image_ids()]


def check_files(images_dir: Path, names: list[str], sizes: dict[str, tuple[int, int]] | None = None) -> None:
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


__all__ = ["PINHOLE_MODELS", "ZERO_IS_PINHOLE_MODELS", "NO_PINHOLE_MODELS", "MODEL_FILES", "IMAGE_SUFFIXES",
           "model_files", "locate_model", "read_reconstruction", "camera_kind", "pinhole_of", "registered",
           "check_files", "image_files", "readable"]
