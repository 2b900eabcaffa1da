"""3D UNet regulariser of the cost volume (checkpoint name ``coarse_vol_conv``).

All layers 3x3x3 Conv3d + BatchNorm3d + ReLU unless noted; x is the cost volume [B, 32, D, h, w]:

    conv0_1 = 32->8  (x)                 conv1_0 = 32->16 s2 (x)
    conv1_1 = 16->16 (conv1_0)           conv2_0 = 16->32 s2 (conv1_0)
    conv2_1 = 32->32 (conv2_0)           conv3_0 = 32->64 s2 (conv2_0)
    conv3_1 = 64->64 (conv3_0)
    y = conv2_1 + conv4_0(conv3_1)       conv4_0: ConvTranspose3d 64->32 s2 (+BN, ReLU)
    y = conv1_1 + conv5_0(y)             conv5_0: ConvTranspose3d 32->16 s2
    y = conv0_1 + conv6_0(y)             conv6_0: ConvTranspose3d 16->8 s2
    out = conv6_2(y)                     8->1 plain Conv3d, no bias

D, h and w must be divisible by 8.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from fastmvs_cli.network.layers import ConvBnReLU, conv3d, keep_layout


class CostRegularizer(nn.Module):
    """cost: [B, 32, D, h, w] -> regularised cost [B, 1, D, h, w] (lower = more likely).

    Give the cost in channels_last_3d memory (as cost_volume.py makes it): about twice as fast on CPU.
    """

    def __init__(self, cin: int = 32, eps: float = 1e-5):
        super().__init__()

        def block(i, o, s=1, t=False):
            return ConvBnReLU(i, o, 3, stride=s, dims=3, transpose=t, eps=eps)

        self.conv0_1 = block(cin, 8)
        self.conv1_0 = block(cin, 16, 2)
        self.conv2_0 = block(16, 32, 2)
        self.conv3_0 = block(32, 64, 2)
        self.conv1_1 = block(16, 16)
        self.conv2_1 = block(32, 32)
        self.conv3_1 = block(64, 64)
        self.conv4_0 = block(64, 32, 2, True)
        self.conv5_0 = block(32, 16, 2, True)
        self.conv6_0 = block(16, 8, 2, True)
        self.conv6_2 = nn.Conv3d(8, 1, 3, 1, 1, bias=False)

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        conv1_0 = self.conv1_0(cost)
        conv0_1 = self.conv0_1(cost)
        del cost  # the caller may drop its reference too; conv0_1/conv1_0 were its last users
        conv2_0 = self.conv2_0(conv1_0)
        conv1_1 = self.conv1_1(conv1_0)
        del conv1_0
        conv3_0 = self.conv3_0(conv2_0)
        conv2_1 = self.conv2_1(conv2_0)
        del conv2_0
        y = self.conv4_0(self.conv3_1(conv3_0))
        del conv3_0
        y = self.conv5_0(y + conv2_1)
        del conv2_1
        y = self.conv6_0(y + conv1_1)
        del conv1_1
        y = y + conv0_1
        del conv0_1
        return keep_layout(y, conv3d(y, self.conv6_2.weight.to(y.dtype), None, 1, 1))
