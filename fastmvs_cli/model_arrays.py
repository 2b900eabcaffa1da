"""A COLMAP model's points and observations as numpy arrays, in one pass.

pycolmap exposes a model as Python objects: reading every 2D observation through them costs about
2 microseconds each (16 million observations of a 400-view ring: 30 s). Here the observations are
read straight from the model's ``images.bin`` (or ``images.txt``) with numpy, one slice per image,
after pycolmap has read and checked the same files; every image's count of 2D points is compared
with pycolmap's, and on any difference (another format version) the slow, object-based path is
used instead. The points come from one pass over ``Reconstruction.points3D.items()``.

images.bin (COLMAP's ``WriteImagesBinary``): uint64 count, then per image uint32 image_id,
4 double qvec, 3 double tvec, uint32 camera_id, the name NUL-terminated, uint64 num_points2D and
num_points2D records of (double x, double y, int64 point3D_id) with -1 for none.
images.txt: per image a header line (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME) and a line of
X Y POINT3D_ID triples; '#' lines are comments.
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path

import numpy as np

log = logging.getLogger("fastmvs")

_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
#: image_id, qvec[4], tvec[3], camera_id before the name.
_IMAGE_HEAD = struct.Struct("<I4d3dI")

#: (point3D ids [P] int64, uv [P, 2] float64) of the 2D points of one image that have a 3D point.
Observations = tuple[np.ndarray, np.ndarray]


def _parse_bin(path: Path) -> dict[int, Observations]:
    data = path.read_bytes()
    (n,) = struct.unpack_from("<Q", data, 0)
    off, out = 8, {}
    for _ in range(n):
        image_id = _IMAGE_HEAD.unpack_from(data, off)[0]
        off += _IMAGE_HEAD.size
        end = data.index(b"\0", off)
        off = end + 1
        (m,) = struct.unpack_from("<Q", data, off)
        off += 8
        rec = np.frombuffer(data, _POINT2D, count=m, offset=off)
        off += m * _POINT2D.itemsize
        out[int(image_id)] = _with_points(rec["id"], np.stack([rec["x"], rec["y"]], axis=1), m)
    return out


def _parse_txt(path: Path) -> dict[int, Observations]:
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    out = {}
    for head, pts in zip(lines[0::2], lines[1::2]):
        image_id = int(head.split(None, 1)[0])
        a = np.array(pts.split(), dtype=np.float64).reshape(-1, 3)
        out[image_id] = _with_points(a[:, 2].astype(np.int64), a[:, :2], len(a))
    return out


def _with_points(ids: np.ndarray, uv: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray, int]:
    keep = ids >= 0  # COLMAP writes -1 (or uint64 max, read as -1) for 2D points without a 3D point
    return ids[keep].astype(np.int64), np.ascontiguousarray(uv[keep], dtype=np.float64), m


def _slow(rec) -> dict[int, Observations]:
    out = {}
    for image_id in rec.reg_image_ids():
        obs = rec.images[image_id].get_observation_points2D()
        ids = np.fromiter((p.point3D_id for p in obs), dtype=np.int64, count=len(obs))
        uv = np.array([p.xy for p in obs], dtype=np.float64).reshape(-1, 2)
        out[int(image_id)] = (ids, uv)
    return out


def observations(rec, model: Path) -> dict[int, Observations]:
    """Observations of every registered image of ``rec`` (read by pycolmap from folder ``model``):
    image id -> (point3D ids [P], uv [P, 2] in the model's pixels, +0.5 convention)."""
    model = Path(model)
    parsed = None
    for name, parse in (("images.bin", _parse_bin), ("images.txt", _parse_txt)):
        if (model / name).is_file():
            try:
                parsed = parse(model / name)
            except (ValueError, struct.error, IndexError) as exc:
                log.info("%s: cannot read the observations with numpy (%s); reading them through pycolmap",
                         model / name, exc)
            break
    if parsed is None:
        return _slow(rec)
    out = {}
    for image_id in rec.reg_image_ids():
        got = parsed.get(int(image_id))
        im = rec.images[image_id]
        if got is None or got[2] != im.num_points2D() or len(got[0]) != int(im.num_points3D):
            log.info("%s: the observations read with numpy differ from pycolmap's; reading them through pycolmap", model)
            return _slow(rec)
        out[int(image_id)] = got[:2]
    return out


def points(rec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ids [N] int64 ascending, xyz [N, 3] float64, rgb [N, 3] uint8, error [N] float64,
    track length [N] int64) of the model's 3D points, in one pass."""
    n = rec.num_points3D()
    ids = np.empty(n, np.int64)
    xyz = np.empty((n, 3), np.float64)
    rgb = np.empty((n, 3), np.uint8)
    err = np.empty(n, np.float64)
    tlen = np.empty(n, np.int64)
    for k, (i, p) in enumerate(rec.points3D.items()):
        ids[k], xyz[k], rgb[k], err[k], tlen[k] = i, p.xyz, p.color, p.error, p.track.length()
    order = np.argsort(ids, kind="stable")
    return ids[order], xyz[order], rgb[order], err[order], tlen[order]


__all__ = ["observations", "points", "Observations"]
