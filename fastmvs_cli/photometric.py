"""Photometric consistency of a depth map with its source views: each source image warped into the
reference through the depth (pixel centres at +0.5, :func:`fastmvs_cli.geometry.sample`), the
per-pixel error ``a (1 - SSIM) / 2 + (1 - a) |I_ref - I_warp|`` (images in 0..1, 3x3 SSIM), the
minimum over the sources (a pixel occluded in one source is usually seen in another).

The self-supervised loss of training and ``--adapt`` (:mod:`fastmvs_cli.train.selfsup`) uses it;
the depth stage's per-pixel choice between networks' depths and its spatial propagation compute the
same error with what does not depend on the depth computed once per view
(:class:`fastmvs_cli.depth_choice.ViewPhotometry`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from fastmvs_cli.geometry import project, relative_pose, sample, scale_intrinsics, transform, unproject


#: Error of a source that does not see a pixel: far above any real error (at most 1 for images in
#: 0..1), so the minimum over the sources skips it.
OUT_OF_FRAME_ERROR = 1e3


def box_mean(x: torch.Tensor, k: int) -> torch.Tensor:
    """Mean over k x k pixels without padding: x [..., H + k - 1, W + k - 1] -> [..., H, W].
    F.avg_pool2d(x, k, 1) up to rounding (2e-7), as sums of shifted slices: 2-3x faster on the CPU
    (depth_choice.ViewPhotometry: the --adapt choice's and the spatial propagation's error maps).
    The training loss keeps avg_pool2d: a 20-step adaptation on the tests' small render took
    another checkpoint with these rounding differences, and the measured adapted weights were
    trained with avg_pool2d."""
    h, w = x.shape[-2] - k + 1, x.shape[-1] - k + 1
    r = sum(x[..., :, i:i + w] for i in range(k))
    return sum(r[..., i:i + h, :] for i in range(k)) * (1.0 / (k * k))


def ssim_from_moments(mx: torch.Tensor, my: torch.Tensor, sx: torch.Tensor, sy: torch.Tensor,
                      sxy: torch.Tensor) -> torch.Tensor:
    """SSIM from local means, variances and covariance (any broadcastable shapes; images in 0..1)."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sx + sy + c2))


def _ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """3x3 SSIM per pixel (reflection padded). x, y: [B, C, H, W] in 0..1 -> [B, C, H, W]."""
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mx, my = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sx = F.avg_pool2d(x * x, 3, 1) - mx * mx
    sy = F.avg_pool2d(y * y, 3, 1) - my * my
    sxy = F.avg_pool2d(x * y, 3, 1) - mx * my
    return ssim_from_moments(mx, my, sx, sy, sxy)


def error_from_parts(ssim: torch.Tensor, l1: torch.Tensor, ssim_weight: float) -> torch.Tensor:
    """The per-pixel photometric error ``a (1 - SSIM) / 2 + (1 - a) L1`` (a = ssim_weight)."""
    return ssim_weight * (1 - ssim).clamp(0, 2) / 2 + (1 - ssim_weight) * l1


def in_frame(uv: torch.Tensor, z: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Where a projection lands in an h x w image in front of the camera: uv [N, 2, h', w'] pixels,
    z [N, 1, h', w'] -> bool [N, 1, h', w']."""
    return (z > 0) & (uv[:, :1] >= 0) & (uv[:, :1] <= w) & (uv[:, 1:] >= 0) & (uv[:, 1:] <= h)


def warp_sources(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                 depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Source images seen from the reference through ``depth``.

    images: [B, V, 3, H, W] (view 0 the reference), K: [B, V, 3, 3] at H x W, cam_from_world:
    [B, V, 4, 4], depth: [B, 1, h, w] (any resolution; K is scaled to it).
    -> (reference [B, 3, h, w], warped [B, V-1, 3, h, w], inside [B, V-1, 1, h, w] bool).
    """
    B, V, _, H, W = images.shape
    h, w = depth.shape[-2:]
    small = images if (h, w) == (H, W) else F.interpolate(images.flatten(0, 1), size=(h, w), mode="area").view(B, V, 3, h, w)
    Ks = scale_intrinsics(K, w / W, h / H)
    xyz_ref = unproject(depth, Ks[:, 0])  # [B, 3, h*w]
    warped, inside = [], []
    for s in range(1, V):
        src_from_ref = relative_pose(cam_from_world[:, s], cam_from_world[:, 0])
        uv, z = project(transform(src_from_ref, xyz_ref), Ks[:, s])  # [B, 2, hw], [B, 1, hw]
        uv = uv.view(B, 2, h, w)
        warped.append(sample(small[:, s], uv))
        inside.append(in_frame(uv, z.view(B, 1, h, w), h, w))
    return small[:, 0], torch.stack(warped, 1), torch.stack(inside, 1)


def photometric_error(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, depth: torch.Tensor,
                      ssim_weight: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel photometric error of ``depth`` (min over sources) and where it is defined.

    images: [B, V, 3, H, W] raw 0..255; others as :func:`warp_sources`. -> ([B, 1, h, w], bool [B, 1, h, w]).
    """
    return photometric_parts(images, K, cam_from_world, depth, ssim_weight)[:2]


def photometric_parts(images, K, cam_from_world, depth, ssim_weight):
    """:func:`photometric_error` plus the reference image at the depth's size ([B, 3, h, w], 0..1)."""
    ref_small, warped, inside = warp_sources(images / 255.0, K, cam_from_world, depth)
    ref = ref_small[:, None].expand_as(warped)
    l1 = (ref - warped).abs().mean(2, keepdim=True)  # [B, S, 1, h, w]
    ssim = _ssim(ref.flatten(0, 1), warped.flatten(0, 1)).view_as(warped).mean(2, keepdim=True)
    err = torch.where(inside, error_from_parts(ssim, l1, ssim_weight), torch.full_like(l1, OUT_OF_FRAME_ERROR))
    best = err.min(1).values  # [B, 1, h, w]
    return best, inside.any(1), ref_small
