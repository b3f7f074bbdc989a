"""The lidar branch of the fusion model: hard voxelization, voxel mean, sparse encoder.

Sits at the official key path ``lidar_modal_extractor.``; its parameters live under
``backbone.*`` (the voxelizer has none), so an official checkpoint loads unchanged.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from admap.config.presets import ADMapConfig
from admap.modeling.lidar.sparse_encoder import SparseEncoder
from admap.modeling.lidar.voxelize import Voxelization


class LidarBranch(nn.Module):
    """(N, C) points of one sample -> dense lidar BEV (1, C * Z', X', Y').

    Args:
        voxelize: official ``Voxelization`` kwargs (max_num_points, point_cloud_range,
            voxel_size, max_voxels=(train, test)).
        backbone: official ``SparseEncoder`` kwargs (``type`` is ignored).
        exportable: build the voxelizer and the encoder in their export formulation
            (see ``admap.deploy.strip.set_exportable``).
    """

    def __init__(self, voxelize: dict, backbone: dict, exportable: bool = False):
        super().__init__()
        self.voxelize = Voxelization(**voxelize, exportable=exportable)
        self.backbone = SparseEncoder(**backbone, exportable=exportable)

    @classmethod
    def from_config(cls, cfg: ADMapConfig, exportable: bool = False) -> LidarBranch:
        """The lidar branch of a fusion config, with the official module settings."""
        return cls(voxelize=dict(max_num_points=cfg.max_points_per_voxel, point_cloud_range=list(cfg.lidar_range),
                                 voxel_size=list(cfg.lidar_voxel_size), max_voxels=list(cfg.max_voxels)),
                   backbone=dict(in_channels=cfg.lidar_in_channels, sparse_shape=list(cfg.sparse_shape),
                                 base_channels=cfg.sparse_base_channels, output_channels=cfg.sparse_output_channels,
                                 order=("conv", "norm", "act"), encoder_channels=cfg.sparse_encoder_channels,
                                 encoder_paddings=cfg.sparse_encoder_paddings, block_type="basicblock"),
                   exportable=exportable)

    def voxel_features(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Voxel means (M, C), coords (M, 4) [0, x, y, z] and point counts (M,), in (x, y, z)
        grid order: the kept voxels are the official ones, listed in the order the encoder
        works in (its output does not depend on the order)."""
        means, coors, num_points = self.voxelize(points, mean=True, order="grid")
        coords = torch.cat([torch.zeros_like(coors[:, :1]), coors], dim=1)
        return means, coords, num_points

    def forward(self, points: Tensor) -> Tensor:
        feats, coords, _ = self.voxel_features(points)
        return self.backbone(feats, coords, 1)
