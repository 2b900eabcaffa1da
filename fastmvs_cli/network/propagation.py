"""Soft argmax, the 2-bin confidence, and the learned 3x3 depth propagation.

Propagation net (checkpoint name ``upnet``): a FeatureNet (``img_conv``) on the reference image,
then conv3.0 32->16 3x3 +BN+ReLU, conv3.1 16->9 3x3 plain; softmax over the 9 channels gives the
weights. Tap c of the 3x3 neighbourhood is the offset (dy, dx) = (c // 3 - 1, c % 3 - 1) (the
order of ``F.unfold``). The depth to propagate is replicate-padded by one pixel.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from fastmvs_cli.network.features import FeatureNet
from fastmvs_cli.network.layers import ConvBnReLU


def soft_argmax(prob: torch.Tensor, depth_values: torch.Tensor) -> torch.Tensor:
    """Expected depth. prob: [B, D, h, w] (sums to 1 over D), depth_values: [B, D] -> [B, 1, h, w]."""
    return torch.einsum("bdhw,bd->bhw", prob, depth_values.to(prob.dtype)).unsqueeze(1)


def two_bin_confidence(prob: torch.Tensor, depth: torch.Tensor, depth_values: torch.Tensor) -> torch.Tensor:
    """P[floor(i)] + P[ceil(i)] with i the fractional bin index of ``depth`` (an integer i counts its
    bin twice): i = (depth - d_min) / interval for evenly spaced planes; for uneven ones (inverse
    depth) the bin k with d_k <= depth < d_{k+1} is found by searchsorted and i = k + (depth - d_k) /
    (d_{k+1} - d_k).

    prob: [B, D, h, w], depth: [B, 1, h, w], depth_values: [B, D] (increasing) -> [B, 1, h, w].
    """
    d = prob.shape[1]
    d_min = depth_values[:, :1].view(-1, 1, 1, 1)
    if d > 1 and not _evenly_spaced(depth_values):
        b, _, h, w = depth.shape
        dv = depth_values.to(depth.dtype).contiguous()
        x = depth.detach().reshape(b, -1).contiguous()
        k = (torch.searchsorted(dv, x, right=True) - 1).clamp(0, d - 2)  # [B, N]
        lo_v, hi_v = dv.gather(1, k), dv.gather(1, k + 1)
        idx = (k.to(x.dtype) + (x - lo_v) / (hi_v - lo_v)).view(b, 1, h, w)
    else:
        interval = ((depth_values[:, -1:] - depth_values[:, :1]) / (d - 1)).view(-1, 1, 1, 1) if d > 1 else torch.ones_like(d_min)
        idx = ((depth - d_min) / interval).detach()
    lo = idx.floor().long().clamp(0, d - 1)
    hi = idx.ceil().long().clamp(0, d - 1)
    return prob.gather(1, lo) + prob.gather(1, hi)


def _evenly_spaced(depth_values: torch.Tensor, tol: float = 1e-4) -> bool:
    """True when every step of depth_values [B, D] is within ``tol`` of its row's mean step."""
    steps = depth_values[:, 1:] - depth_values[:, :-1]
    mean = steps.mean(1, keepdim=True)
    return bool(((steps - mean).abs() <= tol * mean.abs()).all())


def propagate(depth: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted 3x3 neighbourhood sum. depth: [B, 1, h, w], weights: [B, 9, h, w] -> [B, 1, h, w]."""
    b, _, h, w = depth.shape
    padded = F.pad(depth, (1, 1, 1, 1), mode="replicate")
    taps = F.unfold(padded, 3).view(b, 9, h, w)  # tap c: offset (c // 3 - 1, c % 3 - 1)
    return (taps * weights).sum(1, keepdim=True)


class PropagationNet(nn.Module):
    """Reference image [B, 3, H, W] -> propagation logits [B, 9, H/4, W/4]."""

    def __init__(self, eps: float = 1e-5):
        super().__init__()
        self.img_conv = FeatureNet(eps)
        self.conv3 = nn.Sequential(ConvBnReLU(32, 16, 3, eps=eps), nn.Conv2d(16, 9, 3, 1, 1, bias=False))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        _, x = self.img_conv(image, need_conv1=False)
        x = self.conv3[0](x)
        return F.conv2d(x, self.conv3[1].weight.to(x.dtype), None, 1, 1)
