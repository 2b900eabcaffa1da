"""Convolution + BatchNorm (+ ReLU) blocks whose parameter names match the official checkpoint.

A block stores ``conv.weight`` (no bias) and ``bn.{weight,bias,running_mean,running_var,
num_batches_tracked}``. Its BatchNorm has three behaviours:

- training (``module.train()``): batch statistics, running statistics updated (ordinary training);
- ``batch_stats=True`` at test time (the 'train' BN mode of the reference's test setting): batch
  statistics of the current input, running statistics left untouched;
- otherwise: running statistics, folded into the convolution's weight and bias
  (``w' = w * g / sqrt(v + eps)``, ``b' = beta - m * g / sqrt(v + eps)``): one convolution instead
  of convolution, normalisation and a copy; exact up to float rounding, and still differentiable.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class ConvBnReLU(nn.Module):
    """Conv{2,3}d or ConvTranspose3d without bias, then BatchNorm, then ReLU.

    x: [N, cin, *spatial] -> [N, cout, *spatial'] (spatial' per stride / transpose).
    """

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, dims: int = 2,
                 transpose: bool = False, relu: bool = True, eps: float = 1e-5):
        super().__init__()
        pad = kernel // 2
        if transpose:
            if dims != 3:
                raise ValueError("only 3D transposed convolutions are used")
            self.conv = nn.ConvTranspose3d(cin, cout, kernel, stride, pad, output_padding=stride - 1, bias=False)
        else:
            conv_cls = nn.Conv2d if dims == 2 else nn.Conv3d
            self.conv = conv_cls(cin, cout, kernel, stride, pad, bias=False)
        self.bn = (nn.BatchNorm2d if dims == 2 else nn.BatchNorm3d)(cout, eps=eps)
        self.transpose = transpose
        self.dims = dims
        self.relu = relu
        self.batch_stats = False

    def folded(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Conv weight and bias with the running BatchNorm statistics folded in."""
        bn = self.bn
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)  # [cout]
        bias = bn.bias - bn.running_mean * scale
        w = self.conv.weight
        shape = [1] * w.dim()
        shape[1 if self.transpose else 0] = -1
        return w * scale.view(shape), bias

    def _conv(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        c = self.conv
        if self.transpose:
            return F.conv_transpose3d(x, weight, bias, c.stride, c.padding, c.output_padding)
        fn = F.conv2d if self.dims == 2 else F.conv3d
        return fn(x, weight, bias, c.stride, c.padding)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training:
            y = self.bn(self._conv(x, self.conv.weight, None))
        elif self.batch_stats:
            bn = self.bn
            y = F.batch_norm(self._conv(x, self.conv.weight, None), None, None, bn.weight, bn.bias,
                             training=True, eps=bn.eps)
        else:
            w, b = self.folded()
            y = self._conv(x, w.to(x.dtype), b.to(x.dtype))
        y = keep_layout(x, y)
        return F.relu(y, inplace=True) if self.relu else y


def keep_layout(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """y in x's channels-last memory format if x has one (PyTorch's CPU fallback for small 3D
    convolutions returns contiguous tensors, which would make every later layer slow)."""
    fmt = torch.channels_last_3d if x.dim() == 5 else torch.channels_last
    if x.is_contiguous(memory_format=fmt) and not x.is_contiguous() and not y.is_contiguous(memory_format=fmt):
        return y.contiguous(memory_format=fmt)
    return y


def set_batch_stats(module: nn.Module, on: bool) -> None:
    """Switch every ConvBnReLU inside ``module`` to test-time batch statistics (or back)."""
    for m in module.modules():
        if isinstance(m, ConvBnReLU):
            m.batch_stats = on
