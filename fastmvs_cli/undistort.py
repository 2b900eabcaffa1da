"""Distorted cameras made pinhole once, with pycolmap's undistorter, into the workspace.

Any camera model that is not pinhole (:func:`fastmvs_cli.colmap_model.camera_kind` 'undistort') is
undistorted once with ``pycolmap.undistort_images`` into ``<workspace>/undistorted/`` (images + a
PINHOLE model with undistorted 2D points) and reused on later runs while the source model and
images are unchanged (a fingerprint file marks a complete result). Without writing anything
(``load_scene(write=False)``, ``fastmvs info``) :func:`undistorted_cameras` and
:func:`undistort_points` give the cameras and 2D points the undistorter will give.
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
from pathlib import Path
from typing import Iterator

import numpy as np

from fastmvs_cli.colmap_model import PINHOLE_MODELS, model_files, read_reconstruction
from fastmvs_cli.errors import ProjectError
from fastmvs_cli.json_io import write_json
from fastmvs_cli.workspace import check_writable

log = logging.getLogger("fastmvs")

UNDISTORTED_DIR = "undistorted"
UNDISTORT_MARKER = "fastmvs_undistort.json"


@contextlib.contextmanager
def native_output_to(log_path: Path) -> Iterator[None]:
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


def fingerprint(model: Path, images_dir: Path, names: list[str]) -> dict:
    """What an undistortion was made from: the model files' sizes and times, a hash of the images'
    names, sizes and times, and the pycolmap version (saved as the result's marker)."""
    import pycolmap

    files = {}
    for k, p in model_files(model).items():
        st = p.stat()
        files[p.name] = [st.st_size, st.st_mtime_ns]
    h = hashlib.sha1()
    for n in sorted(names):
        st = (images_dir / n).stat()
        h.update(f"{n}:{st.st_size}:{st.st_mtime_ns};".encode())
    return {"model": str(model.resolve()), "model_files": files, "images": str(images_dir.resolve()),
            "images_hash": h.hexdigest(), "num_images": len(names), "pycolmap": pycolmap.__version__}


def previous_undistortion(out: Path, fingerprint: dict, names: list[str]) -> bool:
    """True when ``out`` holds a complete undistortion made from ``fingerprint``'s inputs."""
    marker = out / UNDISTORT_MARKER
    try:
        old = json.loads(marker.read_text())
    except (OSError, ValueError):
        return False
    if old != fingerprint:
        log.info("the undistorted images in %s are from another model or images; undistorting again", out)
        return False
    if not all(model_files(out / "sparse").values()):
        return False
    return all((out / "images" / n).is_file() for n in names)


def undistort(model: Path, images_dir: Path, workspace: Path, names: list[str]) -> tuple[Path, Path, bool]:
    """Undistort the model's registered images into ``workspace/undistorted`` (once).

    Returns (model folder, image folder, reused) of the PINHOLE result. Writes to a temporary
    folder and renames it into place, so a complete result is recognised by its marker file.
    """
    import pycolmap

    out = workspace / UNDISTORTED_DIR
    fp = fingerprint(model, images_dir, names)
    if previous_undistortion(out, fp, names):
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
            with native_output_to(workspace / "logs" / "undistort.log"):
                pycolmap.undistort_images(str(tmp), str(model), str(images_dir))
        except Exception as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ProjectError(f"{model}: pycolmap could not undistort the images ({first}); "
                               f"see {workspace / 'logs' / 'undistort.log'}") from None
        rec = read_reconstruction(tmp / "sparse")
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


__all__ = ["UNDISTORTED_DIR", "UNDISTORT_MARKER", "native_output_to", "fingerprint", "previous_undistortion",
           "undistort", "undistorted_cameras", "undistort_points"]
