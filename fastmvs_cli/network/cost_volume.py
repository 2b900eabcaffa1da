"""Sparse high-resolution cost volume: feature variance over views on the 1/8 sample grid.

The samples are the top-left pixel of every 2x2 block of the 1/4-resolution feature grid, i.e.
pixel centres ``(u, v) = (2j + 0.5, 2i + 0.5)`` in 1/4-resolution pixels (cameras K/4), i = 0..H/8-1,
j = 0..W/8-1. Each sample is back-projected at every depth hypothesis d_k
(``x_world = R_ref^-1 (d_k K_ref^-1 (u, v, 1) - t_ref)``), projected into every source view and
the source features are sampled bilinearly (zero padding; geometry.sample_hwc, the convention of
geometry.sample). The reference view uses its own features at the sample pixels. The cost is the
variance over all V views, ``mean(f^2) - mean(f)^2``, accumulated view by view as a running sum
and sum of squares, depth chunk by depth chunk: no tensor ever holds every view at every depth
(one gather fetches the S source views of a chunk of ~chunk_points samples, then the sums take
them one view at a time).

Features are read channels-last and the cost volume is produced channels-last
(memory [B, D, h, w, C], shape [B, C, D, h, w]), the layout the 3D convolutions run fastest in.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from fastmvs_cli.geometry import bilinear_taps, pad_hwc, pixel_grid, project_normalized, transform, transform_inverse
from fastmvs_cli.network import kernels
from fastmvs_cli.network.parallel import map_chunks


def sparse_grid_uv(h4: int, w4: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous 1/8 sample grid in 1/4-resolution pixels. -> [3, (h4//2) * (w4//2)] rows (u, v, 1)."""
    g = pixel_grid(h4 // 2, w4 // 2, device, dtype)  # centres (j + 0.5, i + 0.5)
    g[:2] = g[:2] * 2 - 0.5                          # -> (2j + 0.5, 2i + 0.5)
    return g


def variance_cost_volume(feat_ref: torch.Tensor, feat_src: torch.Tensor, K: torch.Tensor,
                         cam_from_world: torch.Tensor, depth_values: torch.Tensor,
                         chunk_points: int = 160_000, workers: int | None = None, buffer=None) -> torch.Tensor:
    """Variance cost volume on the 1/8 grid.

    feat_ref: [B, C, h4, w4] reference features (1/4 res); feat_src: [B, S, C, h4, w4] (any memory
    layout; channels-last avoids a copy); K: [B, V, 3, 3] at 1/4 resolution (V = S + 1, reference
    first); cam_from_world: [B, V, 4, 4]; depth_values: [B, D]; chunk_points: samples (pixels x
    depths) warped at once; workers: threads sharing the chunks (network/parallel.py; default
    torch's thread count on CPU, 1 on CUDA); buffer: optional ``(shape, dtype) -> tensor`` giving
    the memory of the (fused path's) output, for reuse across calls.
    -> cost [B, C, D, h4 // 2, w4 // 2] in channels_last_3d memory.

    At inference on CPU the fused kernel of kernels.c computes the same volume in one pass.
    """
    if kernels.usable(feat_ref, feat_src, K, cam_from_world, depth_values, channels=feat_ref.shape[1]):
        return _variance_fused(feat_ref, feat_src, K, cam_from_world, depth_values, workers, buffer)
    b, c, h4, w4 = feat_ref.shape
    s = feat_src.shape[1]
    v = s + 1
    h8, w8 = h4 // 2, w4 // 2
    n = h8 * w8
    d = depth_values.shape[1]
    rays = torch.linalg.inv(K[:, 0]) @ sparse_grid_uv(h4, w4, feat_ref.device, K.dtype)  # [B, 3, N]
    f_ref = feat_ref[:, :, ::2, ::2].permute(0, 2, 3, 1).reshape(b, 1, n, c)         # [B, 1, N, C]
    f_ref_sq = f_ref * f_ref
    # every source's zero-padded channels-last map in one table (rows of [B, S, h4+2p, w4+2p])
    table = pad_hwc(feat_src.permute(0, 1, 3, 4, 2).reshape(b * s, h4, w4, c)).reshape(-1, c)
    cam_src = cam_from_world[:, 1:].reshape(b * s, 4, 4)
    K_src = K[:, 1:].reshape(b * s, 3, 3)
    cost = feat_ref.new_empty(b, d, n, c)                                              # channels-last volume
    workers = 1 if feat_ref.device.type != "cpu" else workers
    grad = torch.is_grad_enabled() and (feat_ref.requires_grad or feat_src.requires_grad)
    depth_chunk = max(1, chunk_points // (n * s))  # S * Dc * N samples per gather

    def chunk(d0: int) -> None:
        d1 = min(d, d0 + depth_chunk)
        dc = d1 - d0
        xyz_ref = (rays.unsqueeze(2) * depth_values[:, d0:d1].view(b, 1, dc, 1)).view(b, 3, dc * n)
        xyz_world = transform_inverse(cam_from_world[:, 0], xyz_ref)                   # [B, 3, M]
        xyz_world = xyz_world.unsqueeze(1).expand(b, s, 3, dc * n).reshape(b * s, 3, dc * n)
        uv = project_normalized(transform(cam_src, xyz_world), K_src)                 # [B*S, 2, M]
        index, weight = bilinear_taps(uv.to(feat_ref.dtype), h4, w4)                  # [B*S*M, 4]
        fetched = F.embedding_bag(index, table, per_sample_weights=weight, mode="sum").view(b, s, dc, n, c)
        acc = f_ref.expand(b, dc, n, c)                # running sum and sum of squares [B, Dc, N, C]
        acc_sq = None
        for i in range(s):                             # view by view
            f = fetched[:, i]
            if grad:
                acc_sq = (f_ref_sq if acc_sq is None else acc_sq) + f * f
                acc = acc + f
            elif acc_sq is None:
                acc_sq = torch.addcmul(f_ref_sq.expand(b, dc, n, c), f, f)
                acc = f + acc
            else:
                acc_sq.addcmul_(f, f)
                acc.add_(f)
        del fetched, f
        if grad:
            mean = acc / v
            cost[:, d0:d1] = acc_sq / v - mean * mean
        else:
            mean = acc.div_(v)
            torch.addcmul(acc_sq.div_(v), mean, mean, value=-1, out=cost[:, d0:d1])

    map_chunks(chunk, range(0, d, depth_chunk), workers)
    return cost.view(b, d, h8, w8, c).permute(0, 4, 1, 2, 3)


def _variance_fused(feat_ref: torch.Tensor, feat_src: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                    depth_values: torch.Tensor, workers: int | None, buffer=None) -> torch.Tensor:
    """variance_cost_volume through kernels.cost_volume_variance (same arguments and result)."""
    b, c, h4, w4 = feat_ref.shape
    h8, w8 = h4 // 2, w4 // 2
    d = depth_values.shape[1]
    grid = sparse_grid_uv(h4, w4, feat_ref.device, K.dtype)
    shape = (b, d, h8 * w8, c)
    cost = feat_ref.new_empty(shape) if buffer is None else buffer(shape, feat_ref.dtype)
    for i in range(b):
        rays = (torch.linalg.inv(K[i, 0]) @ grid).t()                                  # [N, 3]
        f_ref = feat_ref[i, :, ::2, ::2].permute(1, 2, 0).reshape(h8 * w8, c)           # [N, C]
        tables = feat_src[i].permute(0, 2, 3, 1)                                        # [S, h4, w4, C]
        m, t = kernels.relative_projection(cam_from_world[i, 0], cam_from_world[i, 1:])
        kernels.cost_volume_variance(f_ref, rays, tables, m, t, K[i, 1:], depth_values[i], cost[i],
                                     workers or torch.get_num_threads())
    return cost.view(b, d, h8, w8, c).permute(0, 4, 1, 2, 3)
