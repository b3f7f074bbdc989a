"""SECOND-style sparse 3-D encoder with the official mmdet3d ``SparseEncoder`` layout.

Structure (keys as in the official state_dict):

* ``conv_input``: SubMConv3d 3x3x3 (pad 1) + BN1d + ReLU (only the conv for a
  pre-activation ``order``);
* ``encoder_layers.encoder_layer{i}``: per stage, ``basicblock`` mode gives
  ``SparseBasicBlock`` s (``conv1``/``bn1``/``conv2``/``bn2``) and, except in the last stage,
  a final stride-2 SparseConv3d + BN + ReLU down layer with the stage's padding;
  ``conv_module`` mode gives SubM conv modules and a leading stride-2 conv from stage 2 on;
* ``conv_out``: SparseConv3d kernel (1, 1, 3), stride (1, 1, 2), no padding, + BN + ReLU.

BatchNorm is BN1d(eps=1e-3, momentum=0.01) over active sites. The output is the dense
map (B, C * Z', X', Y') with channel index ``c * Z' + z`` (coordinates are x, y, z).

``exportable`` (constructor argument, passed down to every sparse conv) picks the eager or
the export formulation of the convs (``admap.modeling.lidar.sparse_conv``) and whether the
input sites are sorted first (eager only).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from admap.modeling.lidar.sparse_conv import (
    SparseConv3d,
    SparseConvNd,
    SparseModule,
    SparseTensor,
    SubMConv3d,
    linear_index,
)

_CONVS = {"SubMConv3d": SubMConv3d, "SparseConv3d": SparseConv3d}


class SparseSequential(nn.Sequential, SparseModule):
    """Sequential over sparse tensors; dense layers (norm, activation) act on features."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        layers = list(self)
        i = 0
        while i < len(layers):
            layer = layers[i]
            nxt = layers[i + 1] if i + 1 < len(layers) else None
            affine = nxt.folded() if isinstance(layer, SparseConvNd) and isinstance(nxt, SparseBatchNorm) \
                else None
            if affine is not None:
                relu = i + 2 < len(layers) and isinstance(layers[i + 2], nn.ReLU)
                x = layer(x, *affine, relu=relu)
                i += 3 if relu else 2
                continue
            if isinstance(layer, SparseModule):
                x = layer(x)
            else:
                x = x.replace_feature(layer(x.features))
            i += 1
        return x


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over the (M, C) features of active sites.

    In eval mode it is written out as an affine map, which exports with a data-dependent M
    (the fused op makes the exporter guard on M == 0) and accepts M = 0.
    """

    def affine_params(self) -> tuple[Tensor, Tensor]:
        """Eval-mode ``(scale, shift)`` with ``bn(x) = x * scale + shift``."""
        scale = torch.rsqrt(self.running_var + self.eps)
        shift = -self.running_mean * scale
        if self.affine:
            scale, shift = scale * self.weight, shift * self.weight + self.bias
        return scale, shift

    def folded(self) -> tuple[Tensor, Tensor] | None:
        """``(scale, shift)`` to fold into the preceding conv's weight columns: only in eval
        mode (running statistics); None otherwise, so training stays exact. The export
        formulation folds too: the scaled weight depends on initializers only, so ONNX Runtime computes it
        once when the session is created."""
        if self.training or not self.track_running_stats:
            return None
        return self.affine_params()

    def forward(self, x: Tensor) -> Tensor:
        if self.training or not self.track_running_stats:
            return super().forward(x)
        scale, shift = self.affine_params()
        return x * scale + shift


def _bn(channels: int, norm_cfg: dict) -> SparseBatchNorm:
    cfg = dict(norm_cfg)
    kind = cfg.pop("type", "BN1d")
    if kind not in ("BN1d", "BN", "SyncBN"):
        raise ValueError(f"unsupported norm type {kind!r}")
    return SparseBatchNorm(channels, eps=cfg.get("eps", 1e-5), momentum=cfg.get("momentum", 0.1))


def make_sparse_convmodule(in_channels: int, out_channels: int, kernel_size, norm_cfg: dict,
                           stride=1, padding=0, conv_type: str = "SubMConv3d",
                           order: Sequence[str] = ("conv", "norm", "act"),
                           exportable: bool = False) -> SparseSequential:
    """Conv / norm / activation in the given order (norm always on ``out_channels``); the
    conv in the formulation ``exportable`` picks."""
    layers = []
    for name in order:
        if name == "conv":
            layers.append(_CONVS[conv_type](in_channels, out_channels, kernel_size,
                                            stride=stride, padding=padding, bias=False,
                                            exportable=exportable))
        elif name == "norm":
            layers.append(_bn(out_channels, norm_cfg))
        elif name == "act":
            layers.append(nn.ReLU(inplace=True))
        else:
            raise ValueError(f"unknown layer {name!r} in order")
    return SparseSequential(*layers)


class SparseBasicBlock(SparseModule):
    """ResNet basic block of two SubM 3x3x3 convs with BN, identity shortcut."""

    def __init__(self, inplanes: int, planes: int, norm_cfg: dict, exportable: bool = False):
        super().__init__()
        self.conv1 = SubMConv3d(inplanes, planes, 3, padding=1, bias=False, exportable=exportable)
        self.bn1 = _bn(planes, norm_cfg)
        self.conv2 = SubMConv3d(planes, planes, 3, padding=1, bias=False, exportable=exportable)
        self.bn2 = _bn(planes, norm_cfg)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        a1, a2 = self.bn1.folded(), self.bn2.folded()
        if a1 is not None and a2 is not None:
            out = self.conv1(x, *a1, relu=True)
            return self.conv2(out, *a2, residual=x.features, relu=True)
        out = self.conv1(x)
        out = out.replace_feature(self.relu(self.bn1(out.features)))
        out = self.conv2(out)
        return out.replace_feature(self.relu(self.bn2(out.features) + x.features))


class SparseEncoder(nn.Module):
    """Sparse encoder for SECOND, official constructor arguments and state_dict keys.

    ``exportable`` picks the formulation of every sparse conv and of the input-site sort
    (see the module docstring)."""

    def __init__(self, in_channels: int, sparse_shape: Sequence[int],
                 order: Sequence[str] = ("conv", "norm", "act"),
                 norm_cfg: dict | None = None, base_channels: int = 16,
                 output_channels: int = 128,
                 encoder_channels=((16,), (32, 32, 32), (64, 64, 64), (64, 64, 64)),
                 encoder_paddings=((1,), (1, 1, 1), (1, 1, 1), ((0, 1, 1), 1, 1)),
                 block_type: str = "conv_module", exportable: bool = False, **unused):
        super().__init__()
        unused.pop("type", None)
        if unused:
            raise TypeError(f"unexpected SparseEncoder arguments: {sorted(unused)}")
        if block_type not in ("conv_module", "basicblock"):
            raise ValueError(f"block_type must be conv_module or basicblock, got {block_type!r}")
        order = tuple(order)
        if len(order) != 3 or set(order) != {"conv", "norm", "act"}:
            raise ValueError(f"order must be a permutation of conv/norm/act, got {order}")
        norm_cfg = dict(type="BN1d", eps=1e-3, momentum=0.01) if norm_cfg is None else norm_cfg
        self.exportable = bool(exportable)
        self.sparse_shape = [int(s) for s in sparse_shape]
        self.in_channels = in_channels
        self.order = order
        self.base_channels = base_channels
        self.output_channels = output_channels
        self.encoder_channels = encoder_channels
        self.encoder_paddings = encoder_paddings

        self.conv_input = make_sparse_convmodule(
            in_channels, base_channels, 3, norm_cfg, padding=1, conv_type="SubMConv3d",
            order=order if order[0] == "conv" else ("conv",), exportable=exportable)
        self.encoder_layers = SparseSequential()
        channels = base_channels
        last = len(encoder_channels) - 1
        for i, stage in enumerate(encoder_channels):
            blocks = []
            for j, out_ch in enumerate(tuple(stage)):
                padding = tuple(encoder_paddings[i])[j]
                if block_type == "conv_module" and i != 0 and j == 0:
                    blocks.append(make_sparse_convmodule(channels, out_ch, 3, norm_cfg, stride=2,
                                                         padding=padding, conv_type="SparseConv3d",
                                                         exportable=exportable))
                elif block_type == "basicblock" and j == len(stage) - 1 and i != last:
                    blocks.append(make_sparse_convmodule(channels, out_ch, 3, norm_cfg, stride=2,
                                                         padding=padding, conv_type="SparseConv3d",
                                                         exportable=exportable))
                elif block_type == "basicblock":
                    blocks.append(SparseBasicBlock(out_ch, out_ch, norm_cfg, exportable=exportable))
                else:
                    blocks.append(make_sparse_convmodule(channels, out_ch, 3, norm_cfg,
                                                         padding=padding, conv_type="SubMConv3d",
                                                         exportable=exportable))
                channels = out_ch
            self.encoder_layers.add_module(f"encoder_layer{i + 1}", SparseSequential(*blocks))
        self.conv_out = make_sparse_convmodule(channels, output_channels, (1, 1, 3), norm_cfg,
                                               stride=(1, 1, 2), padding=0,
                                               conv_type="SparseConv3d", exportable=exportable)

    def forward_sparse(self, voxel_features: Tensor, coors: Tensor, batch_size: int) -> SparseTensor:
        """Run all sparse layers; ``coors`` (M, 4) are [b, x, y, z].

        The eager formulation first sorts the sites in grid order (the order every strided
        conv produces, and the voxelizer's ``order="grid"``; sites already in it are left as
        they are), so that neighbouring sites, and the rows each block gathers, lie close
        in memory; the dense output does not depend on the order. The export formulation
        takes the sites as given: the already-sorted test is a branch on tensor values, which a
        graph cannot hold.
        """
        coors = coors.long()
        if not self.exportable and coors.shape[0] > 1:
            cells = linear_index(coors, self.sparse_shape)
            if not bool((cells[1:] > cells[:-1]).all()):
                order = torch.argsort(cells)
                voxel_features, coors = voxel_features.index_select(0, order), coors.index_select(0, order)
        x = SparseTensor(voxel_features, coors, self.sparse_shape, batch_size)
        x = self.conv_input(x)
        x = self.encoder_layers(x)
        return self.conv_out(x)

    def forward(self, voxel_features: Tensor, coors: Tensor, batch_size: int, **kwargs) -> Tensor:
        """Dense BEV features (B, C * Z', X', Y')."""
        dense = self.forward_sparse(voxel_features, coors, batch_size).dense()
        b, c, x, y, z = dense.shape
        return dense.permute(0, 1, 4, 2, 3).reshape(b, c * z, x, y)
