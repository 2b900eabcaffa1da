"""Differentiable Gauss-Newton steps on depth at 1/2 resolution (the paper takes one; ``steps``
repeats it from the updated depth with the same feature tables).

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
kept where sum_i,c |r| at d + delta is smaller than at d. Views are handled one at a time (each
view's zero-padded table, gn_table, is made once and kept for the second pass) and rows in
chunks shared out among worker threads (network/parallel.py).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from fastmvs_cli.geometry import (SAMPLE_PAD, bilinear_taps, pad_hwc, padded_coords, pixel_grid, project_normalized,
                                  transform, transform_inverse)
from fastmvs_cli.network import kernels
from fastmvs_cli.network.parallel import map_chunks


def gn_feature_map(conv1: torch.Tensor, conv2: torch.Tensor) -> torch.Tensor:
    """conv1: [B, 16, h2, w2], conv2: [B, 32, h2/2, w2/2] -> channels-last [B, h2, w2, 48]
    (conv2 bilinearly resized, align_corners=False)."""
    up = F.interpolate(conv2, size=conv1.shape[-2:], mode="bilinear", align_corners=False)
    return torch.cat([conv1.permute(0, 2, 3, 1), up.permute(0, 2, 3, 1)], -1)


def gn_table(conv1: torch.Tensor, conv2: torch.Tensor, pad: int = SAMPLE_PAD) -> torch.Tensor:
    """gn_feature_map zero-padded by ``pad`` (geometry.pad_hwc), built in place:
    -> [B, h2 + 2 pad, w2 + 2 pad, 48]."""
    if torch.is_grad_enabled() and (conv1.requires_grad or conv2.requires_grad):
        return pad_hwc(gn_feature_map(conv1, conv2), pad)
    b, c1, h, w = conv1.shape
    c2 = conv2.shape[1]
    t = conv1.new_empty(b, h + 2 * pad, w + 2 * pad, c1 + c2)
    t[:, :pad].zero_()
    t[:, h + pad:].zero_()
    t[:, pad:h + pad, :pad].zero_()
    t[:, pad:h + pad, w + pad:].zero_()
    inner = t[:, pad:h + pad, pad:w + pad]
    inner[..., :c1] = conv1.permute(0, 2, 3, 1)
    inner[..., c1:] = F.interpolate(conv2, size=(h, w), mode="bilinear", align_corners=False).permute(0, 2, 3, 1)
    return t


# The 12 taps of the Jacobian stencil around (x0, y0): (dy, dx) in -1..2 x -1..2 without the 4
# corners (which always get weight 0).
_J_TAPS = [(dy, dx) for dy in (-1, 0, 1, 2) for dx in (-1, 0, 1, 2) if dy in (0, 1) or dx in (0, 1)]


def jacobian_taps(uv: torch.Tensor, duv: torch.Tensor, h: int, w: int, coords=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Taps of J = dF/du * du/dd + dF/dv * dv/dd with central differences of bilinear samples.

    (F(u+1, v) - F(u-1, v)) / 2 is a bilinear sample's weights shifted by +-1 column: along u the
    columns x0-1, x0, x0+1, x0+2 get (-(1-fx), -fx, 1-fx, fx) / 2 on rows y0, y0+1 ((1-fy), fy);
    along v the same with rows and columns swapped. uv, duv: [B, 2, N] (pixels, pixels per unit
    depth) -> (index [B*N, 12] into the padded table of geometry.pad_hwc, weight [B*N, 12]).
    coords: geometry.padded_coords(uv, h, w) when already computed.
    """
    index, fx, fy, wp = padded_coords(uv, h, w) if coords is None else coords
    gx, gy = 1 - fx, 1 - fy
    hu, hv = duv[:, 0] * 0.5, duv[:, 1] * 0.5
    # d/du: rows y0, y0+1 weighted (1-fy, fy), columns x0-1..x0+2 weighted (-(1-fx), -fx, 1-fx, fx)
    ru = {0: hu * gy, 1: hu * fy}
    cu = {-1: -gx, 0: -fx, 1: gx, 2: fx}
    # d/dv: columns x0, x0+1 weighted (1-fx, fx), rows y0-1..y0+2 weighted (-(1-fy), -fy, 1-fy, fy)
    cv = {0: hv * gx, 1: hv * fx}
    rv = {-1: -gy, 0: -fy, 1: gy, 2: fy}
    weights = []
    for dy, dx in _J_TAPS:
        wt = ru[dy] * cu[dx] if dy in ru else None
        if dx in cv:
            wt = cv[dx] * rv[dy] if wt is None else torch.addcmul(wt, cv[dx], rv[dy])
        weights.append(wt)
    offsets = torch.tensor([dy * wp + dx for dy, dx in _J_TAPS], device=uv.device)
    return index.reshape(-1, 1) + offsets, torch.stack(weights, -1).reshape(-1, len(_J_TAPS))


def _projection(rays: torch.Tensor, depth: torch.Tensor, cam_ref: torch.Tensor, cam_src: torch.Tensor,
                K_src: torch.Tensor, derivative: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Project reference pixels at ``depth`` into all S source views.

    rays: [B, 3, N] = K_ref^-1 (u, v, 1); depth: [B, 1, N]; cam_ref: [B, 4, 4]; cam_src: [B, S, 4, 4];
    K_src: [B, S, 3, 3] -> (uv [B*S, 2, N], d uv / d depth [B*S, 2, N] or None).
    """
    b, s = cam_src.shape[:2]
    n = rays.shape[-1]
    world = transform_inverse(cam_ref, rays * depth)                            # [B, 3, N]
    world = world.unsqueeze(1).expand(b, s, 3, n).reshape(b * s, 3, n)
    xyz = transform(cam_src.reshape(b * s, 4, 4), world)                        # [B*S, 3, N]
    Ks = K_src.reshape(b * s, 3, 3)
    uv = project_normalized(xyz, Ks)
    if not derivative:
        return uv, None
    src_from_ref_rot = cam_src[:, :, :3, :3] @ torch.linalg.inv(cam_ref[:, :3, :3]).unsqueeze(1)   # [B, S, 3, 3]
    a = (src_from_ref_rot @ rays.unsqueeze(1)).reshape(b * s, 3, n)           # d xyz / d depth
    z = xyz[:, 2:3].clamp(min=1e-6)
    dn = (a[:, :2] * z - xyz[:, :2] * a[:, 2:3]) / (z * z)                      # d (x/z, y/z) / d depth
    return uv, Ks[:, :2, :2] @ dn


def padded_source(src_feats, i: int, pad: int = SAMPLE_PAD) -> torch.Tensor:
    """Source view i's zero-padded channels-last features [B, h + 2 pad, w + 2 pad, C].

    src_feats: unpadded features [B, S, h, w, C], or a sequence of S padded tables (geometry.pad_hwc
    / gn_table) or callables returning them (called when the table is first needed)."""
    if isinstance(src_feats, torch.Tensor):
        return pad_hwc(src_feats[:, i], pad)
    f = src_feats[i]
    return f() if callable(f) else f


def gauss_newton_step(depth: torch.Tensor, feat_ref: torch.Tensor, src_feats, K: torch.Tensor,
                      cam_from_world: torch.Tensor, chunk_points: int = 10_240, eps: float = 1e-6,
                      workers: int | None = None, steps: int = 1) -> torch.Tensor:
    """Refine depth by ``steps`` Gauss-Newton steps (each from the depth the last one left).

    depth: [B, 1, h, w]; feat_ref: channels-last [B, h, w, C]; src_feats: the S source views'
    channels-last features (see padded_source; the S padded tables are kept for the second pass); K: [B, V, 3, 3] at this resolution (V = S + 1,
    reference first); cam_from_world: [B, V, 4, 4]; chunk_points: pixels handled at once;
    workers: threads sharing the chunks (network/parallel.py; default torch's thread count on CPU,
    1 on CUDA). -> refined depth [B, 1, h, w].
    """
    b, h, w, c = feat_ref.shape
    s = src_feats.shape[1] if isinstance(src_feats, torch.Tensor) else len(src_feats)
    rays = torch.linalg.inv(K[:, 0]) @ pixel_grid(h, w, depth.device, K.dtype)    # [B, 3, h*w]
    d = depth.to(K.dtype).reshape(b, 1, h * w)
    f0 = feat_ref.reshape(b, h * w, c).float()
    row_chunk = max(1, chunk_points // w)
    rows = [(r0 * w, min(h, r0 + row_chunk) * w) for r0 in range(0, h, row_chunk)]
    cam_ref = cam_from_world[:, 0]
    workers = 1 if depth.device.type != "cpu" else workers

    tables: list[torch.Tensor] = []                # each view's table, made once, kept for pass 2

    def residual_and_jacobian(i: int, depth_now: torch.Tensor, jacobian: bool):
        """Per row chunk of view i: (sum_c J r, sum_c J J, sum_c |r|) or (sum_c |r|,), each [B, n]."""
        if i == len(tables):
            tables.append(padded_source(src_feats, i))                          # [B, hp, wp, C]
        flat = tables[i].reshape(-1, c)
        cam, Ks = cam_from_world[:, i + 1:i + 2], K[:, i + 1:i + 2]

        def fetch(index, weight, n):  # -> [B, n, C]
            out = F.embedding_bag(index, flat, per_sample_weights=weight.to(flat.dtype), mode="sum")
            return out.view(b, n, c).float()

        def chunk(rng):
            n0, n1 = rng
            uv, duv = _projection(rays[:, :, n0:n1], depth_now[:, :, n0:n1], cam_ref, cam, Ks, jacobian)
            coords = padded_coords(uv, h, w)
            r = fetch(*bilinear_taps(uv, h, w), n1 - n0) - f0[:, n0:n1]         # [B, n, C]
            if not jacobian:
                return (r.abs().sum(-1),)
            jac = fetch(*jacobian_taps(uv, duv, h, w, coords), n1 - n0)
            return (jac * r).sum(-1), (jac * jac).sum(-1), r.abs().sum(-1)

        parts = map_chunks(chunk, rows, workers)
        return [torch.cat([p[j] for p in parts], 1) for j in range(len(parts[0]))]

    out = d.squeeze(1).float()                                                   # [B, h*w]
    for _ in range(steps):
        # Pass 1: residual, Jacobian and their sums over channels and views at the current depth,
        # one source view (and its feature table) at a time.
        totals = None
        for i in range(s):
            sums = residual_and_jacobian(i, d, True)
            totals = sums if totals is None else [a + x for a, x in zip(totals, sums)]
        jtr, jtj, res_old = totals                                               # [B, h*w] each
        d_new = out - jtr / (jtj + eps)

        # Pass 2: summed |r| at the updated depth; keep the update where it is smaller.
        dn = d_new.detach().to(K.dtype).unsqueeze(1)
        res_new = None
        for i in range(s):
            (l1,) = residual_and_jacobian(i, dn, False)
            res_new = l1 if res_new is None else res_new + l1
        out = torch.where(res_new < res_old, d_new, out)
        d = out.to(K.dtype).unsqueeze(1)
    del tables
    return out.view(b, 1, h, w).to(depth.dtype)


def gauss_newton_fused(depth: torch.Tensor, conv1: torch.Tensor, conv2: torch.Tensor, K: torch.Tensor,
                       cam_from_world: torch.Tensor, eps: float = 1e-6, workers: int | None = None,
                       buffer=None, steps: int = 1) -> torch.Tensor:
    """gauss_newton_step (``steps`` of them) through the fused CPU kernel (kernels.c), from the raw GN features.

    depth: [B, 1, h, w]; conv1: [B, V, 16, h, w], conv2: [B, V, 32, h/2, w/2] (FeatureSet.gn_conv1 /
    gn_conv2, reference first); K: [B, V, 3, 3] at this resolution; cam_from_world: [B, V, 4, 4].
    buffer: optional ``(shape, dtype) -> tensor`` for the feature tables (reused across calls).
    -> refined depth [B, 1, h, w]. Only where kernels.usable(...) holds.
    """
    b, v, c1, h, w = conv1.shape
    c = c1 + conv2.shape[2]
    grid = pixel_grid(h, w, depth.device, K.dtype)
    threads = workers or torch.get_num_threads()
    out = []
    for i in range(b):
        shape = (v, h, w, c)                                     # [V, h, w, C]: gn_feature_map of every view
        maps = conv1.new_empty(shape) if buffer is None else buffer(shape, conv1.dtype)
        for j in range(v):
            kernels.gn_feature_map(conv1[i, j].permute(1, 2, 0), conv2[i, j].permute(1, 2, 0), maps[j], threads)
        rays = (torch.linalg.inv(K[i, 0]) @ grid).t()            # [P, 3]
        m, t = kernels.relative_projection(cam_from_world[i, 0], cam_from_world[i, 1:])
        refined = depth[i].reshape(-1).float()
        for _ in range(steps):
            refined = kernels.gauss_newton(refined, rays, maps[0].reshape(h * w, c), maps[1:], m, t, K[i, 1:], eps,
                                           threads)
        out.append(refined.view(1, 1, h, w))
    return torch.cat(out).to(depth.dtype)
