"""One differentiable Gauss-Newton step on depth at 1/2 resolution.

Features (checkpoint name ``flow_img_conv``): the FeatureNet's conv1 (16 ch, 1/2 res) and conv2
(32 ch, 1/4 res, bilinearly resized to 1/2) concatenated -> F_v: [B, 48, H/2, W/2] per view.
Cameras K/2; pixel p of the 1/2-res map has centre (j + 0.5, i + 0.5).

For each reference pixel p at depth d and each source view i, the projection is
``P_i(d) = K_i (R_i d K_0^-1 p + t_i) = d a_i + b_i`` and ``p'_i = (P_x / P_z, P_y / P_z)``:

    r_i   = F_i(p'_i) - F_0(p)                                   [48] residual
    J_i   = dF_i/du * du/dd + dF_i/dv * dv/dd                    [48]
    du/dd = (a_x P_z - P_x a_z) / P_z^2 (likewise dv/dd)         exact derivative of the projection
    dF/du = (F(u + 1, v) - F(u - 1, v)) / 2                      central difference of bilinear samples
    delta = -sum_i,c J r / (sum_i,c J J + eps)

The central difference of bilinear samples equals a bilinear sample of the discrete central
difference of the (zero-padded) map, so each source view is sampled once for [F, dF/du, dF/dv].
The update is kept where sum_i,c |r| at d + delta is smaller than at d. Rows are processed in
chunks and views one by one, so only one view's [F, dF/du, dF/dv] map exists at a time.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from fastmvs_cli.geometry import pixel_grid, project_normalized, sample, transform, transform_inverse


def gn_feature_map(conv1: torch.Tensor, conv2: torch.Tensor) -> torch.Tensor:
    """conv1: [B, 16, h2, w2], conv2: [B, 32, h2/2, w2/2] -> [B, 48, h2, w2] (conv2 bilinearly resized)."""
    up = F.interpolate(conv2, size=conv1.shape[-2:], mode="bilinear", align_corners=False)
    return torch.cat([conv1, up], 1)


def _with_derivatives(feat: torch.Tensor) -> torch.Tensor:
    """[B, C, h, w] -> [B, 3C, h + 4, w + 4]: the map zero-padded by 2, its u- and v-central differences / 2."""
    fp = F.pad(feat, (2, 2, 2, 2))
    gu = F.pad((fp[..., :, 2:] - fp[..., :, :-2]) * 0.5, (1, 1, 0, 0))
    gv = F.pad((fp[..., 2:, :] - fp[..., :-2, :]) * 0.5, (0, 0, 1, 1))
    return torch.cat([fp, gu, gv], 1)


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
                      cam_from_world: torch.Tensor, row_chunk: int = 120, eps: float = 1e-6) -> torch.Tensor:
    """Refine depth by one Gauss-Newton step.

    depth: [B, 1, h, w]; feat_ref: [B, C, h, w]; src_feats: sequence of S callables or tensors giving
    each source's features [B, C, h, w] (callables are evaluated one at a time to save memory);
    K: [B, V, 3, 3] at this resolution (V = S + 1, reference first); cam_from_world: [B, V, 4, 4].
    -> refined depth [B, 1, h, w].
    """
    b, c, h, w = feat_ref.shape
    s = len(src_feats)
    rays = torch.linalg.inv(K[:, 0]) @ pixel_grid(h, w, depth.device, K.dtype)    # [B, 3, h*w]
    d = depth.to(K.dtype).reshape(b, 1, h * w)
    rows = [(r0, min(h, r0 + row_chunk)) for r0 in range(0, h, row_chunk)]
    cam_ref = cam_from_world[:, 0]

    # Pass 1: residual, Jacobian and the sums of J r, J J and |r| at the current depth.
    acc: list[list[torch.Tensor | None]] = [[None, None, None] for _ in rows]
    for i in range(s):
        fi = src_feats[i]() if callable(src_feats[i]) else src_feats[i]
        fd = _with_derivatives(fi)                                              # [B, 3C, h+4, w+4]
        del fi
        for k, (r0, r1) in enumerate(rows):
            n0, n1, rh = r0 * w, r1 * w, r1 - r0
            uv, duv = _projection(rays[:, :, n0:n1], d[:, :, n0:n1], cam_ref, cam_from_world[:, i + 1],
                                  K[:, i + 1], derivative=True)
            smp = sample(fd, (uv + 2).view(b, 2, rh, w).to(fd.dtype)).float()   # [B, 3C, rh, w]
            duv = duv.view(b, 2, rh, w).float()
            r = smp[:, :c] - feat_ref[:, :, r0:r1].float()
            jac = smp[:, c:2 * c] * duv[:, :1] + smp[:, 2 * c:] * duv[:, 1:]
            new = ((jac * r).sum(1, keepdim=True), (jac * jac).sum(1, keepdim=True), r.abs().sum(1, keepdim=True))
            acc[k] = [t if old is None else old + t for old, t in zip(acc[k], new)]
            del smp, r, jac
        del fd
    jtr, jtj, res_old = (torch.cat([x[j] for x in acc], 2) for j in range(3))   # [B, 1, h, w] each
    d_new = depth.float() - jtr / (jtj + eps)

    # Pass 2: summed |r| at the updated depth; keep the update where it is smaller.
    res_new = torch.zeros_like(res_old)
    dn = d_new.detach().to(K.dtype).reshape(b, 1, h * w)
    for i in range(s):
        fi = src_feats[i]() if callable(src_feats[i]) else src_feats[i]
        for r0, r1 in rows:
            n0, n1, rh = r0 * w, r1 * w, r1 - r0
            uv, _ = _projection(rays[:, :, n0:n1], dn[:, :, n0:n1], cam_ref, cam_from_world[:, i + 1],
                                K[:, i + 1], derivative=False)
            r = sample(fi, uv.view(b, 2, rh, w).to(fi.dtype)).float() - feat_ref[:, :, r0:r1].float()
            res_new[:, :, r0:r1] += r.abs().sum(1, keepdim=True)
        del fi
    keep = res_new < res_old
    return torch.where(keep, d_new, depth.float()).to(depth.dtype)
