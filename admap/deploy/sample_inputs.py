"""Deterministic, plausible deploy inputs for tests, export parity checks and benchmarks.

A nuScenes-like rig (cameras around the car at 1.5 m, ~70 deg field of view) and a lidar
cloud that exercises the awkward cases: duplicate points (shared voxels), dense voxels
over the point cap, points outside the range.
"""
from __future__ import annotations

import math

import torch

from admap.config.presets import ADMapConfig


def _rot_z(yaw: float) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def camera_rig(cfg: ADMapConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(camera2ego (N,4,4), intrinsics (N,4,4) at source resolution, img_aug (N,4,4))."""
    n = cfg.num_cams
    h, w = cfg.source_image_size
    # camera axes (x right, y down, z forward) expressed in ego (x forward, y left, z up)
    cam_to_ego_axes = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    yaws = [0.0, -55.0, 55.0, 180.0, 110.0, -110.0] if n == 6 else [360.0 * i / n for i in range(n)]
    c2e, ks = [], []
    for i, yaw in enumerate(yaws):
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3] = _rot_z(math.radians(yaw)) @ cam_to_ego_axes
        m[:3, 3] = torch.tensor([1.5 * math.cos(math.radians(yaw)), 0.5 * math.sin(math.radians(yaw)), 1.5])
        c2e.append(m)
        f = 0.79 * w
        k = torch.eye(4, dtype=torch.float64)
        k[0, 0], k[1, 1], k[0, 2], k[1, 2] = f, f, w / 2 + 3.0 * i, h / 2 - 2.0 * i
        ks.append(k)
    aug = torch.eye(4, dtype=torch.float64)
    aug[0, 0] = aug[1, 1] = cfg.image_scale
    return (torch.stack(c2e).float(), torch.stack(ks).float(), aug.expand(n, 4, 4).clone().float())


def lidar_points(cfg: ADMapConfig, num_points: int, seed: int = 0) -> torch.Tensor:
    """(num_points, C) cloud: ground rings, vertical clutter, repeated and out-of-range points."""
    g = torch.Generator().manual_seed(seed)
    x0, y0, z0, x1, y1, z1 = cfg.lidar_range
    n_dup = num_points // 10
    n_out = num_points // 5
    n_in = num_points - n_dup - n_out
    r = torch.rand(n_in, generator=g) * 0.6 * max(x1 - x0, y1 - y0) + 1.0
    a = torch.rand(n_in, generator=g) * 2 * math.pi
    z = torch.rand(n_in, generator=g) * (z1 - z0) * 0.5 + z0 + 2.5
    xyz = torch.stack([r * torch.cos(a), r * torch.sin(a), z], 1)
    hot = torch.rand(3, 3, generator=g) * 4 - 2
    dup = hot[torch.randint(0, 3, (n_dup,), generator=g)] + torch.rand(n_dup, 3, generator=g) * 0.01
    far = (torch.rand(n_out, 3, generator=g) - 0.5) * torch.tensor([4 * (x1 - x0), 4 * (y1 - y0), 6 * (z1 - z0)])
    pts = torch.cat([xyz, dup, far])[torch.randperm(num_points, generator=g)]
    extra = [torch.rand(num_points, 1, generator=g) * 255, torch.randint(0, 10, (num_points, 1), generator=g) * 0.05]
    cols = [pts] + extra + [torch.zeros(num_points, 1)] * max(0, cfg.lidar_in_channels - 5)
    return torch.cat(cols, 1)[:, :cfg.lidar_in_channels].float().contiguous()


def sample_inputs(cfg: ADMapConfig, num_points: int = 20000, seed: int = 0) -> dict[str, torch.Tensor]:
    """Deploy inputs named as the export takes them (images are random normalised noise)."""
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    c2e, k, aug = camera_rig(cfg)
    out = dict(img=torch.randn(1, cfg.num_cams, 3, h, w, generator=g),
               camera2ego=c2e[None], camera_intrinsics=k[None], img_aug_matrix=aug[None],
               lidar2ego=torch.tensor([[[1.0, 0, 0, 0.94], [0, 1.0, 0, 0], [0, 0, 1.0, 1.84], [0, 0, 0, 1.0]]]))
    if cfg.fusion:
        out["points"] = lidar_points(cfg, num_points, seed)
    return out
