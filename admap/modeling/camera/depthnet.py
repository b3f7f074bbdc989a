"""BEVDepth-style camera-aware DepthNet used inside ADMap's LSSTransform.

x -> reduce_conv -> two camera-aware SE gates (driven by the BN1d-normalised 22-d camera
vector through an MLP each) -> context_conv (context logits) and depth_conv
(3 BasicBlocks, ASPP, DCNv1, 1x1 conv -> depth logits). Output = cat(depth, context).
State-dict keys match the official module.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from admap.modeling.camera.deform_conv import DeformConv2dPack
from admap.modeling.camera.resnet import BasicBlock

__all__ = ["ASPP", "ASPPModule", "DepthNet", "Mlp", "SELayer"]

CAMERA_VECTOR_DIM = 22


class Mlp(nn.Module):
    """fc1 -> ReLU -> dropout -> fc2 -> dropout."""

    def __init__(self, in_features: int, hidden_features: int | None = None,
                 out_features: int | None = None, drop: float = 0.0):
        super().__init__()
        hidden_features = hidden_features or in_features
        out_features = out_features or in_features
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.ReLU()
        self.drop1 = nn.Dropout(drop)
        self.fc2 = nn.Linear(hidden_features, out_features)
        self.drop2 = nn.Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop2(self.fc2(self.drop1(self.act(self.fc1(x)))))


class SELayer(nn.Module):
    """Gate ``x`` channel-wise by sigmoid(expand(relu(reduce(x_se)))), x_se (B, C, 1, 1)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv_reduce = nn.Conv2d(channels, channels, 1, bias=True)
        self.act1 = nn.ReLU()
        self.conv_expand = nn.Conv2d(channels, channels, 1, bias=True)
        self.gate = nn.Sigmoid()

    def forward(self, x: torch.Tensor, x_se: torch.Tensor) -> torch.Tensor:
        return x * self.gate(self.conv_expand(self.act1(self.conv_reduce(x_se))))


class ASPPModule(nn.Module):
    """Atrous conv (no bias) -> BN -> ReLU; keys ``atrous_conv``, ``bn``."""

    def __init__(self, cin: int, cout: int, kernel_size: int, padding: int, dilation: int):
        super().__init__()
        self.atrous_conv = nn.Conv2d(cin, cout, kernel_size, padding=padding, dilation=dilation,
                                     bias=False)
        self.bn = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU()
        nn.init.kaiming_normal_(self.atrous_conv.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.bn(self.atrous_conv(x)))


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling: dilations 1/6/12/18 + image pooling, fused by 1x1 conv."""

    def __init__(self, inplanes: int, mid_channels: int = 256,
                 dilations: tuple[int, int, int, int] = (1, 6, 12, 18), dropout: float = 0.5):
        super().__init__()
        self.aspp1 = ASPPModule(inplanes, mid_channels, 1, 0, dilations[0])
        self.aspp2 = ASPPModule(inplanes, mid_channels, 3, dilations[1], dilations[1])
        self.aspp3 = ASPPModule(inplanes, mid_channels, 3, dilations[2], dilations[2])
        self.aspp4 = ASPPModule(inplanes, mid_channels, 3, dilations[3], dilations[3])
        self.global_avg_pool = nn.Sequential(
            nn.AdaptiveAvgPool2d((1, 1)),
            nn.Conv2d(inplanes, mid_channels, 1, bias=False),
            nn.BatchNorm2d(mid_channels),
            nn.ReLU(),
        )
        self.conv1 = nn.Conv2d(5 * mid_channels, inplanes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(inplanes)
        self.relu = nn.ReLU()
        self.dropout = nn.Dropout(dropout)
        for m in (self.global_avg_pool[1], self.conv1):
            nn.init.kaiming_normal_(m.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Bilinear upsampling of a 1x1 map with align_corners=True is a broadcast.
        pooled = self.global_avg_pool(x).expand(-1, -1, x.shape[2], x.shape[3])
        x = torch.cat((self.aspp1(x), self.aspp2(x), self.aspp3(x), self.aspp4(x), pooled), dim=1)
        return self.dropout(self.relu(self.bn1(self.conv1(x))))


class DepthNet(nn.Module):
    """Camera-aware depth + context net (official constructor arguments).

    forward(x (B*N, Cin, H, W), mlp_input (B, N, 22) or (B*N, 22)) ->
    (B*N, depth_channels + context_channels, H, W): depth logits first, then context.
    With ``only_depth`` (or ``context_channels == 0``) only the depth logits are returned.
    """

    def __init__(self, in_channels: int, mid_channels: int, context_channels: int,
                 depth_channels: int, use_dcn: bool = True, use_aspp: bool = True,
                 with_cp: bool = False, aspp_mid_channels: int = -1, only_depth: bool = False):
        super().__init__()
        self.depth_channels = depth_channels
        self.context_channels = context_channels
        self.reduce_conv = nn.Sequential(
            nn.Conv2d(in_channels, mid_channels, 3, padding=1),
            nn.BatchNorm2d(mid_channels),
            nn.ReLU(inplace=True),
        )
        self.only_depth = only_depth or context_channels == 0
        if not self.only_depth:
            self.context_conv = nn.Conv2d(mid_channels, context_channels, 1)
            self.context_mlp = Mlp(CAMERA_VECTOR_DIM, mid_channels, mid_channels)
            self.context_se = SELayer(mid_channels)
        self.bn = nn.BatchNorm1d(CAMERA_VECTOR_DIM)
        self.depth_mlp = Mlp(CAMERA_VECTOR_DIM, mid_channels, mid_channels)
        self.depth_se = SELayer(mid_channels)

        layers: list[nn.Module] = [BasicBlock(mid_channels, mid_channels) for _ in range(3)]
        if use_aspp:
            layers.append(ASPP(mid_channels, mid_channels if aspp_mid_channels < 0 else aspp_mid_channels))
        if use_dcn:
            layers.append(DeformConv2dPack(mid_channels, mid_channels, 3, padding=1, groups=4))
        layers.append(nn.Conv2d(mid_channels, depth_channels, 1))
        self.depth_conv = nn.Sequential(*layers)
        self.with_cp = with_cp

    def forward(self, x: torch.Tensor, mlp_input: torch.Tensor) -> torch.Tensor:
        cam = self.bn(mlp_input.reshape(-1, mlp_input.shape[-1]))
        x = self.reduce_conv(x)
        depth = self.depth_se(x, self.depth_mlp(cam)[..., None, None])
        if self.with_cp and self.training and depth.requires_grad:
            depth = checkpoint(self.depth_conv, depth, use_reentrant=False)
        else:
            depth = self.depth_conv(depth)
        if self.only_depth:
            return depth
        context = self.context_conv(self.context_se(x, self.context_mlp(cam)[..., None, None]))
        return torch.cat((depth, context), dim=1)
