"""Camera/lidar BEV fusion, the official ``ConvFuser``: cat -> conv3x3 (no bias) -> BN -> ReLU."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


class ConvFuser(nn.Sequential):
    """Keys ``0`` (conv) and ``1`` (BN); ``in_channels`` lists the channels of each input."""

    def __init__(self, in_channels: Sequence[int] = (256, 256), out_channels: int = 256):
        self.in_channels = list(in_channels)
        self.out_channels = out_channels
        super().__init__(
            nn.Conv2d(sum(in_channels), out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(True))

    def forward(self, inputs: Sequence[Tensor]) -> Tensor:
        """inputs: BEV maps (B, C_i, H, W) in the order of ``in_channels`` (camera, lidar)."""
        return super().forward(torch.cat(list(inputs), dim=1))
