"""LSS camera-to-BEV view transform (official ``LSSTransform``), exact and ONNX-exportable.

Lift: DepthNet gives per-pixel depth softmax and context; the frustum feature of (pixel,
bin) is their product. Splat: frustum points (calibration-dependent geometry) are binned with
the official rule ``long((p - (bx - dx/2)) / dx)`` (truncation toward zero), points outside
the grid are dropped and features sharing a cell are summed.

The sum is exact and parallel, with static shapes and no scatter-add: the entries are sorted
by cell once (``cell_plan``), and ``pool_cells`` sums the sorted rows in blocks of
``POOL_BLOCK``: a lower-triangular same-cell mask times a block's rows gives each row its
running sum within the block (one batched matmul over all blocks), the running sums of the
block tails, by the same rule one level up, carry a run over block borders, and each cell
reads the row that ends its run. Every cell is a plain sum of its own entries (no difference
of cumulative sums). Dropped points sort last with weight 0; no boolean indexing, no branch
on tensor values. The plan depends only on the calibration: the eager formulation keeps it
per calibration (``GeometryCache``) and sums the cells as one sparse CSR x dense product
(``admap.modeling.kernels``); the export formulation (``exportable=True``, chosen when the
layer is built) computes the plan in the graph and sums by the blocked masked matmuls.

The deploy graphs go further: the geometry graph gives the cell of every entry
(:meth:`LSSTransform.cell_index`), the runtimes make a pair plan of it once per calibration
(:mod:`admap.structures.cell_plan`) and the main graph takes that plan as inputs
(:func:`pool_planned`): it gathers only the weights of entries inside the grid, sums each
(camera, cell) pair with one matrix product per camera and each hit cell from its pairs.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import nn

from admap.modeling.camera.depthnet import DepthNet
from admap.modeling.camera.geometry import camera_vector, create_frustum, frustum_to_lidar, split_rt
from admap.modeling.camera.geometry_cache import GeometryCache, calibration_key
from admap.modeling.kernels import csr_cell_sums

__all__ = [
    "POOL_BLOCK",
    "CellPlan",
    "LSSTransform",
    "bev_pool_sum",
    "cell_plan",
    "flat_cell_index",
    "grid_params",
    "pool_cells",
    "pool_planned",
    "voxel_cells",
]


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


POOL_BLOCK = 16


class CellPlan(NamedTuple):
    """How the frustum entries sum into BEV cells; depends only on the geometry.

    The R entries (padded with at least one empty entry to a multiple of ``POOL_BLOCK``) are
    sorted by cell. ``order`` is the entry each sorted row takes its weight from, ``source``
    the feature row it takes, ``keep`` is 0 for rows outside the grid and padding.
    ``levels`` holds, per level of the blocked segmented sum, the (blocks, T, T) mask of
    same-cell rows at or before each row (a lower-triangular block) and the (blocks, T, 1) mask
    of rows continuing the run that ended the block before; ``ends`` the sorted row
    holding each cell's in-block sum (an empty row for empty cells) and ``carry`` the block
    whose running sum the cell adds (0: none). ``crow`` (eager plans only) holds the CSR row
    offsets of the sorted rows, one row per cell (the dropped rows come after the last).
    """

    order: torch.Tensor
    source: torch.Tensor
    keep: torch.Tensor
    levels: tuple[tuple[torch.Tensor, torch.Tensor], ...]
    ends: torch.Tensor
    carry: torch.Tensor
    crow: torch.Tensor | None = None


def _level_masks(keys: torch.Tensor, block: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Masks of one level over sorted (blocks, T) keys, and the keys of the block tails."""
    tril = torch.ones(block, block, dtype=torch.bool, device=keys.device).tril()
    same = (keys.unsqueeze(-1) == keys.unsqueeze(-2)) & tril
    tails = keys[:, -1]
    before = torch.cat((tails.new_full((1,), -1), tails[:-1]))
    cont = (keys == before.unsqueeze(-1)).unsqueeze(-1)
    return same.to(torch.float32), cont.to(torch.float32), tails


def cell_plan(index: torch.Tensor, source: torch.Tensor, rows: int,
              block: int = POOL_BLOCK, csr: bool = False) -> CellPlan:
    """``CellPlan`` of entries with cell ``index`` (E,) in ``[0, rows]`` (``rows``: dropped)
    whose features are rows ``source`` (E,) of the feature table.

    Shapes depend only on E and ``block``: no boolean indexing, no branch on values.
    ``csr`` adds the CSR row offsets the eager formulation sums with (a ``searchsorted``,
    which export does not need).
    """
    e = index.shape[0]
    r = (e // block + 1) * block
    pad = r - e
    key = torch.cat((index, index.new_full((pad,), rows)))
    key, order = torch.sort(key)
    keep = (key < rows).to(torch.float32)
    src = torch.cat((source, source.new_zeros(pad))).index_select(0, order)
    order = torch.where(order < e, order, torch.zeros_like(order))
    pos = torch.arange(r, device=index.device)
    last = torch.cat((key[1:] != key[:-1], key.new_ones(1, dtype=torch.bool)))
    target = torch.where(last & (key < rows), key, torch.full_like(key, rows))
    ends = torch.full((rows + 1,), r - 1, dtype=torch.long, device=index.device)
    ends = ends.scatter(0, target, pos)[:rows]

    levels = []
    keys = key.view(-1, block)
    same, cont, tails = _level_masks(keys, block)
    levels.append((same, cont))
    block_of = torch.arange(keys.shape[0], device=index.device).repeat_interleave(block)
    carry = torch.where(cont.reshape(-1) > 0, block_of, torch.zeros_like(block_of)).index_select(0, ends)
    while tails.shape[0] > 1:
        n = tails.shape[0]
        up = -(-n // block) * block
        keys = torch.cat((tails, tails.new_full((up - n,), rows + 1))).view(-1, block)
        same, cont, tails = _level_masks(keys, block)
        levels.append((same, cont))
    # one CSR row per cell; the dropped rows sort last, after the last offset
    crow = torch.searchsorted(key, torch.arange(rows + 1, device=key.device), out_int32=True) if csr else None
    # int32 gather indices: half the bytes of int64 ones
    return CellPlan(order.int(), src.int(), keep, tuple(levels), ends.int(), carry.int(), crow)


def _running_sums(x: torch.Tensor, levels) -> torch.Tensor:
    """Inclusive running sum over each run of equal keys of (n, C) rows, from the masks of
    ``levels`` (the first for these rows, the rest for their block tails)."""
    same, cont = levels[0]
    n, c = x.shape
    blocks, t = same.shape[:2]
    x = torch.cat((x, x.new_zeros(blocks * t - n, c))).view(blocks, t, c)
    sums = torch.matmul(same.to(x.dtype), x)
    if len(levels) > 1:
        sums = sums + cont.to(x.dtype) * _carried(sums.view(blocks * t, c)[t - 1::t], levels[1:]).unsqueeze(1)
    return sums.view(blocks * t, c)[:n]


def _carried(tails: torch.Tensor, levels) -> torch.Tensor:
    """Per block, the running sum up to the end of the block before it (zero for the first)."""
    before = _running_sums(tails, levels)
    return torch.cat((before.new_zeros(1, before.shape[1]), before[:-1]))


def pool_cells(weights: torch.Tensor, table: torch.Tensor, plan: CellPlan) -> torch.Tensor:
    """Cell sums (rows, C) of ``weights[e] * table[source[e]]`` over the entries e of each
    cell: exact (each cell is a plain sum of its own entries, in sorted order, blocked by
    ``POOL_BLOCK``) and parallel (gathers, elementwise ops and batched matmuls).

    Within a block of sorted rows a (T, T) mask times the block's rows gives every row its
    running sum; the running sums of the block tails, by the same rule one level up, carry
    a run across block borders. A cell then reads its last row plus the carry.

    A plan with CSR offsets (the eager formulation's) is summed as one sparse x dense product
    instead (``admap.modeling.kernels.csr_cell_sums``), each cell again a plain sum of its
    own entries, where no gradient is needed (torch's CSR backward drops duplicate entries,
    as in the same pixel and cell twice, so training takes the blocked sums)."""
    if plan.crow is not None and not (weights.requires_grad or table.requires_grad):
        nnz = int(plan.crow[-1])
        values = weights.index_select(0, plan.order[:nnz])
        return csr_cell_sums(values, plan.source[:nnz], plan.crow, table)
    same, _cont = plan.levels[0]
    blocks, t = same.shape[:2]
    c = table.shape[1]
    w = weights.index_select(0, plan.order) * plan.keep.to(weights.dtype)
    rows = table.index_select(0, plan.source).view(blocks, t, c)
    sums = torch.matmul(same.to(table.dtype) * w.view(blocks, 1, t), rows).view(blocks * t, c)
    out = sums.index_select(0, plan.ends)
    if len(plan.levels) > 1:
        out = out + _carried(sums[t - 1::t], plan.levels[1:]).index_select(0, plan.carry)
    return out


def pool_planned(depth: torch.Tensor, context: torch.Tensor, pair_entry: torch.Tensor,
                 cell_pairs: torch.Tensor, cell_slot: torch.Tensor, grid: tuple[int, int, int]) -> torch.Tensor:
    """Cell sums (1, nz * C, ny, nx) of ``depth * context`` by a pair plan
    (:mod:`admap.structures.cell_plan`): depth (N, D, fH, fW), context (N, C, fH, fW),
    ``pair_entry`` (N, P, fH * fW), ``cell_pairs`` (K, J), ``cell_slot`` (nz, ny * nx),
    ``grid`` (nx, ny, nz).

    Pair weights ``W`` (N, P, hw) are gathered from the depth weights (index E: a zero),
    ``W @ context^T`` gives every pair's feature (a plain sum over its pixels), each hit cell
    sums its pairs (index N * P: a zero row) and each BEV cell reads its hit cell (index K:
    a zero row). Gathers and one batched matmul: no scatter, static ranks. The BEV comes out
    of the last gather channels-last and is turned to channels-first by one 4-D
    ``(0, 3, 1, 2)`` transpose, the form ONNX Runtime folds into the layout change of the
    convolution that reads it."""
    n, p, hw = pair_entry.shape
    c = context.shape[1]
    nx, ny, nz = grid
    weights = torch.cat((depth.reshape(-1), depth.new_zeros(1)))
    w = weights.index_select(0, pair_entry.reshape(-1)).view(n, p, hw)
    pairs = torch.matmul(w, context.reshape(n, c, hw).transpose(1, 2)).reshape(n * p, c)
    pairs = torch.cat((pairs, pairs.new_zeros(1, c)))
    k, j = cell_pairs.shape
    cells = pairs.index_select(0, cell_pairs.reshape(-1)).view(k, j, c).sum(1)
    cells = torch.cat((cells, cells.new_zeros(1, c)))
    bev = cells.index_select(0, cell_slot.reshape(-1)).view(nz, ny, nx, c).permute(0, 3, 1, 2)
    return bev if nz == 1 else bev.reshape(1, nz * c, ny, nx)


def bev_pool_sum(feats: torch.Tensor, geom: torch.Tensor, dx: torch.Tensor, bx: torch.Tensor,
                 grid: tuple[int, int, int]) -> torch.Tensor:
    """Sum-pool point features into a BEV grid.

    feats (B, P, C), geom (B, P, 3) lidar xyz; grid = (nx, ny, nz). Returns
    (B, nz, ny, nx, C). Points outside the grid are dropped; duplicates accumulate.
    """
    b, p, c = feats.shape
    nx, ny, nz = grid
    rows = b * nz * ny * nx
    cells, kept = voxel_cells(geom, dx, bx, grid)
    index = flat_cell_index(cells, kept, grid).reshape(-1)
    plan = cell_plan(index, torch.arange(b * p, device=feats.device), rows)
    out = pool_cells(feats.new_ones(b * p), feats.reshape(b * p, c), plan)
    return out.view(b, nz, ny, nx, c)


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

    ``exportable`` picks where the geometry comes from (see the module docstring): computed
    in every call (export, tracing), or kept per calibration in ``geometry_cache`` (eager).
    The returned ``geom`` may be the cached tensor: read it, do not write it.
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
        self.geometry_cache = GeometryCache()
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
        self._check_sizes(image_hw, feat_hw)
        return create_frustum((int(image_hw[0]), int(image_hw[1])), feat_hw, self.dbound, device=device)

    def _check_sizes(self, image_hw: tuple[int, int], feat_hw: tuple[int, int]) -> None:
        ih = int(image_hw[0])
        if ih // self.feat_down_sample != feat_hw[0]:
            raise ValueError(f"image height {ih} // {self.feat_down_sample} != feature height {feat_hw[0]}")

    def get_cam_feats(self, images: torch.Tensor, mlp_input: torch.Tensor):
        """Depth softmax (B*N, D, fH, fW) and context (B*N, C, fH, fW) from DepthNet."""
        b, n, _, fh, fw = images.shape
        out = self.depth_net(images.reshape(b * n, -1, fh, fw), mlp_input)
        return out[:, :self.D].softmax(dim=1), out[:, self.D:self.D + self.C]

    def geometry(self, camera2ego: torch.Tensor, camera_intrinsics: torch.Tensor,
                 img_aug_matrix: torch.Tensor, lidar2ego: torch.Tensor, image_hw: tuple[int, int],
                 feat_hw: tuple[int, int], dtype: torch.dtype) -> tuple[torch.Tensor, CellPlan]:
        """Lidar-frame frustum points (B, N, D, fH, fW, 3) and their ``CellPlan``.

        Calibration only: the eager formulation keeps them per calibration
        (``GeometryCache``), the export formulation computes them in the graph.
        """
        if self.exportable:
            return self._geometry(camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego,
                                  image_hw, feat_hw, dtype)
        key = calibration_key(camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego,
                              tuple(image_hw), tuple(feat_hw), str(dtype), self.dx, self.bx)
        return self.geometry_cache.get(key, lambda: self._geometry(
            camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, image_hw, feat_hw, dtype))

    def cell_index(self, camera2ego: torch.Tensor, camera_intrinsics: torch.Tensor,
                   img_aug_matrix: torch.Tensor, lidar2ego: torch.Tensor, image_hw: tuple[int, int],
                   feat_hw: tuple[int, int], dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(B * N * D * fH * fW,) flat cell of every frustum entry, B * nz * ny * nx outside
        the grid: what the deploy geometry graph computes once per calibration."""
        return self._flat_cells(self._frustum_points(camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego,
                                                     image_hw, feat_hw, dtype))

    def _frustum_points(self, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, image_hw, feat_hw, dtype):
        frustum = self.frustum(image_hw, feat_hw, camera2ego.device).to(dtype)
        return frustum_to_lidar(frustum, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego)

    def _flat_cells(self, geom: torch.Tensor) -> torch.Tensor:
        cells, kept = voxel_cells(geom.reshape(geom.shape[0], -1, 3), self.dx, self.bx, self.grid)
        return flat_cell_index(cells, kept, self.grid).reshape(-1)

    def _geometry(self, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, image_hw,
                  feat_hw, dtype):
        b = camera2ego.shape[0]
        fh, fw = feat_hw
        geom = self._frustum_points(camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, image_hw, feat_hw, dtype)
        index = self._flat_cells(geom)
        # entry (b, n, d, y, x) takes the context row of pixel (b, n, y, x)
        entry = torch.arange(index.shape[0], device=index.device)
        hw = fh * fw
        source = entry // (self.D * hw) * hw + entry % hw
        nx, ny, nz = self.grid
        return geom, cell_plan(index, source, b * nz * ny * nx, csr=not self.exportable)

    def pool(self, depth: torch.Tensor, context: torch.Tensor, plan: CellPlan, batch: int) -> torch.Tensor:
        """Cell sums of the frustum features, channels first: (B * nz, C, ny, nx).

        The frustum feature of (pixel, bin) is depth * context, so the sum is taken from
        the depth softmax (B*N, D, fH, fW) and the context (B*N, C, fH, fW) without forming
        the (entries, C) features. The channels move first as an NHWC -> NCHW permute, which
        runtimes run faster than the 5-D permute of the official layout.
        """
        nx, ny, nz = self.grid
        pooled = pool_cells(depth.reshape(-1), context.permute(0, 2, 3, 1).reshape(-1, self.C), plan)
        return pooled.view(batch * nz, ny, nx, self.C).permute(0, 3, 1, 2)

    def forward(self, images: torch.Tensor, camera2ego: torch.Tensor,
                camera_intrinsics: torch.Tensor, img_aug_matrix: torch.Tensor,
                lidar2ego: torch.Tensor, image_hw: tuple[int, int],
                plan_inputs: Sequence[torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """``plan_inputs``: the deploy graph's plan inputs (``pair_entry``, ``cell_pairs``,
        ``cell_slot`` of :func:`pool_planned`, batch 1); ``geom`` is then None (the
        geometry graph has it)."""
        b, n, _, fh, fw = images.shape
        self._check_sizes(image_hw, (fh, fw))
        geom = plan = None
        if plan_inputs is None:
            geom, plan = self.geometry(camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego,
                                       image_hw, (fh, fw), images.dtype)
        post_rot, post_trans = split_rt(img_aug_matrix)
        mlp_input = camera_vector(camera2ego, camera_intrinsics, post_rot, post_trans)
        depth, context = self.get_cam_feats(images, mlp_input)

        nx, ny, nz = self.grid
        if plan_inputs is None:
            bev_pooled = self.pool(depth, context, plan, b).reshape(b, nz * self.C, ny, nx)
        else:
            bev_pooled = pool_planned(depth, context, *plan_inputs, self.grid)
        return dict(bev=self.downsample(bev_pooled), depth=depth.view(b, n, self.D, fh, fw),
                    mlp_input=mlp_input, geom=geom, bev_pooled=bev_pooled)
