"""Deformable convolution v1 (mmcv ``DeformConv2dPack`` / ``DCN``) from standard ops.

Semantics follow mmcv's im2col: output pixel (ho, wo) and tap k = i*kw + j sample the input
at ``(ho*stride - pad + i*dil + dy_k, wo*stride - pad + j*dil + dx_k)`` with bilinear
interpolation, corners outside the image counting as zero. Offset channels of deform group
g are ``[g*2K, (g+1)*2K)`` with channel 2k = dy and 2k+1 = dx (K = kh*kw). The sampling is a
single ``grid_sample`` call and the weighted sum a grouped 1x1 conv, so the op exports to
ONNX (GridSample, opset >= 16) and runs on stock onnxruntime.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["DeformConv2d", "DeformConv2dPack", "deform_conv2d"]


def _pair(v: int | tuple[int, int]) -> tuple[int, int]:
    return (v, v) if isinstance(v, int) else (int(v[0]), int(v[1]))


def deform_sample(x: torch.Tensor, offset: torch.Tensor, kernel_size: tuple[int, int],
                  stride: tuple[int, int], padding: tuple[int, int],
                  dilation: tuple[int, int], deform_groups: int) -> torch.Tensor:
    """Deformed im2col: (B, C, H, W) -> (B, C, K, Ho, Wo) bilinear samples."""
    b, c, h, w = x.shape
    kh, kw = kernel_size
    k = kh * kw
    ho, wo = offset.shape[-2:]
    dg = deform_groups
    if c % dg:
        raise ValueError(f"channels {c} not divisible by deform_groups {dg}")
    if offset.shape[1] != dg * 2 * k:
        raise ValueError(f"offset has {offset.shape[1]} channels, expected {dg * 2 * k}")

    dt, dev = x.dtype, x.device
    tap_i = torch.arange(kh, dtype=dt, device=dev).repeat_interleave(kw) * dilation[0]
    tap_j = torch.arange(kw, dtype=dt, device=dev).repeat(kh) * dilation[1]
    base_h = torch.arange(ho, dtype=dt, device=dev) * stride[0] - padding[0]
    base_w = torch.arange(wo, dtype=dt, device=dev) * stride[1] - padding[1]
    base_h = tap_i.view(k, 1, 1) + base_h.view(1, ho, 1)
    base_w = tap_j.view(k, 1, 1) + base_w.view(1, 1, wo)

    off = offset.reshape(b * dg, k, 2, ho, wo)
    py = base_h + off[:, :, 0]
    px = base_w + off[:, :, 1]
    # grid_sample (align_corners=False) maps normalised g to pixel ((g + 1) * size - 1) / 2.
    gx = (2.0 * px + 1.0) / w - 1.0
    gy = (2.0 * py + 1.0) / h - 1.0
    grid = torch.stack((gx, gy), dim=-1).reshape(b * dg, k * ho, wo, 2)
    cols = F.grid_sample(x.reshape(b * dg, c // dg, h, w), grid, mode="bilinear",
                         padding_mode="zeros", align_corners=False)
    return cols.reshape(b, c, k, ho, wo)


def deform_conv2d(x: torch.Tensor, offset: torch.Tensor, weight: torch.Tensor,
                  bias: torch.Tensor | None = None, stride: int | tuple[int, int] = 1,
                  padding: int | tuple[int, int] = 0, dilation: int | tuple[int, int] = 1,
                  groups: int = 1, deform_groups: int = 1) -> torch.Tensor:
    """DCNv1: x (B, Cin, H, W), offset (B, dg*2*kh*kw, Ho, Wo), weight (Cout, Cin/groups, kh, kw)."""
    cout, cin_g, kh, kw = weight.shape
    if x.shape[1] != cin_g * groups:
        raise ValueError(f"input has {x.shape[1]} channels, weight expects {cin_g * groups}")
    cols = deform_sample(x, offset, (kh, kw), _pair(stride), _pair(padding), _pair(dilation),
                         deform_groups)
    b, c, k, ho, wo = cols.shape
    return F.conv2d(cols.reshape(b, c * k, ho, wo), weight.reshape(cout, cin_g * k, 1, 1),
                    bias, groups=groups)


class DeformConv2d(nn.Module):
    """DCNv1 layer taking the offsets as an input; keys ``weight`` (and ``bias`` if enabled)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, int],
                 stride: int | tuple[int, int] = 1, padding: int | tuple[int, int] = 0,
                 dilation: int | tuple[int, int] = 1, groups: int = 1, deform_groups: int = 1,
                 bias: bool = False):
        super().__init__()
        if in_channels % groups or out_channels % groups:
            raise ValueError("in/out channels must be divisible by groups")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size = _pair(kernel_size)
        self.stride, self.padding, self.dilation = _pair(stride), _pair(padding), _pair(dilation)
        self.groups, self.deform_groups = groups, deform_groups
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels // groups, *self.kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        n = in_channels * self.kernel_size[0] * self.kernel_size[1]
        nn.init.uniform_(self.weight, -1.0 / math.sqrt(n), 1.0 / math.sqrt(n))

    def forward(self, x: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        return deform_conv2d(x, offset, self.weight, self.bias, self.stride, self.padding,
                             self.dilation, self.groups, self.deform_groups)


class DeformConv2dPack(DeformConv2d):
    """DCNv1 that predicts its own offsets with ``conv_offset`` (zero-initialised), as mmcv's ``DCN``."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.conv_offset = nn.Conv2d(
            self.in_channels, self.deform_groups * 2 * self.kernel_size[0] * self.kernel_size[1],
            self.kernel_size, stride=self.stride, padding=self.padding, dilation=self.dilation,
            bias=True)
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x, self.conv_offset(x))
