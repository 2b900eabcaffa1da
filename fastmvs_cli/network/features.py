"""The 2D feature net (MVSNet's 8 layers), used three times in Fast-MVSNet.

Layout (checkpoint names; "+BN" = conv without bias, BatchNorm, ReLU):

- conv0.0 3->8 3x3 +BN, conv0.1 8->8 3x3 +BN                          full res,  8 ch
- conv1.0 8->16 5x5 s2 +BN, conv1.1, conv1.2 16->16 3x3 +BN           1/2 res, 16 ch
- conv2.0 16->32 5x5 s2 +BN, conv2.1 32->32 3x3 +BN, conv2.2 32->32 3x3 plain (no bias, no ReLU)
                                                                      1/4 res, 32 ch
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from fastmvs_cli.network.layers import ConvBnReLU


class FeatureNet(nn.Module):
    """images: [N, 3, H, W] -> (conv1 [N, 16, H/2, W/2], conv2 [N, 32, H/4, W/4])."""

    def __init__(self, eps: float = 1e-5):
        super().__init__()
        self.conv0 = nn.Sequential(ConvBnReLU(3, 8, 3, eps=eps), ConvBnReLU(8, 8, 3, eps=eps))
        self.conv1 = nn.Sequential(ConvBnReLU(8, 16, 5, stride=2, eps=eps), ConvBnReLU(16, 16, 3, eps=eps),
                                   ConvBnReLU(16, 16, 3, eps=eps))
        self.conv2 = nn.Sequential(ConvBnReLU(16, 32, 5, stride=2, eps=eps), ConvBnReLU(32, 32, 3, eps=eps),
                                   nn.Conv2d(32, 32, 3, 1, 1, bias=False))

    def forward(self, images: torch.Tensor, need_conv1: bool = True) -> tuple[torch.Tensor | None, torch.Tensor]:
        conv1 = self.conv1(self.conv0(images))
        x = self.conv2[1](self.conv2[0](conv1))
        conv2 = F.conv2d(x, self.conv2[2].weight.to(x.dtype), None, 1, 1)
        return (conv1 if need_conv1 else None), conv2
