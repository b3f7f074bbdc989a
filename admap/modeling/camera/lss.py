"""LSS camera-to-BEV view transform (official ``LSSTransform``), exact and ONNX-exportable.

Lift: DepthNet gives per-pixel depth softmax and context; their outer product are the
frustum features. Splat: frustum points (calibration-dependent geometry) are binned with the
official rule ``long((p - (bx - dx/2)) / dx)`` (truncation toward zero), points outside the
grid are dropped and features sharing a cell are summed. The sum is a static-shape
``index_put(accumulate=True)``: out-of-range points go to a dummy cell that is sliced off
afterwards, so there is no boolean indexing and no branch on tensor values. The export
formulation (``exportable=True``, chosen when ``LSSTransform`` is built) uses ``scatter_add``
instead, which the dynamo exporter (``torch.onnx.export(..., dynamo=True)``, opset >= 18)
writes as ScatterElements(reduction='add'): onnxruntime runs ScatterND(reduction='add') in
parallel and loses updates to cells shared by many points, while its ScatterElements adds in
order. Both formulations run in eager mode and give the same sums up to summation order.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from admap.modeling.camera.depthnet import DepthNet
from admap.modeling.camera.geometry import camera_vector, create_frustum, frustum_to_lidar, split_rt

__all__ = ["grid_params", "voxel_cells", "flat_cell_index", "scatter_cells", "bev_pool_sum",
           "LSSTransform"]


def grid_params(pc_range: Sequence[float], voxel_size: Sequence[float]):
    """Official ``gen_dx_bx``: cell size dx, first cell centre bx, cell counts nx (float tensors)."""
    bounds = [(pc_range[i], pc_range[i + 3], voxel_size[i]) for i in range(3)]
    dx = torch.tensor([s for _, _, s in bounds], dtype=torch.float32)
    bx = torch.tensor([lo + s / 2.0 for lo, _, s in bounds], dtype=torch.float32)
    nx = torch.tensor([int((hi - lo) / s) for lo, hi, s in bounds], dtype=torch.float32)
    return dx, bx, nx


def voxel_cells(geom: torch.Tensor, dx: torch.Tensor, bx: torch.Tensor,
                grid: tuple[int, int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer cells (..., 3) as (x, y, z) and the in-grid mask (...) of points (..., 3)."""
    cells = ((geom - (bx - dx / 2.0)) / dx).long()
    upper = torch.tensor(grid, dtype=torch.long, device=geom.device)
    kept = ((cells >= 0) & (cells < upper)).all(dim=-1)
    return cells, kept


def flat_cell_index(cells: torch.Tensor, kept: torch.Tensor,
                    grid: tuple[int, int, int]) -> torch.Tensor:
    """Row index (B, P) into a (B*nz*ny*nx + 1)-row buffer; dropped points go to the last row."""
    b = cells.shape[0]
    nx, ny, nz = grid
    per_batch = nz * ny * nx
    flat = (cells[..., 2] * ny + cells[..., 1]) * nx + cells[..., 0]
    flat = flat + torch.arange(b, dtype=torch.long, device=cells.device).view(b, 1) * per_batch
    return torch.where(kept, flat, torch.full_like(flat, b * per_batch))


def scatter_cells(feats: torch.Tensor, index: torch.Tensor, grid: tuple[int, int, int], *,
                  exportable: bool = False) -> torch.Tensor:
    """Sum rows of feats (B, P, C) into cells given by ``flat_cell_index`` -> (B, nz, ny, nx, C).

    Rows routed to the dummy cell are summed there and discarded with it, so dropped points
    need no feature masking. ``exportable`` takes ``scatter_add`` (see the module docstring)
    instead of ``index_put(accumulate=True)``.
    """
    b, p, c = feats.shape
    nx, ny, nz = grid
    rows = b * nz * ny * nx
    out = feats.new_zeros(rows + 1, c)
    if exportable:
        target = index.reshape(-1, 1).expand(b * p, c)
        out = out.scatter_add(0, target, feats.reshape(b * p, c))
    else:
        out = out.index_put((index.reshape(-1),), feats.reshape(b * p, c), accumulate=True)
    return out[:rows].view(b, nz, ny, nx, c)


def bev_pool_sum(feats: torch.Tensor, geom: torch.Tensor, dx: torch.Tensor, bx: torch.Tensor,
                 grid: tuple[int, int, int], *, exportable: bool = False) -> torch.Tensor:
    """Sum-pool point features into a BEV grid.

    feats (B, P, C), geom (B, P, 3) lidar xyz; grid = (nx, ny, nz). Returns
    (B, nz, ny, nx, C). Points outside the grid are dropped; duplicates accumulate.
    ``exportable`` picks the formulation of ``scatter_cells``.
    """
    cells, kept = voxel_cells(geom, dx, bx, grid)
    return scatter_cells(feats, flat_cell_index(cells, kept, grid), grid, exportable=exportable)


def _downsample_block(channels: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for stride in (1, 2, 1):
        layers += [nn.Conv2d(channels, channels, 3, stride=stride, padding=1, bias=False),
                   nn.BatchNorm2d(channels), nn.ReLU(True)]
    return nn.Sequential(*layers)


class LSSTransform(nn.Module):
    """Official LSSTransform (BaseTransform + DepthNet + optional stride-2 downsample).

    ``dx``, ``bx``, ``nx`` are frozen parameters (checkpoint keys). The BEV grid is
    (nx, ny, nz) cells over ``pc_range`` with ``voxel_size``; D = int((dmax - dmin) / step)
    depth bins. ``forward`` returns a dict with ``bev`` (B, C, ny/ds, nx/ds), ``depth``
    (B, N, D, fH, fW), ``mlp_input`` (B, N, 22), ``geom`` (B, N, D, fH, fW, 3) and
    ``bev_pooled`` (B, C*nz, ny, nx) (z-major channels, official (0, 1, 3, 2) layout).

    ``exportable`` picks the formulation of the BEV sum (see the module docstring).
    ``depthnet_cfg`` goes to ``DepthNet`` (``use_dcn``, ``aspp_mid_channels``: ADMap's
    variant is the default, MapTRv2's is ``use_dcn=False, aspp_mid_channels=96``).
    ``loss_depth_weight`` and ``grid_config`` are accepted for config compatibility and not
    kept: the depth loss is the training code's (weight: config ``loss_depth_weight``), on
    ``forward``'s ``depth`` softmax.
    """

    def __init__(self, in_channels: int, out_channels: int, feat_down_sample: int,
                 pc_range: Sequence[float], voxel_size: Sequence[float],
                 dbound: Sequence[float], downsample: int = 2, loss_depth_weight: float = 3.0,
                 depthnet_cfg: dict | None = None, grid_config: dict | None = None,
                 exportable: bool = False):
        super().__init__()
        self.exportable = bool(exportable)
        self.C = out_channels
        self.feat_down_sample = feat_down_sample
        self.pc_range = tuple(float(v) for v in pc_range)
        self.voxel_size = tuple(float(v) for v in voxel_size)
        self.dbound = tuple(float(v) for v in dbound)
        dx, bx, nx = grid_params(self.pc_range, self.voxel_size)
        self.dx = nn.Parameter(dx, requires_grad=False)
        self.bx = nn.Parameter(bx, requires_grad=False)
        self.nx = nn.Parameter(nx, requires_grad=False)
        # from the config values, not ``nx``: the model can then be built on the meta device
        self.grid = tuple(int((pc_range[i + 3] - pc_range[i]) / voxel_size[i]) for i in range(3))
        self.D = int((self.dbound[1] - self.dbound[0]) / self.dbound[2])
        n_bins = torch.arange(*self.dbound).numel()
        if n_bins != self.D:
            raise ValueError(f"dbound {dbound} gives {n_bins} frustum bins but D={self.D}")
        self.depth_net = DepthNet(in_channels, in_channels, self.C, self.D, **(depthnet_cfg or {}))
        if downsample == 1:
            self.downsample = nn.Identity()
        elif downsample == 2:
            self.downsample = _downsample_block(out_channels)
        else:
            raise ValueError(f"downsample must be 1 or 2, got {downsample}")

    def frustum(self, image_hw: tuple[int, int], feat_hw: tuple[int, int],
                device: torch.device | None = None) -> torch.Tensor:
        """(D, fH, fW, 3) pixel grid x depth bins over the padded network image."""
        ih, iw = int(image_hw[0]), int(image_hw[1])
        if ih // self.feat_down_sample != feat_hw[0]:
            raise ValueError(f"image height {ih} // {self.feat_down_sample} != feature height {feat_hw[0]}")
        return create_frustum((ih, iw), feat_hw, self.dbound, device=device)

    def get_cam_feats(self, images: torch.Tensor, mlp_input: torch.Tensor):
        """Depth softmax (B*N, D, fH, fW) and context (B*N, C, fH, fW) from DepthNet."""
        b, n, _, fh, fw = images.shape
        out = self.depth_net(images.reshape(b * n, -1, fh, fw), mlp_input)
        return out[:, :self.D].softmax(dim=1), out[:, self.D:self.D + self.C]

    def forward(self, images: torch.Tensor, camera2ego: torch.Tensor,
                camera_intrinsics: torch.Tensor, img_aug_matrix: torch.Tensor,
                lidar2ego: torch.Tensor, image_hw: tuple[int, int]) -> dict[str, torch.Tensor]:
        b, n, _, fh, fw = images.shape
        frustum = self.frustum(image_hw, (fh, fw), images.device).to(images.dtype)
        geom = frustum_to_lidar(frustum, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego)
        post_rot, post_trans = split_rt(img_aug_matrix)
        mlp_input = camera_vector(camera2ego, camera_intrinsics, post_rot, post_trans)
        depth, context = self.get_cam_feats(images, mlp_input)

        feats = depth.unsqueeze(-1) * context.permute(0, 2, 3, 1).unsqueeze(1)
        pooled = bev_pool_sum(feats.reshape(b, -1, self.C), geom.reshape(b, -1, 3),
                              self.dx, self.bx, self.grid, exportable=self.exportable)
        nx, ny, nz = self.grid
        bev_pooled = pooled.permute(0, 1, 4, 2, 3).reshape(b, nz * self.C, ny, nx)
        return dict(bev=self.downsample(bev_pooled), depth=depth.view(b, n, self.D, fh, fw),
                    mlp_input=mlp_input, geom=geom, bev_pooled=bev_pooled)
