"""The two filters of depth-map fusion and the fused points of each reference view.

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

Speed: on the CPU one reference view is one pass of a C kernel (``fuse_reference`` in
network/kernels.c: the filter, the mean, the normal, the colour and the PLY record of each pixel,
in raster order); the torch code here is the reference and runs on GPUs and where no C compiler
is found (or with ``FASTMVS_KERNELS=0``); tests check that both give the same points.
"""

from __future__ import annotations

import logging
import time
from contextlib import contextmanager
from typing import Callable, Sequence

import numpy as np
import torch

from fastmvs_cli import geometry
from fastmvs_cli.config import FuseConfig
from fastmvs_cli.depth_io import stem_of
from fastmvs_cli.devices import resolve_device
from fastmvs_cli.errors import FusionError
from fastmvs_cli.fusion.cloud import VERTEX, FusedCloud, ViewStats, totals_of, vertex_array
from fastmvs_cli.fusion.colour import load_colour
from fastmvs_cli.fusion.inputs import FuseInput, MapCache, Maps

log = logging.getLogger("fastmvs")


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


def _fuse_reference(ref: Maps, neighbours: list[Maps], config: FuseConfig):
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


def _fuse_reference_kernel(ref: Maps, neighbours: list[Maps], config: FuseConfig, rgb: np.ndarray):
    """:func:`_fuse_reference` and the colour gather in one pass of the C kernel (CPU).

    rgb: [h, w, 3] uint8 -> (vertices [M] :data:`VERTEX`, flat pixel indices [M], photometric count)."""
    from fastmvs_cli.network import kernels

    depth = ref.depth[0, 0].numpy()  # [h, w] float32, contiguous, 0 where filtered out
    n_photo = int(np.count_nonzero(depth > 0))
    cam_ref = ref.cam_from_world[0].numpy()
    proj = np.zeros((len(neighbours), 12), np.float32)
    centre = np.zeros((len(neighbours), 3), np.float32)
    for k, nb in enumerate(neighbours):
        j_from_ref = nb.cam_from_world[0].numpy() @ np.linalg.inv(cam_ref)  # [4, 4] float64
        Kj = nb.K[0].double().numpy()
        proj[k, :9] = (Kj @ j_from_ref[:3, :3]).reshape(-1)
        proj[k, 9:] = Kj @ j_from_ref[:3, 3]
        centre[k] = np.linalg.inv(j_from_ref)[:3, 3]
    world_from_ref = np.linalg.inv(cam_ref)
    world = np.concatenate([world_from_ref[:3, :3].reshape(-1), world_from_ref[:3, 3]]).astype(np.float32)
    K = ref.K[0].double().numpy()
    kinv = np.linalg.inv(K).astype(np.float32)
    rec = np.empty(n_photo, VERTEX)
    pix = np.empty(n_photo, np.int64)
    eta = config.eta if config.eta is not None else 0.0
    m = kernels.fuse_reference(depth, kinv, [nb.samplable[0, 0].numpy() for nb in neighbours], proj, centre,
                               config.eta is not None, config.rel_depth, eta, 0.5 * float(K[0, 0] + K[1, 1]),
                               config.views, world, np.ascontiguousarray(rgb), rec, pix,
                               threads=config.cpu_threads or torch.get_num_threads())
    return rec[:m], pix[:m], n_photo


def _use_kernel(device: torch.device) -> bool:
    """The C kernel fuses on the CPU where it builds (else, and on GPUs, the torch code)."""
    if device.type != "cpu":
        return False
    from fastmvs_cli.network import kernels

    return kernels.library() is not None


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


_WARNED_SHORT: set = set()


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
    key = (frozenset(stem_of(str(s)) for s in short), config.views)
    if short and key not in _WARNED_SHORT:  # reconstruct checks its plans, then fusion its inputs: say it once
        _WARNED_SHORT.add(key)
        log.warning("%d of %d views have fewer than %d %s (e.g. %s), so the paper's rule (--eta) keeps nothing of them",
                    len(short), len(neighbours), config.views, what, short[0])


def warn_if_sparse(stats: list[ViewStats], config: FuseConfig, share: float = 0.01) -> None:
    """Warn when the geometric filter kept under ``share`` of the photometric survivors (``stats``:
    one per fused view, e.g. FusedCloud.stats), naming the filter and the views that kept least."""
    t = totals_of(stats)
    if t["photometric"] == 0:
        log.warning("the photometric filter (--prob %g) kept no pixel; lower --prob", config.prob)
        return
    if t["geometric"] >= share * t["photometric"]:
        return
    rule = (f"--eta {config.eta}, --views {config.views}" if config.eta is not None
            else f"--rel-depth {config.rel_depth}, --views {config.views}")
    worst = sorted((st for st in stats if st.photometric), key=lambda st: st.geometric / st.photometric)[:5]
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
    cache = MapCache(by_stem, config.prob, dev, max(config.cache_maps, max_nb + 1))
    t0 = time.perf_counter()
    vert_parts, pix_parts, stats = [], [], []
    fast = _use_kernel(dev) and all(len(by_stem[s].neighbours) <= 64 for s in refs)
    with torch.no_grad(), cpu_threads(config.cpu_threads, dev):
        for stem in refs:
            item = by_stem[stem]
            nb_stems = [s for s in item.neighbours if s != stem]
            ref = cache.get(stem)
            nbs = [cache.get(s) for s in nb_stems]
            _, _, h, w = ref.depth.shape
            rgb = load_colour(item.image, h, w, stem)  # [h, w, 3]
            if fast:
                verts, pix, n_photo = _fuse_reference_kernel(ref, nbs, config, rgb)
            else:
                xyz, nrm, pix_t, n_photo = _fuse_reference(ref, nbs, config)
                pix = pix_t.cpu().numpy().astype(np.int64)
                verts = vertex_array(xyz.cpu().numpy(), nrm.cpu().numpy(), rgb.reshape(-1, 3)[pix])
            pix_parts.append(pix)
            vert_parts.append(verts)
            st = ViewStats(stem, h * w, ref.with_depth, n_photo, int(len(verts)), len(nbs))
            stats.append(st)
            log.info("fuse %s: %d with depth, %d photometric, %d geometric (%d neighbours)",
                     stem, st.with_depth, st.photometric, st.geometric, st.neighbours)
            if progress is not None:
                progress(st)
    view_index = np.repeat(np.arange(len(pix_parts), dtype=np.int32), [len(p) for p in pix_parts])
    pixel_index = np.concatenate(pix_parts) if pix_parts else np.zeros(0, np.int64)
    vertices = np.concatenate(vert_parts) if vert_parts else np.zeros(0, VERTEX)
    return FusedCloud(vertices, stats, time.perf_counter() - t0, view_index, pixel_index, cache.loads, cache.peak)
