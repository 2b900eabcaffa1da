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
        fn = F.conv2d if self.dims == 2 else conv3d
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


#: N * C * D * H at or below which PyTorch's CPU float32 conv3d leaves oneDNN for its native
#: kernel (slow_conv3d_forward in the profile) when the batch is 1: the training crops' volumes.
NATIVE_CONV3D_MAX = 20480


def takes_depth_slices(x: torch.Tensor, weight: torch.Tensor, stride=1, padding=1) -> bool:
    """Whether :func:`conv3d` does these arguments as depth slices rather than with F.conv3d."""
    n, c, d, h, _ = x.shape
    return (x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")
            and tuple(weight.shape[2:]) == (3, 3, 3)
            and stride in (1, (1, 1, 1)) and padding in (1, (1, 1, 1))
            and (weight.shape[0] == 1 or n * c * d * h <= NATIVE_CONV3D_MAX))


def conv3d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None, stride=1,
           padding=1) -> torch.Tensor:
    """F.conv3d, with 3x3x3 / stride 1 / padding 1 on CPU float32 (not under autocast) done as one
    conv2d over the depth slices where PyTorch is slow: one output channel (the regulariser's last
    layer; every size) or a volume small enough for its native kernel (NATIVE_CONV3D_MAX). The same
    sums in another order.

    x: [N, Cin, D, H, W], weight: [Cout, Cin, 3, 3, 3] -> [N, Cout, D, H, W].
    Why by hand: torch 2.13's CPU conv3d, forward + backward at a training crop's sizes: the last
    layer ([1, 8, 48, 32, 40] -> 1 channel) 162 ms, this 4.4 ms; [1, 16, 24, 16, 20] 16 -> 16: 23 ->
    5.6 ms. Larger volumes with more output channels stay with F.conv3d (oneDNN is faster there:
    348 vs 498 ms at [1, 32, 96, 120, 160] -> 8). bench/bench_conv3d.py; docs/measurements.md, "3D
    convolutions on the CPU as depth-sliced 2D ones"."""
    if not takes_depth_slices(x, weight, stride, padding):
        return F.conv3d(x, weight, bias, stride, padding)
    n, c, d, h, w = x.shape
    co = weight.shape[0]
    slices = x.permute(0, 2, 1, 3, 4).reshape(n * d, c, h, w)  # [N*D, Cin, H, W]; a view of channels_last_3d
    w2 = weight.permute(2, 0, 1, 3, 4).reshape(3 * co, c, 3, 3)  # row k * Cout + o: depth tap k of output o
    y = F.conv2d(slices, w2, None, 1, 1).view(n, d, 3, co, h, w)  # y[:, j, k]: tap k applied to slice j
    # out[:, j] = y[:, j - 1, 0] + y[:, j, 1] + y[:, j + 1, 2] (zero beyond the ends: padding 1 in depth)
    out = (y[:, :, 1] + F.pad(y[:, :-1, 0], (0, 0, 0, 0, 0, 0, 1, 0))
           + F.pad(y[:, 1:, 2], (0, 0, 0, 0, 0, 0, 0, 1)))  # [N, D, Cout, H, W]
    if bias is not None:
        out = out + bias.view(1, 1, co, 1, 1)
    return out.permute(0, 2, 1, 3, 4)  # [N, Cout, D, H, W]


def keep_layout(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """y in x's channels-last memory format if x has one (PyTorch's CPU fallback for small 3D
    convolutions returns contiguous tensors, conv3d's depth slices [N, D, C, H, W] memory; either
    would make every later layer slow)."""
    fmt = torch.channels_last_3d if x.dim() == 5 else torch.channels_last
    if x.is_contiguous(memory_format=fmt) and not x.is_contiguous() and not y.is_contiguous(memory_format=fmt):
        return y.contiguous(memory_format=fmt)
    return y


def set_batch_stats(module: nn.Module, on: bool) -> None:
    """Switch every ConvBnReLU inside ``module`` to test-time batch statistics (or back)."""
    for m in module.modules():
        if isinstance(m, ConvBnReLU):
            m.batch_stats = on
