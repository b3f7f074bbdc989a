"""ADMap multi-scale perception neck (MPN), the official ``FastPN``.

SECOND-style conv stages (a strided conv then ``layer_nums[i]`` convs, each with BN and ReLU),
each brought back to the input resolution by a deconv (``deblocks``), plus a
``channel_compress`` conv over their concatenation. The official forward returns
``[up_0, ..., up_{n-1}, compressed]`` (or only ``[compressed]`` with ``test_mode``); each map
feeds its own decoder stack, and official inference decodes the last one.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


def _conv_bn_relu(cin: int, cout: int, stride: int, eps: float, momentum: float) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(cout, eps=eps, momentum=momentum), nn.ReLU(inplace=True)]


class FastPN(nn.Module):
    """MPN neck; keys ``blocks``, ``deblocks``, ``channel_compress`` as in the official code.

    ``norm_eps``/``norm_momentum`` set the BN of blocks and deblocks (official norm_cfg
    ``BN, eps=1e-3, momentum=0.01``); ``channel_compress`` uses a plain BatchNorm2d, as
    officially. Every deblock must restore ``in_channels`` channels.
    """

    def __init__(self, in_channels: int = 256, out_channels: Sequence[int] = (256, 512),
                 layer_nums: Sequence[int] = (5, 5), layer_strides: Sequence[int] = (1, 2),
                 norm_eps: float = 1e-3, norm_momentum: float = 0.01,
                 use_conv_for_no_stride: bool = False, test_mode: bool = False):
        super().__init__()
        if not len(out_channels) == len(layer_nums) == len(layer_strides):
            raise ValueError("out_channels, layer_nums and layer_strides must have equal length")
        self.in_channels = in_channels
        self.out_channels = list(out_channels)
        self.test_mode = test_mode
        in_filters = [in_channels, *out_channels[:-1]]
        self.blocks = nn.ModuleList()
        for cin, cout, num, stride in zip(in_filters, out_channels, layer_nums, layer_strides):
            layers = _conv_bn_relu(cin, cout, stride, norm_eps, norm_momentum)
            for _ in range(num):
                layers += _conv_bn_relu(cout, cout, 1, norm_eps, norm_momentum)
            self.blocks.append(nn.Sequential(*layers))

        self.deblocks = nn.ModuleList()
        stride = layer_strides[0]
        for i, cout in enumerate(out_channels):
            stride *= layer_strides[i]
            if stride == 1 and use_conv_for_no_stride:
                up = nn.Conv2d(cout, cout, 1, stride=1, bias=False)
            else:
                up = nn.ConvTranspose2d(cout, cout // stride, stride, stride=stride, bias=False)
            if cout // stride != in_channels:
                raise ValueError(f"deblock {i} gives {cout // stride} channels, "
                                 f"channel_compress expects {in_channels}")
            self.deblocks.append(nn.Sequential(
                up, nn.BatchNorm2d(cout // stride, eps=norm_eps, momentum=norm_momentum),
                nn.ReLU(inplace=True)))

        self.channel_compress = nn.Sequential(
            nn.Conv2d(len(layer_nums) * in_channels, in_channels, 3, padding=1),
            nn.BatchNorm2d(in_channels), nn.ReLU())

    @property
    def num_outputs(self) -> int:
        """How many maps ``forward`` returns."""
        return 1 if self.test_mode else len(self.blocks) + 1

    def _upsampled(self, x: Tensor) -> list[Tensor]:
        ups = []
        for block, deblock in zip(self.blocks, self.deblocks):
            x = block(x)
            ups.append(deblock(x))
        return ups

    def forward(self, x: Tensor, compressed_only: bool = False) -> list[Tensor]:
        """The official output list; ``compressed_only`` keeps just the map inference decodes."""
        ups = self._upsampled(x)
        compressed = self.channel_compress(torch.cat(ups, dim=1))
        return [compressed] if self.test_mode or compressed_only else [*ups, compressed]

    def forward_deploy(self, x: Tensor) -> Tensor:
        """Only the compressed map, the one official inference decodes."""
        return self(x, compressed_only=True)[0]

