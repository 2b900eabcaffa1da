"""Files of a depth map: PFM maps (OpenCV) and MVSNet camera text files.

Layout in a workspace ``DIR/depth/``: ``<stem>.pfm`` (refined depth, float32), ``<stem>.conf.pfm``
(confidence at the same resolution), ``<stem>_cam.txt`` (the camera of that depth map), and
``<stem>.png`` (preview). ``<stem>`` is the image name with its extension dropped and any
subfolder separators replaced by ``__`` (so ``a/b.jpg`` -> ``a__b``).
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from fastmvs_cli.errors import DepthFileError, FastMVSError


def stem_of(image_name: str) -> str:
    """File stem for an image name (may contain subfolders)."""
    base = image_name.rsplit(".", 1)[0] if "." in Path(image_name).name else image_name
    return base.replace("/", "__").replace("\\", "__")


def atomic_path(final: Path) -> Path:
    """A temporary sibling of ``final`` (same folder and suffix) to write to before :func:`commit`."""
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=final.suffix + "", dir=final.parent)
    os.close(fd)
    # keep the real suffix last (OpenCV picks the format from it)
    return Path(tmp)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def commit(tmp: Path, final: Path) -> None:
    """Rename a finished temporary file into place (atomic on one file system), with the
    permissions a plain ``open(..., "w")`` would have given it (mkstemp makes files 0600)."""
    os.chmod(tmp, 0o666 & ~_umask())
    os.replace(tmp, final)


@contextmanager
def atomic_file(final: Path):
    """Write ``final`` atomically: yields a temporary sibling path; on success it is renamed into
    place (:func:`commit`), on any error it is removed and ``final`` is left as it was."""
    final = Path(final)
    try:
        tmp = atomic_path(final)
    except OSError as exc:
        raise _write_error(exc, final) from None
    try:
        yield tmp
        commit(tmp, final)
    except OSError as exc:  # disk full, read-only, permissions: one line naming the file
        raise _write_error(exc, final) from None
    except FastMVSError as exc:  # a writer that reports failure without errno (OpenCV, open3d)
        if _disk_full(final):
            raise _write_error(OSError(errno.ENOSPC, "No space left on device"), final) from exc
        raise
    finally:
        tmp.unlink(missing_ok=True)


def _write_error(exc: OSError, path: Path):
    from fastmvs_cli.workspace import os_error

    return os_error(exc, path)


def _disk_full(path: Path, below: int = 1 << 20) -> bool:
    """True when the file system of ``path``'s folder has less than ``below`` bytes free."""
    try:
        return shutil.disk_usage(Path(path).parent).free < below
    except OSError:
        return False


def check_written(ok: bool, path: Path, what: str) -> None:
    """OpenCV's imwrite returns False instead of raising: name the file (inside atomic_file a full
    disk then becomes "disk full")."""
    if not ok:
        raise DepthFileError(f"{path}: could not write the {what}; check the folder is writable")


def write_pfm(path: Path, array: np.ndarray) -> None:
    """Write a float32 [H, W] map as PFM (OpenCV's writer: little-endian, bottom-up as the format says), atomically."""
    with atomic_file(path) as tmp:
        check_written(cv2.imwrite(str(tmp), np.ascontiguousarray(array, dtype=np.float32)), Path(path), "PFM file")


def _check_pfm_size(path: Path) -> None:
    """DepthFileError unless the file is a PFM header (``Pf``/``PF``, ``W H``, scale, whitespace
    separated) followed by at least W * H * channels float32 values, so that a truncated map never
    reaches OpenCV (which would log its own error line on stderr)."""
    fix = "delete it and rerun `fastmvs depth` for this view (or rerun `fastmvs reconstruct`, which redoes it)"
    try:
        with open(path, "rb") as f:
            head = f.read(256)
        size = path.stat().st_size
    except OSError as exc:
        raise DepthFileError(f"{path}: cannot read the depth file ({exc.strerror}); {fix}") from None
    m = re.match(rb"(P[fF])\s+(\d+)\s+(\d+)\s+(\S+)\s", head)
    try:
        float(m.group(4))
    except (AttributeError, ValueError):
        raise DepthFileError(f"{path}: not a PFM file (damaged header); {fix}") from None
    w, h, channels = int(m.group(2)), int(m.group(3)), 1 if m.group(1) == b"Pf" else 3
    need = m.end() + 4 * w * h * channels
    if size < need:
        raise DepthFileError(f"{path}: truncated PFM file ({size} bytes, a {w}x{h} map needs {need}); {fix}")


def read_pfm(path: Path) -> np.ndarray:
    """Read a single-channel PFM map -> float32 [H, W]; clear error when missing or corrupt."""
    path = Path(path)
    if not path.is_file():
        raise DepthFileError(f"{path}: depth file missing; run `fastmvs depth` for this view first")
    _check_pfm_size(path)
    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if arr is None or arr.ndim != 2 or arr.dtype != np.float32:
        raise DepthFileError(f"{path}: not a valid single-channel PFM file; delete it and rerun `fastmvs depth` "
                             "for this view (or rerun `fastmvs reconstruct`, which redoes it)")
    return arr


@dataclass(frozen=True)
class DepthCamera:
    """Camera of a depth map (MVSNet ``_cam.txt``)."""

    cam_from_world: np.ndarray  # [4, 4] float64, world-to-camera
    K: np.ndarray  # [3, 3] float64 at the depth map's resolution
    depth_min: float
    depth_interval: float
    num_depth: int
    depth_max: float


def write_cam_txt(path: Path, cam: DepthCamera) -> None:
    """MVSNet camera file: extrinsic 4x4, intrinsic 3x3, then ``depth_min interval num_depth depth_max``."""
    lines = ["extrinsic"]
    lines += [" ".join(f"{x:.10g}" for x in row) for row in cam.cam_from_world]
    lines += ["", "intrinsic"]
    lines += [" ".join(f"{x:.10g}" for x in row) for row in cam.K]
    lines += ["", f"{cam.depth_min:.10g} {cam.depth_interval:.10g} {cam.num_depth:d} {cam.depth_max:.10g}", ""]
    with atomic_file(path) as tmp:
        tmp.write_text("\n".join(lines))


def read_cam_txt(path: Path) -> DepthCamera:
    """Read an MVSNet camera file written by :func:`write_cam_txt` (or the MVSNet tools)."""
    path = Path(path)
    if not path.is_file():
        raise DepthFileError(f"{path}: camera file missing; run `fastmvs depth` for this view first")
    try:
        words = path.read_text().split()
        e = words.index("extrinsic")
        i = words.index("intrinsic")
        ext = np.array(words[e + 1:e + 17], dtype=np.float64).reshape(4, 4)
        K = np.array(words[i + 1:i + 10], dtype=np.float64).reshape(3, 3)
        rest = words[i + 10:]
        dmin, dint = float(rest[0]), float(rest[1])
        num = int(float(rest[2])) if len(rest) > 2 else 0
        dmax = float(rest[3]) if len(rest) > 3 else dmin + dint * max(num - 1, 0)
    except (ValueError, IndexError) as exc:
        raise DepthFileError(f"{path}: corrupt camera file ({exc}); delete it and rerun `fastmvs depth` for this view "
                             "(or rerun `fastmvs reconstruct`, which redoes it)") from None
    return DepthCamera(ext, K, dmin, dint, num, dmax)
