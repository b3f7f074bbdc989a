"""Golden runner for the lidar branch (official Voxelization + MapTR.voxelize + SparseEncoder)."""
from __future__ import annotations

import numpy as np
import torch

from admap.golden import Fixture, load_strict, register
from admap.modeling.lidar.branch import LidarBranch
from admap.modeling.lidar.voxelize import voxel_mean


@register("SparseEncoder")
def run_sparse_encoder(fixture: Fixture) -> dict[str, np.ndarray]:
    """Voxelize every ``points_i``, batch the voxels like ``MapTR.voxelize`` and encode."""
    kwargs = fixture.kwargs
    branch = LidarBranch(kwargs["voxelize"], kwargs["backbone"]).eval()
    load_strict(branch, fixture.state_dict)
    out: dict[str, np.ndarray] = {}
    feats, coords, sizes = [], [], []
    for b, points in enumerate(fixture.input_list("points")):
        voxels, coors, num_points = branch.voxelize(points)
        out[f"voxels_{b}"] = voxels.numpy()
        out[f"coors_{b}"] = coors.numpy()
        out[f"num_points_{b}"] = num_points.numpy()
        feats.append(voxel_mean(voxels, num_points))
        coords.append(torch.cat([torch.full_like(coors[:, :1], b), coors], dim=1))
        sizes.append(num_points)
    coords_all = torch.cat(coords)
    feats_all = torch.cat(feats)
    out["voxel_feats"] = feats_all.numpy()
    out["voxel_coords"] = coords_all.numpy()
    out["voxel_sizes"] = torch.cat(sizes).numpy()
    out["lidar_bev"] = branch.backbone(feats_all, coords_all, len(feats)).numpy()
    return {k: v for k, v in out.items() if k in fixture.meta["outputs"]}
