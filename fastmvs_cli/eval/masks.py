"""Object masks: finding the mask of an image, reading it, and the visual hull of 3D points.

A mask folder holds one image per view (non-zero = object), in the original image's frame.
Its file is found by the image's stem (``a/b.jpg`` -> ``a__b.png`` or ``b.png``), by COLMAP's
``<name>.png`` convention, or by number (DTU: image ``000010.jpg`` <-> mask ``010.png``).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from fastmvs_cli.depth_io import stem_of
from fastmvs_cli.errors import FastMVSError
from fastmvs_cli.images import imread

MASK_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class MaskError(FastMVSError):
    """An object mask (or the mask point-id list) is missing, unreadable or of the wrong size."""


class MaskIndex:
    """The mask files of a folder, looked up by image name."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise MaskError(f"{self.folder}: mask folder not found; pass an existing folder to --mask-dir")
        files = sorted(p for p in self.folder.rglob("*") if p.suffix.lower() in MASK_SUFFIXES and p.is_file())
        if not files:
            raise MaskError(f"{self.folder}: no mask images (png/jpg) in this folder; check --mask-dir")
        self.by_relname = {p.relative_to(self.folder).as_posix(): p for p in files}
        self.by_stem: dict[str, Path] = {}
        numbers: dict[int, list[Path]] = {}
        for p in files:
            self.by_stem.setdefault(stem_of(p.relative_to(self.folder).as_posix()), p)
            self.by_stem.setdefault(p.stem, p)
            if re.fullmatch(r"\d+", p.stem):
                numbers.setdefault(int(p.stem), []).append(p)
        self.by_number = {n: ps[0] for n, ps in numbers.items() if len(ps) == 1}

    def find(self, image_name: str) -> Path | None:
        """The mask of an image (name as in the COLMAP model), or None."""
        if image_name + ".png" in self.by_relname:  # COLMAP: images/a.jpg <-> masks/a.jpg.png
            return self.by_relname[image_name + ".png"]
        for key in (stem_of(image_name), Path(image_name).stem):
            if key in self.by_stem:
                return self.by_stem[key]
        digits = Path(image_name).stem
        if re.fullmatch(r"\d+", digits):
            return self.by_number.get(int(digits))
        return None


def read_mask(path: Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A mask image -> bool [H, W] (non-zero = object); checks its size (H, W) when given."""
    m = imread(path, cv2.IMREAD_UNCHANGED)  # as stored, like the images (COLMAP ignores EXIF orientation)
    if m is None:
        raise MaskError(f"{path}: mask image could not be read; replace or remove it")
    if m.ndim == 3:
        m = m[..., :3].max(axis=2)
    if shape is not None and m.shape[:2] != tuple(shape):
        raise MaskError(f"{path}: mask is {m.shape[1]}x{m.shape[0]} but its image is {shape[1]}x{shape[0]}; "
                        "masks must be at the original image size")
    return m > 0


def read_point_ids(path: Path) -> np.ndarray:
    """Sparse point ids, one per line ('#' comments allowed) -> [K] int64."""
    try:
        ids = [int(w) for line in Path(path).read_text().splitlines()
               for w in line.split("#", 1)[0].split()]
    except (OSError, ValueError) as exc:
        raise MaskError(f"{path}: not a list of point ids ({exc}); fix or remove the file") from None
    return np.asarray(ids, dtype=np.int64)


def visual_hull(xyz_world: np.ndarray, views: Sequence[tuple[np.ndarray, Callable[[np.ndarray], np.ndarray], np.ndarray]],
                min_share: float = 1.0, chunk: int = 1 << 20) -> np.ndarray:
    """Which points lie inside the masks that see them. xyz_world: [N, 3] -> bool [N].

    views: (cam_from_world [4, 4], img_from_cam (camera points [n, 3] -> pixels [n, 2]),
    mask bool [H, W]) per masked image. A point is inside when at least one view sees it in its
    frame (in front of the camera) and it falls in the mask of at least ``min_share`` of the views
    that see it in frame (1.0: the exact visual hull; a little less tolerates masks drawn slightly
    tighter than the object).
    """
    n = len(xyz_world)
    seen = np.zeros(n, dtype=np.int64)
    hits = np.zeros(n, dtype=np.int64)
    for cam_from_world, img_from_cam, mask in views:
        H, W = mask.shape
        for s in range(0, n, chunk):
            p = xyz_world[s:s + chunk] @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
            front = p[:, 2] > 0
            uv = np.full((len(p), 2), -1.0)
            if front.any():
                uv[front] = img_from_cam(p[front])
            x = np.floor(uv[:, 0]).astype(np.int64)
            y = np.floor(uv[:, 1]).astype(np.int64)
            frame = front & (x >= 0) & (x < W) & (y >= 0) & (y < H)
            hit = np.zeros(len(p), dtype=bool)
            hit[frame] = mask[y[frame], x[frame]]
            seen[s:s + chunk] += frame
            hits[s:s + chunk] += hit
    return (seen > 0) & (hits >= min_share * seen - 1e-9)
