"""One differentiable Gauss-Newton step on depth at 1/2 resolution.

Features (checkpoint name ``flow_img_conv``): the FeatureNet's conv1 (16 ch, 1/2 res) and conv2
(32 ch, 1/4 res, bilinearly resized to 1/2) concatenated -> F_v: [B, 48, H/2, W/2] per view.
Cameras K/2; pixel p of the 1/2-res map has centre (j + 0.5, i + 0.5).

For each reference pixel p at depth d and each source view i, the projection is
``x_i(d) = R_i R_0^-1 (d K_0^-1 p - t_0) + t_i`` and ``p'_i = K_i (x / z, y / z, 1)``:

    r_i   = F_i(p'_i) - F_0(p)                                   [48] residual
    J_i   = dF_i/du * du/dd + dF_i/dv * dv/dd                    [48]
    du/dd, dv/dd                                                 exact derivative of the projection
    dF/du = (F(u + 1, v) - F(u - 1, v)) / 2                      central difference of bilinear samples
    delta = -sum_i,c J r / (sum_i,c J J + eps)

J is gathered directly: the central differences of bilinear samples are fixed weights on a 4x4
stencil around the sample, so J is one weighted sum of 12 feature vectors (jacobian_taps) and r
one of 4 (geometry.sample_hwc), each a channels-last gather of whole 48-vectors. The update is
kept where sum_i,c |r| at d + delta is smaller than at d. Rows are processed in chunks; the
per-pixel sums are all that is kept between views.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from fastmvs_cli.geometry import (pad_hwc, padded_coords, pixel_grid, project_normalized, sample_hwc, transform,
                                  transform_inverse)


def gn_feature_map(conv1: torch.Tensor, conv2: torch.Tensor) -> torch.Tensor:
    """conv1: [B, 16, h2, w2], conv2: [B, 32, h2/2, w2/2] -> channels-last [B, h2, w2, 48]
    (conv2 bilinearly resized, align_corners=False)."""
    up = F.interpolate(conv2, size=conv1.shape[-2:], mode="bilinear", align_corners=False)
    return torch.cat([conv1.permute(0, 2, 3, 1), up.permute(0, 2, 3, 1)], -1)


# The 4x4 stencil around (x0, y0) of a bilinear sample and its central differences: (dy, dx) in
# -1..2 x -1..2 (row-major); the 4 corners always get weight 0 and are left out.
_STENCIL = [(dy, dx) for dy in (-1, 0, 1, 2) for dx in (-1, 0, 1, 2)]
_J_KEEP = [k for k, (dy, dx) in enumerate(_STENCIL) if dy in (0, 1) or dx in (0, 1)]


def jacobian_taps(uv: torch.Tensor, duv: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Taps of J = dF/du * du/dd + dF/dv * dv/dd with central differences of bilinear samples.

    (F(u+1, v) - F(u-1, v)) / 2 is a bilinear sample's weights shifted by +-1 column: along u the
    columns x0-1, x0, x0+1, x0+2 get (-(1-fx), -fx, 1-fx, fx) / 2 on rows y0, y0+1 ((1-fy), fy);
    along v the same with rows and columns swapped. uv, duv: [B, 2, N] (pixels, pixels per unit
    depth) -> (index [B*N, 12] into the padded table of geometry.pad_hwc, weight [B*N, 12]).
    """
    index, fx, fy, wp = padded_coords(uv, h, w)
    ax = torch.stack([1 - fx, fx], -1)                            # [B, N, 2] bilinear column weights
    ay = torch.stack([1 - fy, fy], -1)
    zx, zy = torch.zeros_like(ax[..., :1]), torch.zeros_like(ay[..., :1])
    diff_x = torch.cat([-ax, ax], -1) * 0.5                       # columns -1..2 of d/du
    diff_y = torch.cat([-ay, ay], -1) * 0.5                       # rows -1..2 of d/dv
    bil_x = torch.cat([zx, ax, zx], -1)                           # columns -1..2 of the plain sample
    bil_y = torch.cat([zy, ay, zy], -1)
    du, dv = duv[:, 0, :, None, None], duv[:, 1, :, None, None]
    weight = (du * bil_y.unsqueeze(-1)) * diff_x.unsqueeze(-2) + (dv * diff_y.unsqueeze(-1)) * bil_x.unsqueeze(-2)
    keep = torch.tensor(_J_KEEP, device=uv.device)
    offsets = torch.tensor([dy * wp + dx for dy, dx in _STENCIL], device=uv.device)[keep]
    weight = weight.reshape(-1, 16).index_select(1, keep)
    return index.reshape(-1, 1) + offsets, weight


def _projection(rays: torch.Tensor, depth: torch.Tensor, cam_ref: torch.Tensor, cam_src: torch.Tensor,
                K_src: torch.Tensor, derivative: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Project reference pixels at ``depth`` into a source view.

    rays: [B, 3, N] = K_ref^-1 (u, v, 1); depth: [B, 1, N]; cam_*: [B, 4, 4]; K_src: [B, 3, 3]
    -> (uv [B, 2, N], d uv / d depth [B, 2, N] or None).
    """
    xyz = transform(cam_src, transform_inverse(cam_ref, rays * depth))          # [B, 3, N]
    uv = project_normalized(xyz, K_src)
    if not derivative:
        return uv, None
    a = cam_src[:, :3, :3] @ (torch.linalg.inv(cam_ref[:, :3, :3]) @ rays)      # d xyz / d depth
    z = xyz[:, 2:3].clamp(min=1e-6)
    dn = (a[:, :2] * z - xyz[:, :2] * a[:, 2:3]) / (z * z)                      # d (x/z, y/z) / d depth
    return uv, K_src[:, :2, :2] @ dn


def gauss_newton_step(depth: torch.Tensor, feat_ref: torch.Tensor, src_feats, K: torch.Tensor,
                      cam_from_world: torch.Tensor, chunk_points: int = 20_480, eps: float = 1e-6) -> torch.Tensor:
    """Refine depth by one Gauss-Newton step.

    depth: [B, 1, h, w]; feat_ref: channels-last [B, h, w, C]; src_feats: sequence of S callables
    (or tensors) giving each source's channels-last features [B, h, w, C], evaluated one view at a
    time to save memory; K: [B, V, 3, 3] at this resolution (V = S + 1, reference first);
    cam_from_world: [B, V, 4, 4]; chunk_points: pixels handled at once. -> refined depth [B, 1, h, w].
    """
    b, h, w, c = feat_ref.shape
    s = len(src_feats)
    rays = torch.linalg.inv(K[:, 0]) @ pixel_grid(h, w, depth.device, K.dtype)    # [B, 3, h*w]
    d = depth.to(K.dtype).reshape(b, 1, h * w)
    f0 = feat_ref.reshape(b, h * w, c)
    row_chunk = max(1, chunk_points // w)
    rows = [(r0 * w, min(h, r0 + row_chunk) * w) for r0 in range(0, h, row_chunk)]
    cam_ref = cam_from_world[:, 0]

    def feats(i):
        return src_feats[i]() if callable(src_feats[i]) else src_feats[i]

    # Pass 1: residual, Jacobian and the sums of J r, J J and |r| at the current depth.
    tables = []
    acc: list[list[torch.Tensor | None]] = [[None, None, None] for _ in rows]
    for i in range(s):
        tab = pad_hwc(feats(i))                                                  # [B, h+2p, w+2p, C]
        tables.append(tab)
        flat = tab.reshape(-1, c)
        for k, (n0, n1) in enumerate(rows):
            uv, duv = _projection(rays[:, :, n0:n1], d[:, :, n0:n1], cam_ref, cam_from_world[:, i + 1],
                                  K[:, i + 1], derivative=True)
            uv = uv.to(tab.dtype)
            r = sample_hwc(tab, uv, padded=True).float() - f0[:, n0:n1].float()  # [B, n, C]
            ji, jw = jacobian_taps(uv, duv.to(tab.dtype), h, w)
            jac = F.embedding_bag(ji, flat, per_sample_weights=jw, mode="sum").view(b, n1 - n0, c).float()
            new = (torch.linalg.vecdot(jac, r), torch.linalg.vecdot(jac, jac),
                   r.abs().sum(-1))                            # [B, n] each
            acc[k] = [t if old is None else old + t for old, t in zip(acc[k], new)]
            del r, jac
    jtr, jtj, res_old = (torch.cat([x[j] for x in acc], 1) for j in range(3))   # [B, h*w] each
    d_new = d.squeeze(1).float() - jtr / (jtj + eps)

    # Pass 2: summed |r| at the updated depth; keep the update where it is smaller.
    res_new = torch.zeros_like(res_old)
    dn = d_new.detach().to(K.dtype).unsqueeze(1)
    for i in range(s):
        for n0, n1 in rows:
            uv, _ = _projection(rays[:, :, n0:n1], dn[:, :, n0:n1], cam_ref, cam_from_world[:, i + 1],
                                K[:, i + 1], derivative=False)
            r = sample_hwc(tables[i], uv.to(tables[i].dtype), padded=True).float() - f0[:, n0:n1].float()
            res_new[:, n0:n1] += r.abs().sum(-1)
    del tables
    keep = res_new < res_old
    return torch.where(keep, d_new, d.squeeze(1).float()).view(b, 1, h, w).to(depth.dtype)
