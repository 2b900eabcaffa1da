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

from fastmvs_cli.errors import ProjectError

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




# --- checking the model files before pycolmap reads them -------------------------------------------
#
# pycolmap reads a truncated cameras.bin without complaint (a camera with garbage parameters, then a
# singular K far downstream), names no file for a truncated images.bin ("unordered_map::at") and
# accepts NaN poses. check_model walks cameras / images / points3D (.bin or .txt) record by record
# and raises ModelFileError naming the file, the record (byte offset or line) and the fix.


class ModelFileError(ProjectError):
    """A COLMAP model file is truncated, corrupt or holds a non-finite pose."""


def _fix_model(path: Path, what: str) -> ModelFileError:
    return ModelFileError(f"{path}: {what}; export the model again from COLMAP (or copy the file again)")


def _num_params(model_id: int) -> int | None:
    import pycolmap

    try:
        cam = pycolmap.Camera.create_from_model_id(0, pycolmap.CameraModelId(model_id), 1.0, 1, 1)
    except (ValueError, TypeError, RuntimeError):
        return None
    return len(cam.params) if int(cam.model.value) == model_id else None


def _num_params_named(name: str) -> int | None:
    import pycolmap

    model = pycolmap.CameraModelId.__members__.get(name)
    return None if model is None or int(model.value) < 0 else _num_params(int(model.value))


class _Reader:
    """Bounds-checked little-endian reads over a file's bytes."""

    def __init__(self, path: Path):
        self.path, self.data, self.off = path, path.read_bytes(), 0

    def take(self, fmt: str, what: str):
        size = struct.calcsize(fmt)
        if self.off + size > len(self.data):
            raise _fix_model(self.path, f"truncated: the file ends at byte {len(self.data)}, inside {what} "
                                        f"(needs bytes {self.off}..{self.off + size})")
        out = struct.unpack_from(fmt, self.data, self.off)
        self.off += size
        return out

    def skip(self, size: int, what: str) -> None:
        if self.off + size > len(self.data):
            raise _fix_model(self.path, f"truncated: the file ends at byte {len(self.data)}, inside {what} "
                                        f"(needs {self.off + size - len(self.data)} more bytes)")
        self.off += size

    def name(self, what: str) -> str:
        end = self.data.find(b"\0", self.off)
        if end < 0:
            raise _fix_model(self.path, f"truncated: the file ends at byte {len(self.data)}, inside {what}")
        s = self.data[self.off:end].decode("utf-8", "replace")
        self.off = end + 1
        return s

    def done(self) -> None:
        if self.off != len(self.data):
            raise _fix_model(self.path, f"corrupt: {len(self.data) - self.off} bytes after the last record "
                                        f"(ends at byte {self.off} of {len(self.data)})")


def _pose_check(path: Path, where: str, name: str, qvec, tvec) -> None:
    q, t = np.asarray(qvec, np.float64), np.asarray(tvec, np.float64)
    if not (np.isfinite(q).all() and np.isfinite(t).all()):
        raise ModelFileError(f"{path}{where}: image {name} has a non-finite pose (qvec {' '.join(map(str, q))}, "
                             f"tvec {' '.join(map(str, t))}); register it again in COLMAP or remove it from the model")
    if not np.linalg.norm(q) > 1e-12:
        raise ModelFileError(f"{path}{where}: image {name} has a zero rotation quaternion; register it again in "
                             "COLMAP or remove it from the model")


def _check_cameras_bin(path: Path) -> None:
    r = _Reader(path)
    (n,) = r.take("<Q", "the camera count")
    for k in range(n):
        cid, model_id, _, _ = r.take("<IiQQ", f"camera {k + 1} of {n}")
        m = _num_params(model_id)
        if m is None:
            raise _fix_model(path, f"corrupt: camera {cid} (record {k + 1} of {n}) has unknown model id {model_id}")
        r.skip(8 * m, f"the parameters of camera {cid} (record {k + 1} of {n})")
    r.done()


def _check_images_bin(path: Path, poses: bool = True) -> None:
    r = _Reader(path)
    (n,) = r.take("<Q", "the image count")
    for k in range(n):
        head = r.take("<I4d3dI", f"image {k + 1} of {n}")
        name = r.name(f"the name of image {head[0]} (record {k + 1} of {n})")
        if poses:
            _pose_check(path, "", name, head[1:5], head[5:8])
        (m,) = r.take("<Q", f"the 2D point count of {name}")
        r.skip(m * _POINT2D.itemsize, f"the {m} 2D points of {name}")
    r.done()


def _check_points_bin(path: Path) -> None:
    r = _Reader(path)
    (n,) = r.take("<Q", "the point count")
    for k in range(n):
        pid, x, y, z, _, _, _, _, t = r.take("<Q3d3BdQ", f"point {k + 1} of {n}")
        r.skip(8 * t, f"the track of point {pid} (record {k + 1} of {n})")
    r.done()


def _text_lines(path: Path):
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise _fix_model(path, f"corrupt: not a text file ({exc.reason} at byte {exc.start})") from None
    return text.splitlines()


def _broken(path: Path, k: int, line: str, what: str) -> ModelFileError:
    shown = line if len(line) <= 60 else line[:57] + "..."
    return _fix_model(path, f"line {k + 1} is broken ({what}: {shown!r})")


def _check_cameras_txt(path: Path) -> None:
    for k, line in enumerate(_text_lines(path)):
        w = line.split()
        if not w or w[0].startswith("#"):
            continue
        try:
            int(w[0]), int(w[2]), int(w[3])
            [float(x) for x in w[4:]]
        except (ValueError, IndexError):
            raise _broken(path, k, line, "expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]") from None
        m = _num_params_named(w[1])
        if m is None or len(w) - 4 != m:
            raise _broken(path, k, line, f"model {w[1]} needs {m} parameters, the line has {len(w) - 4}"
                          if m is not None else f"unknown camera model {w[1]}")


def _check_images_txt(path: Path, poses: bool = True) -> None:
    lines = _text_lines(path)
    k = 0
    while k < len(lines):
        line = lines[k].strip()
        if not line or line.startswith("#"):
            k += 1
            continue
        w = line.split()
        try:
            int(w[0]), int(w[8])
            vals = [float(x) for x in w[1:8]]
            name = w[9]
        except (ValueError, IndexError):
            raise _broken(path, k, line, "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME") from None
        if poses:
            _pose_check(path, f" line {k + 1}", name, vals[:4], vals[4:])
        if k + 1 >= len(lines):
            raise _fix_model(path, f"truncated: image {name} (line {k + 1}) has no line of 2D points after it")
        pts = lines[k + 1].split()
        try:  # the count and the last triple only: a 400-view model has millions of points (and a cut
            [float(x) for x in pts[-3:]]            # line ends mid-triple or mid-number)
            if len(pts) % 3:
                raise ValueError
        except ValueError:
            raise _broken(path, k + 1, lines[k + 1], f"expected X Y POINT3D_ID triples for {name}") from None
        k += 2


def _check_points_txt(path: Path) -> None:
    for k, line in enumerate(_text_lines(path)):
        w = line.split()
        if not w or w[0].startswith("#"):
            continue
        try:
            int(w[0]), [float(x) for x in w[1:4]], [int(x) for x in w[4:7]], float(w[7])
            [int(x) for x in w[-2:]]                # the track: its length and last pair only (see above)
            if len(w) % 2:
                raise ValueError
        except (ValueError, IndexError):
            raise _broken(path, k, line, "expected POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)*") from None


_CHECKS = {"cameras.bin": _check_cameras_bin, "images.bin": _check_images_bin, "points3D.bin": _check_points_bin,
           "cameras.txt": _check_cameras_txt, "images.txt": _check_images_txt, "points3D.txt": _check_points_txt}


def check_model(model: Path) -> None:
    """Walk the model files pycolmap will read from folder ``model`` (binary when cameras.bin is
    there, as pycolmap chooses, else text): every record complete, nothing after the last one, every
    image pose finite. A COLMAP 4 model (with frames.bin/txt) takes its poses from the frames, and
    pycolmap ignores the images' qvec/tvec: those are checked after reading (scene.load_scene).
    ModelFileError naming the file, the record and the fix."""
    model = Path(model)
    ext = ".bin" if (model / "cameras.bin").is_file() else ".txt"
    frames = (model / f"frames{ext}").is_file()
    for stem in ("cameras", "images", "points3D"):
        path = model / f"{stem}{ext}"
        if path.is_file():
            try:
                if stem == "images":
                    _CHECKS[path.name](path, poses=not frames)
                else:
                    _CHECKS[path.name](path)
            except OSError as exc:
                raise ModelFileError(f"{path}: cannot read the model file ({exc.strerror}); check the file") from None


__all__ = ["observations", "points", "Observations", "check_model", "ModelFileError"]
