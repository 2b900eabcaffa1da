"""Depth-map fusion: a photometric and a geometric filter, one coloured PLY.

For every reference view r (depth D_r, confidence C_r, camera K_r, cam_from_world T_r):

1. photometric filter: keep pixels with ``D_r > 0`` and ``C_r >= prob``;
2. geometric filter: back-project each kept pixel p to X (ref camera frame), project it into each
   neighbour j (pixel p', depth z_j of X in j's frame), sample the neighbour's depth D_j(p') and
   back-project p' to X_j (on j's ray through X: X_j = c_j + s (X - c_j), s = D_j(p') / z_j).

   - Default rule (``FuseConfig.rel_depth``): j agrees when ``|D_j(p') - z_j| / z_j < rel_depth``,
     i.e. |s - 1|: the two depth maps agree to that share, which is also |X_j - X| relative to
     j's distance; the same test whatever the baseline-to-depth ratio. p is kept when at least
     ``min(views, n_seen)`` neighbours agree (at least one), n_seen counting the neighbours that
     can see X: it projects into their frame and is not hidden behind a nearer surface there
     (D_j(p') < z_j (1 - rel_depth)). So a pixel that only two views see can be fused, and a wide
     ring (templeSparseRing, 22.5 degrees between views) is not emptied.
   - The paper's rule (``FuseConfig.eta`` set, ``--eta``): with z'_j the depth of X_j in the
     reference camera, j is consistent when ``f_r * baseline_rj * |1 / D_r(p) - 1 / z'_j| < eta``
     pixels of disparity (f_r: reference focal length at the depth-map resolution, baseline:
     distance between the camera centres), and p is kept when at least ``views`` neighbours are
     (absolute count). Its tolerance in depth shrinks with the baseline-to-depth ratio: at 0.12 px
     a ring 22.5 degrees apart needs ~0.04 % depth agreement.

   The point is the mean of X and the agreeing X_j.

Sampling D_j at p': bilinear interpolation of the *inverse* depth, and only where all four taps
are valid. Inverse depth is affine in (u, v) over a plane, so planar pieces are reproduced
exactly (nearest sampling costs up to half a pixel of slope, which alone exceeds eta = 0.12 px of
disparity on slanted surfaces); requiring four valid taps means no depth is invented from holes
or from the zeros of filtered pixels; at a depth edge the blended value simply fails the test.
Neighbour maps get the same photometric filter as the reference.

Normals come from the reference depth map (cross product of the one-sided 3D differences along u
and v, each side picked where the depth changes least, so edges do not bend them), oriented
towards the camera and rotated to world. Colour is the reference image resized to the depth size.

Memory: per reference view only its neighbours' maps are loaded (an LRU cache of
``FuseConfig.cache_maps`` maps); the fused points of each view are appended to the output, whose
size is the only thing that grows with the number of views.
"""

from __future__ import annotations

import json
import logging
import time
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from fastmvs_cli.devices import resolve_device  # noqa: F401  (re-exported for callers)
from fastmvs_cli import geometry
from fastmvs_cli.config import FuseConfig, ViewConfig, to_dict
from fastmvs_cli.depth_io import DepthCamera, atomic_file, read_cam_txt, read_pfm, stem_of
from fastmvs_cli.errors import DepthFileError, FastMVSError
from fastmvs_cli.images import imread

log = logging.getLogger("fastmvs")

ImageSource = np.ndarray | Path | str | Callable[[], np.ndarray] | None


class FusionError(FastMVSError):
    """Fusion cannot run with the given inputs or settings."""


# --------------------------------------------------------------------------------------------
# inputs and outputs


@dataclass
class FuseInput:
    """One view to fuse: its depth-map files (or arrays), colour image and neighbour stems.

    depth: ``Path`` to ``<stem>.pfm`` or float32 [h, w] (0 / non-finite = no depth);
    conf: ``Path`` to ``<stem>.conf.pfm``, float32 [h, w], or None (all pixels confidence 1);
    camera: ``Path`` to ``<stem>_cam.txt`` or a :class:`DepthCamera` (K at the depth resolution);
    image: BGR uint8 [H, W, 3] at any size (resized to [h, w]), a path, a callable returning one,
    or None (grey); neighbours: stems of the views its pixels are checked against.
    """

    stem: str
    depth: Path | np.ndarray
    conf: Path | np.ndarray | None
    camera: Path | DepthCamera
    image: ImageSource = None
    neighbours: list[str] = field(default_factory=list)

    @classmethod
    def from_depth_dir(cls, depth_dir: Path, stem: str, image: ImageSource = None,
                       neighbours: Sequence[str] = ()) -> "FuseInput":
        """The files ``depth_dir/<stem>.pfm``, ``<stem>.conf.pfm`` and ``<stem>_cam.txt``."""
        d = Path(depth_dir)
        return cls(stem, d / f"{stem}.pfm", d / f"{stem}.conf.pfm", d / f"{stem}_cam.txt",
                   image, list(neighbours))


@dataclass
class ViewStats:
    """How many pixels of one reference view each filter kept."""

    stem: str
    pixels: int
    """Pixels of the depth map (h * w)."""
    with_depth: int
    """Pixels with a positive, finite depth."""
    photometric: int
    """... of which have confidence >= prob."""
    geometric: int
    """... of which are consistent in >= views neighbours (= points fused from this view)."""
    neighbours: int
    """Neighbours checked."""


@dataclass
class FusedCloud:
    """The fused point cloud. xyz, normals: [N, 3] float32 (world); rgb: [N, 3] uint8;
    view_index: [N] int32 position of the point's reference view in ``stats``; pixel_index: [N]
    int64 its flat pixel (row * w + col) in that view's depth map."""

    xyz: np.ndarray
    rgb: np.ndarray
    normals: np.ndarray
    stats: list[ViewStats]
    seconds: float = 0.0
    view_index: np.ndarray | None = None
    pixel_index: np.ndarray | None = None
    map_loads: int = 0
    """Depth maps read (each view once when the cache holds all neighbours of consecutive views)."""
    peak_maps: int = 0
    """Most depth maps held in memory at once (bounded by the cache size, whatever the view count)."""

    @property
    def num_points(self) -> int:
        return int(self.xyz.shape[0])

    def totals(self) -> dict[str, int]:
        """Summed per-view counts (pixels, with_depth, photometric, geometric)."""
        keys = ("pixels", "with_depth", "photometric", "geometric")
        return {k: int(sum(getattr(s, k) for s in self.stats)) for k in keys}


@dataclass
class FuseResult:
    """What :func:`run_fuse` wrote: the PLY, its settings/statistics JSON and the counts."""

    path: Path
    json_path: Path
    cloud_stats: list[ViewStats]
    totals: dict[str, int]
    seconds: float


# --------------------------------------------------------------------------------------------
# loading (one view's maps, cached)


@dataclass
class _Maps:
    depth: torch.Tensor  # [1, 1, h, w] depth, 0 where filtered out (no depth or conf < prob)
    samplable: torch.Tensor  # [1, 2, h, w] (inverse depth * valid, valid) for bilinear sampling
    K: torch.Tensor  # [1, 3, 3]
    cam_from_world: torch.Tensor  # [1, 4, 4] float64 (relative poses are composed in double precision)
    with_depth: int


def _load_array(src: Path | np.ndarray, what: str) -> np.ndarray:
    if isinstance(src, (str, Path)):
        return read_pfm(Path(src))
    arr = np.asarray(src, dtype=np.float32)
    if arr.ndim != 2:
        raise DepthFileError(f"{what}: expected a [h, w] map, got shape {arr.shape}; pass one map per view")
    return arr


def _load_camera(src: Path | DepthCamera) -> DepthCamera:
    return read_cam_txt(Path(src)) if isinstance(src, (str, Path)) else src


def _name(src, stem: str, what: str) -> str:
    return str(src) if isinstance(src, (str, Path)) else f"{what} of view {stem}"


def _load_maps(item: FuseInput, prob: float, device: torch.device) -> _Maps:
    depth = _load_array(item.depth, _name(item.depth, item.stem, "depth"))
    cam = _load_camera(item.camera)
    h, w = depth.shape
    if item.conf is None:
        conf = np.ones_like(depth)
    else:
        conf = _load_array(item.conf, _name(item.conf, item.stem, "confidence"))
        if conf.shape != depth.shape:
            raise DepthFileError(
                f"{_name(item.conf, item.stem, 'confidence')}: confidence map is {conf.shape[1]}x{conf.shape[0]} "
                f"but the depth map is {w}x{h}; delete both and rerun `fastmvs depth` for this view")
    K = np.asarray(cam.K, dtype=np.float64)
    if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0 and np.isfinite(cam.cam_from_world).all()):
        raise DepthFileError(f"{_name(item.camera, item.stem, 'camera')}: invalid camera (intrinsics or pose); "
                             "delete it and rerun `fastmvs depth` for this view")
    d = torch.from_numpy(np.ascontiguousarray(depth)).to(device)
    c = torch.from_numpy(np.ascontiguousarray(conf)).to(device)
    has_depth = torch.isfinite(d) & (d > 0)
    valid = has_depth & (c >= prob)
    d = torch.where(valid, d, torch.zeros_like(d))
    inv = torch.where(valid, 1.0 / d.clamp(min=1e-12), torch.zeros_like(d))
    samplable = torch.stack([inv, valid.to(d.dtype)])[None]  # [1, 2, h, w]
    return _Maps(
        depth=d[None, None],
        samplable=samplable,
        K=torch.as_tensor(K, dtype=torch.float32, device=device)[None],
        cam_from_world=torch.as_tensor(cam.cam_from_world, dtype=torch.float64, device=device)[None],
        with_depth=int(has_depth.sum()),
    )


class _MapCache:
    """LRU cache of loaded maps, keyed by stem (bounded: never all views at once)."""

    def __init__(self, items: dict[str, FuseInput], prob: float, device: torch.device, size: int):
        self.items, self.prob, self.device, self.size = items, prob, device, max(1, size)
        self._maps: OrderedDict[str, _Maps] = OrderedDict()
        self.loads = 0
        self.peak = 0  # most maps held at once

    def get(self, stem: str) -> _Maps:
        if stem in self._maps:
            self._maps.move_to_end(stem)
            return self._maps[stem]
        if stem not in self.items:
            raise FusionError(f"view {stem!r} is a neighbour but has no depth map input; "
                              "compute its depth map or leave it out of the neighbour lists")
        maps = _load_maps(self.items[stem], self.prob, self.device)
        self.loads += 1
        self._maps[stem] = maps
        while len(self._maps) > self.size:
            self._maps.popitem(last=False)
        self.peak = max(self.peak, len(self._maps))
        return maps


class ViewColour:
    """Colour of a scene view sampled straight at the depth-map pixels: a callable ``(h, w) ->
    BGR [h, w, 3]`` for :attr:`FuseInput.image`.

    The image file is decoded at a reduced size when it is a JPEG and the depth map is at least 2x
    smaller than the file (libjpeg's DCT scaling: DTU's 1600x1200 -> 400x300 for 640x480 depth
    maps, about 4x less decoding), then bilinearly sampled where each depth pixel centre falls:
    depth (u_d) -> network (u_d * W / w) -> file ((u + x0) / sx) -> decoded (/ its reduction).
    """

    sized = True
    _REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}

    def __init__(self, view):
        self.view = view

    def __call__(self, h: int, w: int) -> np.ndarray:
        v = self.view
        sx, sy = v.scale
        x0, y0 = v.crop
        fx, fy = w / v.camera.width, h / v.camera.height  # network -> depth map
        r = 1
        if Path(v.path).suffix.lower() in (".jpg", ".jpeg"):
            r = next((k for k in (8, 4, 2) if sx * fx * k <= 1.0 and sy * fy * k <= 1.0), 1)
        img = imread(v.path, self._REDUCED.get(r, cv2.IMREAD_COLOR))
        if img is None:
            raise FusionError(f"{v.path}: cannot read the image of view {v.name}; replace it or remove it from the model")
        W0 = v.image_camera.width if v.image_camera is not None else img.shape[1] * r
        H0 = v.image_camera.height if v.image_camera is not None else img.shape[0] * r
        rx, ry = img.shape[1] / W0, img.shape[0] / H0  # file -> decoded
        u = ((np.arange(w, dtype=np.float32) + 0.5) / fx + x0) / sx * rx - 0.5  # cv2: centres at integers
        vv = ((np.arange(h, dtype=np.float32) + 0.5) / fy + y0) / sy * ry - 0.5
        map_x = np.broadcast_to(u[None, :], (h, w)).astype(np.float32)
        map_y = np.broadcast_to(vv[:, None], (h, w)).astype(np.float32)
        return cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _load_colour(src: ImageSource, h: int, w: int, stem: str) -> np.ndarray:
    """RGB uint8 [h, w, 3] from a BGR image of any size (grey when there is none)."""
    if src is None:
        return np.full((h, w, 3), 128, np.uint8)
    if callable(src):
        img = src(h, w) if getattr(src, "sized", False) else src()
    elif isinstance(src, (str, Path)):
        img = imread(src, cv2.IMREAD_COLOR)
        if img is None:
            raise FusionError(f"{src}: cannot read the image of view {stem}; check the file")
    else:
        img = src
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.shape[:2] != (h, w):
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img[..., ::-1])


# --------------------------------------------------------------------------------------------
# geometry of one reference view


def depth_normals(xyz_cam: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Per-pixel normals of a depth map, in the camera frame, facing the camera.

    xyz_cam: [3, h, w] back-projected pixels, depth: [h, w] (0 = none) -> unit normals [3, h, w];
    pixels without a usable neighbour get the reversed viewing ray. Along u and along v, the
    forward or backward difference is used, whichever has a valid neighbour and the smaller depth
    change (so an edge between two surfaces does not tilt the normal).
    """
    inf = torch.tensor(float("inf"), dtype=depth.dtype, device=depth.device)
    F = torch.nn.functional

    def along(dim: int) -> tuple[torch.Tensor, torch.Tensor]:
        n = depth.shape[dim - 1]
        hi = [slice(None)] * 3
        lo = [slice(None)] * 3
        hi[dim], lo[dim] = slice(1, n), slice(0, n - 1)
        diff = xyz_cam[tuple(hi)] - xyz_cam[tuple(lo)]  # [3, ...] X(k+1) - X(k)
        dh, dl = depth[tuple(hi[1:])], depth[tuple(lo[1:])]
        dz = torch.where((dh > 0) & (dl > 0), (dh - dl).abs(), inf)
        pad = (0, 0, 1, 1) if dim == 1 else (1, 1)  # one step of padding on both ends of this axis
        diff_p = F.pad(diff, pad)
        dz_p = F.pad(dz[None], pad, value=float("inf"))[0]
        k = dz_p.shape[dim - 1]
        fwd = [slice(None)] * 2
        bwd = [slice(None)] * 2
        fwd[dim - 1], bwd[dim - 1] = slice(1, k), slice(0, k - 1)
        dz_f, dz_b = dz_p[tuple(fwd)], dz_p[tuple(bwd)]
        use_f = dz_f <= dz_b
        out = torch.where(use_f[None], diff_p[(slice(None),) + tuple(fwd)], diff_p[(slice(None),) + tuple(bwd)])
        return out, torch.minimum(dz_f, dz_b) < inf

    du, ok_u = along(2)
    dv, ok_v = along(1)
    # written out: torch.cross on [3, h, w] is ~7x slower on the CPU (15 vs 2 ms at 640x480)
    n = torch.stack([du[1] * dv[2] - du[2] * dv[1], du[2] * dv[0] - du[0] * dv[2], du[0] * dv[1] - du[1] * dv[0]])
    sq = (n * n).sum(0)
    good = ok_u & ok_v & (sq > 0)
    ray = -xyz_cam * torch.rsqrt((xyz_cam * xyz_cam).sum(0).clamp(min=1e-30))
    n = torch.where(good[None], n * torch.rsqrt(sq.clamp(min=1e-30)), ray)
    return torch.where(((n * xyz_cam).sum(0) > 0)[None], -n, n)  # pointing away from the camera -> flip


def _fuse_reference(ref: _Maps, neighbours: list[_Maps], config: FuseConfig):
    """Filter and fuse one reference view.

    Returns (xyz_world [M, 3], normals_world [M, 3], flat pixel indices [M], photometric count).

    For neighbour j with centre c (in the reference frame) and a reference point x, the neighbour's
    back-projected point at the projection of x lies on the same ray from c: X_j = c + s (x - c)
    with s = D_j(p') / z_j(x), so its reference depth is c_z + s (x_z - c_z).
    """
    _, _, h, w = ref.depth.shape
    dev, dt = ref.depth.device, ref.depth.dtype
    depth = ref.depth[0, 0]
    idx = torch.nonzero(depth.reshape(-1) > 0).squeeze(1)  # [N] photometric survivors
    n_photo = int(idx.numel())
    rays = torch.linalg.inv(ref.K[0]) @ geometry.pixel_grid(h, w, dev, dt)[:, idx]  # [3, N]
    d_ref = depth.reshape(-1)[idx]  # [N]
    x_ref = rays * d_ref  # [3, N] reference camera frame
    inv_ref = 1.0 / d_ref
    f_ref = 0.5 * (ref.K[0, 0, 0] + ref.K[0, 1, 1])

    paper = config.eta is not None
    count = torch.zeros(n_photo, dtype=torch.int32, device=dev)
    seen = torch.zeros(n_photo, dtype=torch.int32, device=dev)  # neighbours that can see the point
    s_sum = torch.zeros(n_photo, dtype=dt, device=dev)  # sum of s over consistent neighbours
    c_sum = torch.zeros(3, n_photo, dtype=dt, device=dev)  # sum of (1 - s) c
    for nb in neighbours:
        _, _, hj, wj = nb.depth.shape
        j_from_ref64 = geometry.relative_pose(nb.cam_from_world, ref.cam_from_world)[0]  # [4, 4] float64
        j_from_ref = j_from_ref64.to(dt)
        P = geometry.grid_matrix(hj, wj, dev, dt) @ nb.K[0]  # pixels -> grid_sample coordinates
        q = (P @ j_from_ref[:3, :3]) @ x_ref + (P @ j_from_ref[:3, 3:4])  # [3, N], q[2] = z_j
        z_j = q[2]
        grid = (q[:2] / z_j.clamp(min=1e-12)).T  # [N, 2]
        taps = torch.nn.functional.grid_sample(nb.samplable, grid[None, None], mode="bilinear",
                                               padding_mode="zeros", align_corners=False)[0, :, 0]  # [2, N]
        inv_j, wsum = taps[0], taps[1]
        c = torch.linalg.inv(j_from_ref64)[:3, 3].to(dt)  # neighbour centre in the reference frame
        s = 1.0 / (inv_j * z_j).clamp(min=1e-30)  # D_j(p') / z_j
        sampled = (z_j > 0) & (wsum > 1.0 - 1e-4) & (inv_j > 0)
        if paper:
            z_ref = c[2] + s * (d_ref - c[2])
            disc = (f_ref * c.norm()) * (inv_ref - 1.0 / z_ref).abs()
            cons = sampled & (z_ref > 0) & (disc < config.eta)
        else:
            # |D_j(p') - z_j| / z_j = |s - 1|: X_j = c + s (x - c) lies |s - 1| * |x - c| from x,
            # so this is also the 3D disagreement relative to the neighbour's distance.
            cons = sampled & ((s - 1.0).abs() < config.rel_depth)
            in_frame = (z_j > 0) & (grid.abs() <= 1.0).all(dim=1)
            hidden = sampled & (s < 1.0 - config.rel_depth)  # the neighbour sees a nearer surface there
            seen += (in_frame & ~hidden).to(torch.int32)
        consf = cons.to(dt)
        count += cons.to(torch.int32)
        s_sum += consf * s
        c_sum += c[:, None] * (consf * (1.0 - s))[None]

    if paper:
        keep = count >= config.views
    else:
        keep = count >= torch.clamp(seen, max=config.views).clamp(min=1)
    k = torch.nonzero(keep).squeeze(1)
    # mean of x and the consistent X_j = c + s (x - c): (x (1 + sum s) + sum (1 - s) c) / (1 + count)
    pts_ref = (x_ref[:, k] * (1.0 + s_sum[k]) + c_sum[:, k]) / (1.0 + count[k].to(dt))  # [3, M]
    world_from_ref = torch.linalg.inv(ref.cam_from_world).to(dt)
    xyz_world = geometry.transform(world_from_ref, pts_ref[None])[0].T  # [M, 3]
    xyz_map = geometry.unproject(ref.depth, ref.K)[0].reshape(3, h, w)
    normals_cam = depth_normals(xyz_map, depth).reshape(3, -1)[:, idx[k]]  # [3, M]
    normals_world = (world_from_ref[0, :3, :3] @ normals_cam).T  # [M, 3]
    return xyz_world, normals_world, idx[k], n_photo


# --------------------------------------------------------------------------------------------
# public API


def check_config(config: FuseConfig) -> None:
    """Refuse settings that cannot work (one-line messages for the CLI)."""
    if config.eta is not None and not config.eta > 0:
        raise FusionError(f"--eta must be > 0 (got {config.eta})")
    if not 0 < config.rel_depth < 1:
        raise FusionError(f"--rel-depth must be in (0, 1) (got {config.rel_depth})")
    if config.views < 0:
        raise FusionError(f"--views must be >= 0 (got {config.views})")
    if not 0 <= config.prob <= 1:
        raise FusionError(f"--prob must be in [0, 1] (got {config.prob})")
    if config.check_views is not None and config.check_views < 1:
        raise FusionError(f"--check-views must be >= 1 (got {config.check_views})")


def check_neighbour_counts(config: FuseConfig, neighbours: dict[str, Sequence[str]], what: str = "neighbours") -> None:
    """Refuse settings that cannot give a single point, before any work: the paper's rule counts
    ``views`` absolutely, so a view with fewer neighbours than that keeps nothing."""
    if config.eta is None or config.views < 1 or not neighbours:
        return
    most = max(len(v) for v in neighbours.values())
    short = [s for s, v in neighbours.items() if len(v) < config.views]
    if most < config.views:
        raise FusionError(f"--eta with --views {config.views} needs {config.views} {what} per view, but no view has more "
                          f"than {most}; lower --views to {most}, raise --num-src (or --check-views), or leave out --eta "
                          "(the default rule counts the neighbours that see each point)")
    if short:
        log.warning("%d of %d views have fewer than %d %s (e.g. %s), so the paper's rule (--eta) keeps nothing of them",
                    len(short), len(neighbours), config.views, what, short[0])


def warn_if_sparse(cloud: "FusedCloud", config: FuseConfig, share: float = 0.01) -> None:
    """Warn when the geometric filter kept under ``share`` of the photometric survivors, naming the
    filter and the views that kept least."""
    t = cloud.totals()
    if t["photometric"] == 0:
        log.warning("the photometric filter (--prob %g) kept no pixel; lower --prob", config.prob)
        return
    if t["geometric"] >= share * t["photometric"]:
        return
    rule = (f"--eta {config.eta}, --views {config.views}" if config.eta is not None
            else f"--rel-depth {config.rel_depth}, --views {config.views}")
    worst = sorted((st for st in cloud.stats if st.photometric), key=lambda st: st.geometric / st.photometric)[:5]
    names = ", ".join(f"{st.stem} ({100 * st.geometric / st.photometric:.2g} %, {st.neighbours} neighbours)" for st in worst)
    log.warning("the geometric filter (%s) kept %.2g %% of the %d pixels that passed the photometric filter; "
                "fewest in %s. Loosen it (a larger --rel-depth or --eta, fewer --views) or check those views' "
                "depth maps", rule, 100 * t["geometric"] / t["photometric"], t["photometric"], names)


@contextmanager
def cpu_threads(n: int, device: torch.device):
    """Temporarily run torch's CPU ops on ``n`` threads (n <= 0 or a GPU device: unchanged)."""
    if n <= 0 or device.type != "cpu":
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def cache_friendly_order(refs: Sequence[str], neighbours: dict[str, Sequence[str]]) -> list[str]:
    """Reference views reordered so consecutive views share neighbours (fewer map reloads):
    after a view, the first of its neighbours not yet fused comes next, else the next in order
    (COLMAP's fusion walks its images the same way)."""
    todo = list(refs)
    left = set(todo)
    out: list[str] = []
    pos = 0
    cur = None
    while left:
        nxt = None
        if cur is not None:
            nxt = next((s for s in neighbours.get(cur, ()) if s in left), None)
        if nxt is None:
            while todo[pos] not in left:
                pos += 1
            nxt = todo[pos]
        out.append(nxt)
        left.discard(nxt)
        cur = nxt
    return out


def fuse_views(items: Sequence[FuseInput], config: FuseConfig = FuseConfig(),
               device: str | torch.device | None = "cpu", refs: Sequence[str] | None = None,
               progress: Callable[[ViewStats], None] | None = None) -> FusedCloud:
    """Fuse depth maps into one point cloud (no Scene needed).

    items: all views that may be used (as reference or neighbour); refs: stems fused as reference
    views (default: all items), processed in :func:`cache_friendly_order` (the order of ``stats``
    and of the points). Each reference's neighbours are its ``neighbours`` stems; a pixel needs
    ``config.views`` consistent ones. ``progress`` is called after each view.
    """
    check_config(config)
    dev = resolve_device(device)
    by_stem = {it.stem: it for it in items}
    if len(by_stem) != len(items):
        raise FusionError("two fusion inputs share a stem; stems must be unique")
    refs = [it.stem for it in items] if refs is None else list(refs)
    missing = [r for r in refs if r not in by_stem]
    if missing:
        raise FusionError(f"reference view {missing[0]!r} has no depth map input")
    check_neighbour_counts(config, {s: [n for n in by_stem[s].neighbours if n != s] for s in refs})
    refs = cache_friendly_order(refs, {s: by_stem[s].neighbours for s in refs})
    max_nb = max((len(by_stem[s].neighbours) for s in refs), default=0)
    cache = _MapCache(by_stem, config.prob, dev, max(config.cache_maps, max_nb + 1))
    t0 = time.perf_counter()
    xyz_parts, rgb_parts, nrm_parts, pix_parts, stats = [], [], [], [], []
    with torch.no_grad(), cpu_threads(config.cpu_threads, dev):
        for stem in refs:
            item = by_stem[stem]
            nb_stems = [s for s in item.neighbours if s != stem]
            ref = cache.get(stem)
            nbs = [cache.get(s) for s in nb_stems]
            xyz, nrm, pix, n_photo = _fuse_reference(ref, nbs, config)
            _, _, h, w = ref.depth.shape
            rgb = _load_colour(item.image, h, w, stem).reshape(-1, 3)[pix.cpu().numpy()]
            pix_parts.append(pix.cpu().numpy().astype(np.int64))
            xyz_parts.append(xyz.cpu().numpy().astype(np.float32))
            nrm_parts.append(nrm.cpu().numpy().astype(np.float32))
            rgb_parts.append(rgb)
            st = ViewStats(stem, h * w, ref.with_depth, n_photo, int(xyz.shape[0]), len(nbs))
            stats.append(st)
            log.info("fuse %s: %d with depth, %d photometric, %d geometric (%d neighbours)",
                     stem, st.with_depth, st.photometric, st.geometric, st.neighbours)
            if progress is not None:
                progress(st)
    cat = (lambda parts, dt: np.concatenate(parts, 0) if parts else np.zeros((0, 3), dt))
    view_index = np.repeat(np.arange(len(pix_parts), dtype=np.int32), [len(p) for p in pix_parts])
    pixel_index = np.concatenate(pix_parts) if pix_parts else np.zeros(0, np.int64)
    return FusedCloud(cat(xyz_parts, np.float32), cat(rgb_parts, np.uint8), cat(nrm_parts, np.float32),
                      stats, time.perf_counter() - t0, view_index, pixel_index, cache.loads, cache.peak)


PLY_PROPERTIES = ("x", "y", "z", "nx", "ny", "nz", "red", "green", "blue")


def ply_header(path: Path) -> tuple[str, int, list[str]]:
    """(format, vertex count, vertex property names) of a PLY file's header."""
    with open(path, "rb") as fh:
        if fh.readline().strip() != b"ply":
            raise FusionError(f"{path}: not a PLY file")
        fmt, count, props, in_vertex = "", 0, [], False
        for raw in fh:
            line = raw.decode("ascii", "replace").split()
            if not line:
                continue
            if line[0] == "format":
                fmt = line[1]
            elif line[0] == "element":
                in_vertex = line[1] == "vertex"
                if in_vertex:
                    count = int(line[2])
            elif line[0] == "property" and in_vertex:
                props.append(line[-1])
            elif line[0] == "end_header":
                break
    return fmt, count, props


def write_ply(path: Path, cloud: FusedCloud) -> Path:
    """Binary little-endian PLY with x y z nx ny nz (float) red green blue (uchar), atomically.

    Written as one numpy record array rather than through open3d: open3d took 2.6 s for DTU's
    9.96 M points, this 0.65 s (the same bytes a PLY reader sees; tests read it back with open3d).
    """
    path = Path(path)
    n = cloud.num_points
    rec = np.empty(n, dtype=[(k, "<f4") for k in PLY_PROPERTIES[:6]] + [(k, "u1") for k in PLY_PROPERTIES[6:]])
    for k, col in zip(PLY_PROPERTIES[:3], np.asarray(cloud.xyz, np.float32).T):
        rec[k] = col
    for k, col in zip(PLY_PROPERTIES[3:6], np.asarray(cloud.normals, np.float32).T):
        rec[k] = col
    for k, col in zip(PLY_PROPERTIES[6:], np.asarray(cloud.rgb, np.uint8).T):
        rec[k] = col
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {k}" for k in PLY_PROPERTIES[:6]] + [f"property uchar {k}" for k in PLY_PROPERTIES[6:]]
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(("\n".join(header + ["end_header"]) + "\n").encode("ascii"))
            rec.tofile(fh)
    return path


def write_json(path: Path, data: dict) -> None:
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2))


def plan_neighbours(plans) -> dict[str, list[str]]:
    """Stem -> the stems of the sources each plan (views.ViewPlan) computes its depth map with: the
    neighbours fusion checks it against."""
    return {stem_of(p.ref.name): [stem_of(v.name) for v, _ in p.sources] for p in plans}


def recorded_sources(scene, depth_dir: Path) -> dict[str, list[str]]:
    """Stem -> the source stems each view's depth map was made with (its ``<stem>.made_with.json``),
    for the views that have that record."""
    from fastmvs_cli.depth import depth_paths

    out = {}
    for v in scene.views:
        try:
            names = json.loads(depth_paths(Path(depth_dir), v.name)["made_with"].read_text())["sources"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        out[stem_of(v.name)] = [stem_of(str(n)) for n in names]
    return out


def neighbour_stems(scene, config: FuseConfig, view_config: ViewConfig = ViewConfig()) -> dict[str, list[str]]:
    """Neighbours per view stem: the view's selected sources (``view_config.num_src`` best MVSNet
    scores, as the depth stage picks them), or the ``config.check_views`` best-scored views."""
    from dataclasses import replace

    from fastmvs_cli.views import select_sources

    vc = view_config if config.check_views is None else replace(view_config, num_src=config.check_views)
    return {stem_of(v.name): [stem_of(s.name) for s, _ in select_sources(scene, v, vc)] for v in scene.views}


def scene_inputs(scene, depth_dir: Path, neighbours: dict[str, list[str]]) -> list[FuseInput]:
    """A FuseInput per registered view of ``scene``: its depth files and its colour (:class:`ViewColour`)."""
    items = []
    for v in scene.views:
        stem = stem_of(v.name)
        items.append(FuseInput.from_depth_dir(depth_dir, stem, image=ViewColour(v), neighbours=neighbours.get(stem, [])))
    return items


def workspace_inputs(scene, config: FuseConfig, workspace: Path | None, view_config: ViewConfig,
                     neighbours: dict[str, list[str]] | None):
    """(workspace, its depth/ folder, neighbour stems per view, a FuseInput per registered view)."""
    ws = Path(workspace) if workspace is not None else Path(scene.workspace)
    depth_dir = ws / "depth"
    if not depth_dir.is_dir():
        raise DepthFileError(f"{depth_dir}: no depth maps folder; run `fastmvs depth` first (or pass --output)")
    if neighbours is None:
        # each view is checked against the sources its depth map was made with (as reconstruct
        # does); views without that record (or all, with --check-views) against the best-scored views
        nbs = recorded_sources(scene, depth_dir) if config.check_views is None else {}
        if len(nbs) < len(scene.views):
            nbs = {**neighbour_stems(scene, config, view_config), **nbs}
    else:
        nbs = neighbours
    return ws, depth_dir, nbs, scene_inputs(scene, depth_dir, nbs)


def check_depth_camera(cam: DepthCamera, view, path: Path) -> None:
    """The depth map's camera must be the view's network camera scaled (the same --max-size and
    --upscale as the depth stage), or colours would come from the wrong pixels."""
    K, Kv = np.asarray(cam.K), np.asarray(view.camera.K)
    f = K[0, 0] / Kv[0, 0]
    expect = geometry.scale_intrinsics(Kv, f, K[1, 1] / Kv[1, 1])
    # the depth stage writes maps at half the network size, so the focal length is exactly halved
    if abs(f - 0.5) > 1e-3 or not np.allclose(K[:2, 2], expect[:2, 2], rtol=0, atol=0.05 + 1e-4 * abs(K[:2, 2]).max()):
        raise FusionError(
            f"{path}: this depth map was made for another network size than the scene gives now "
            f"({view.camera.width}x{view.camera.height}); pass the --max-size/--upscale/--pad used for `fastmvs depth`")


def run_fuse(scene, config: FuseConfig = FuseConfig(), workspace: Path | None = None,
             device: str | torch.device | None = "auto", view_config: ViewConfig = ViewConfig(),
             views: Sequence[str] | None = None, neighbours: dict[str, list[str]] | None = None,
             progress: Callable[[ViewStats], None] | None = None) -> FuseResult:
    """Fuse ``WORKSPACE/depth/`` into ``WORKSPACE/fused.ply`` (+ ``fused.json``: settings, counts).

    workspace: default ``scene.workspace``; views: image names (or stems) used as reference views
    (default all registered views); neighbours: stem -> neighbour stems (e.g. the sources the
    depth stage used; default :func:`neighbour_stems`). Missing or corrupt depth files raise
    DepthFileError before the PLY is touched (it is written to a temporary name and renamed).
    """
    check_config(config)
    ws, depth_dir, nbs, items = workspace_inputs(scene, config, workspace, view_config, neighbours)
    refs = None if views is None else [stem_of(str(v)) for v in views]
    if refs is None:
        # Fuse the views that have depth maps (a user may have run `fastmvs depth` on a few);
        # neighbours without any depth file are left out of the check. A view with some of its
        # files missing, or corrupt ones, still fails below with the file's name.
        present = {it.stem for it in items if any(Path(p).is_file() for p in (it.depth, it.conf, it.camera))}
        if not present:
            raise DepthFileError(f"{depth_dir}: no depth maps of this project's views; run `fastmvs depth` or "
                                 "`fastmvs reconstruct` first (or pass --output)")
        missing = len(items) - len(present)
        if missing:
            log.warning("%d of %d views have no depth map in %s; fusing the other %d", missing, len(items),
                        depth_dir, len(present))
        keep = [(it, v) for it, v in zip(items, scene.views) if it.stem in present]
        for it, _ in keep:
            it.neighbours = [n for n in it.neighbours if n in present]
        items, fuse_scene_views = [it for it, _ in keep], [v for _, v in keep]
    else:
        fuse_scene_views = list(scene.views)
    used = set(refs if refs is not None else [it.stem for it in items])
    used |= {n for s in list(used) for n in nbs.get(s, [])}
    for it, v in zip(items, fuse_scene_views):
        if it.stem in used:
            check_depth_camera(read_cam_txt(it.camera), v, it.camera)
    cloud = fuse_views(items, config, device, refs=refs, progress=progress)
    warn_if_sparse(cloud, config)
    if cloud.num_points == 0:
        rule = f"eta={config.eta}" if config.eta is not None else f"rel_depth={config.rel_depth}"
        raise FusionError(f"no point passed the filters (prob={config.prob}, {rule}, views={config.views}); "
                          f"try a larger --rel-depth or --eta, fewer --views or a lower --prob")
    out = write_ply(ws / "fused.ply", cloud)
    totals = cloud.totals()
    json_path = ws / "fused.json"
    write_json(json_path, {
        "config": to_dict(config), "view_config": to_dict(view_config), "points": cloud.num_points,
        "totals": totals, "seconds": cloud.seconds, "map_loads": cloud.map_loads,
        "views": [asdict(s) for s in cloud.stats],
    })
    log.info("fused %d points from %d views in %.2f s -> %s", cloud.num_points, len(cloud.stats),
             cloud.seconds, out)
    return FuseResult(out, json_path, cloud.stats, totals, cloud.seconds)


__all__ = [
    "FuseInput", "FusedCloud", "FuseResult", "ViewStats", "FusionError", "fuse_views", "run_fuse",
    "write_ply", "ply_header", "depth_normals", "neighbour_stems", "plan_neighbours", "recorded_sources", "scene_inputs", "resolve_device",
    "check_config", "check_neighbour_counts", "warn_if_sparse", "PLY_PROPERTIES",
]
