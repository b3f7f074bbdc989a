"""Hard voxelization with the semantics of the official mmdet3d ``Voxelization`` op.

Rules (identical to the official CUDA kernel and the intended CPU kernel):

* voxel coordinate ``c = floor((p - range_min) / voxel_size)`` per axis in float32;
  a point is dropped when any ``c`` lies outside ``[0, grid)`` with
  ``grid = round((range_max - range_min) / voxel_size)``;
* a point with any non-finite value (NaN/inf in any channel) is dropped as well. NaN or
  inf coordinates never land in the range anyway; a non-finite feature would poison the
  mean of its voxel, and rejecting it would need a data-dependent branch that an exported
  graph cannot hold;
* voxels are numbered by the first point that lands in them (input order), only the first
  ``max_voxels`` voxels are kept, and a kept voxel keeps its first ``max_num_points``
  points in input order; the remaining slots are zero;
* coordinates are returned as (x, y, z) voxel indices; voxels come in first-appearance
  order (the official output) or, with ``order="grid"``, the same voxels in (x, y, z) grid
  order, the site order the sparse encoder works in.

Two formulations of the same rules, chosen by the caller (``exportable``, which
``Voxelization`` takes when it is built), never from the tracing state:

* export (``exportable=True``): one sort of the linear voxel keys, then cumsums, gathers and
  ``max_num_points`` min-reductions that pick each voxel's first points: no Python loop over
  points or voxels, no branch on tensor values, so it exports into one ONNX graph whose voxel
  count is data dependent (``NonZero``). It holds on any ONNX runtime: the order of tied keys
  out of the sort does not matter, and every integer stays below 2**31 (linear keys below the
  grid size, positions below the point count), so runtimes that compute int64 in 32 bits
  (OpenVINO CPU) give the same voxels. Plain torch ops, so it runs in eager mode too;
* eager (``exportable=False``): a shorter path in fewer passes (see ``_SortedVoxels``),
  used while the linear keys are exact in float32; larger grids take the export path with a
  native stable sort.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn


def grid_size(point_cloud_range: Sequence[float], voxel_size: Sequence[float]) -> list[int]:
    """Voxel grid size per axis, rounded in float32 as the official op does."""
    rng = np.asarray(point_cloud_range, dtype=np.float32)
    vs = np.asarray(voxel_size, dtype=np.float32)
    return [int(v) for v in np.round((rng[3:] - rng[:3]) / vs)]


def _export_keys(points: Tensor, dims: Sequence[int], voxel_size: Sequence[float],
                 point_cloud_range: Sequence[float]) -> tuple[Tensor, Tensor]:
    """Int64 linear keys ``(x * gy + y) * gz + z`` of the points' cells and the mask of kept
    points (cell inside the grid, every channel finite), for the export formulation.

    Each axis is one 1-D column with scalar constants, which ONNX Runtime runs on its fast
    elementwise paths (broadcasting over an (N, 3) block ran slower). The cells are the
    official ``floor((p - min) / size)`` in float32; ``0 <= c <= d - 1`` is false for NaN,
    and ``x - x == 0`` tests finiteness. Keys of dropped points are meaningless and must be
    ignored.
    """
    vs = np.asarray(voxel_size, dtype=np.float32)
    lo = np.asarray(point_cloud_range[:3], dtype=np.float32)
    key = keep = None
    for axis in range(3):
        cell = torch.floor((points[:, axis] - float(lo[axis])) / float(vs[axis]))
        inside = (cell >= 0) & (cell <= dims[axis] - 1)
        cell = torch.where(inside, cell, torch.zeros_like(cell)).long()
        keep = inside if keep is None else keep & inside
        key = cell if key is None else key * dims[axis] + cell
    for axis in range(3, points.shape[1]):
        f = points[:, axis]
        keep = keep & ((f - f) == 0)
    return key, keep


def hard_voxelize(points: Tensor, voxel_size: Sequence[float],
                  point_cloud_range: Sequence[float], max_num_points: int,
                  max_voxels: int, order: str = "appearance", *,
                  exportable: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """Group points into voxels with the official first-appearance rules.

    Args:
        points: (N, C) float32, the first three channels are x, y, z.
        order: ``"appearance"`` (official) or ``"grid"``: the same voxels sorted by (x, y, z).
        exportable: take the export formulation (see the module docstring).
    Returns:
        voxels (M, max_num_points, C) zero padded, coors (M, 3) int64 (x, y, z),
        num_points (M,) int64; M = min(occupied voxels, max_voxels).
    """
    points, eager = _prepare(points, voxel_size, point_cloud_range, order, exportable)
    if eager:
        return _hard_voxelize_eager(points, voxel_size, point_cloud_range, max_num_points,
                                    max_voxels, order)
    _gx, gy, gz = dims = grid_size(point_cloud_range, voxel_size)
    key, keep = _export_keys(points, dims, voxel_size, point_cloud_range)

    idx = torch.nonzero(keep)[:, 0]
    key = key.index_select(0, idx)
    skey, spos = torch.sort(key) if exportable else torch.sort(key.to(torch.int32), stable=True)
    skey = skey.long()
    is_start = skey != torch.cat([skey.new_full((1,), -1), skey])[:-1]
    is_end = torch.cat([is_start[1:], is_start.new_ones(1)])
    starts = torch.nonzero(is_start)[:, 0]
    sizes = torch.nonzero(is_end)[:, 0] - starts + 1
    slots = _run_slots(spos, is_start, starts, sizes, max_num_points, exportable)

    first = slots[:, 0]
    is_first = torch.zeros_like(spos, dtype=torch.bool).index_fill(0, first, 1)
    rank = (torch.cumsum(is_first, 0) - 1).index_select(0, first)
    kept = _first_runs(rank, max_voxels, order)

    slots = slots.index_select(0, kept)
    num_points = torch.clamp(sizes.index_select(0, kept), max=max_num_points)
    used = slots < idx.shape[0]
    src = idx.index_select(0, slots.clamp(max=idx.shape[0] - 1).reshape(-1)).reshape(slots.shape)
    src = torch.where(used, src, torch.full_like(src, points.shape[0]))
    padded = torch.cat([points, points.new_zeros(1, points.shape[1])])
    voxels = padded.index_select(0, src.reshape(-1)).reshape(*src.shape, points.shape[1])

    vkey = skey.index_select(0, starts.index_select(0, kept))
    return voxels, _key_coords(vkey, gy, gz), num_points


def _run_slots(spos: Tensor, is_start: Tensor, starts: Tensor, sizes: Tensor, max_num_points: int,
               exportable: bool) -> Tensor:
    """(M, max_num_points) positions (among the kept points, i.e. in input order) of the first
    points of each run of equal sorted keys, ascending; ``len(spos)`` marks an empty slot.

    After a stable sort these are the leading entries of each run. The export formulation
    must not rely on the order of ties (OpenVINO's TopK, for one, does not keep it), nor pack
    key and position into one integer (that needs more than 32 bits): it takes the smallest
    remaining position of every run, ``max_num_points`` times, by ``ScatterElements``
    min-reductions over values below the point count.
    """
    n = spos.shape[0]
    if not exportable:
        slot = starts[:, None] + torch.arange(max_num_points, device=spos.device)
        used = slot < (starts + sizes)[:, None]
        pos = spos.index_select(0, slot.clamp(max=n - 1).reshape(-1)).reshape(slot.shape)
        return torch.where(used, pos, torch.full_like(pos, n))
    run = torch.cumsum(is_start.long(), 0) - 1
    empty = torch.full_like(starts, n)
    remaining, cols = spos, []
    for _ in range(max_num_points):
        smallest = empty.scatter_reduce(0, run, remaining, "amin", include_self=True)
        cols.append(smallest)
        remaining = torch.where(remaining == smallest.index_select(0, run), torch.full_like(remaining, n), remaining)
    return torch.stack(cols, 1)


class _SortedVoxels:
    """The front half of the eager formulation of hard voxelization: kept points sorted by
    voxel key, ties in input order.

    ``src`` the point index of each sorted point; ``keys``/``starts``/``sizes`` the runs
    of equal int32 keys (one per occupied voxel, in grid order).
    """

    def __init__(self, points: Tensor, voxel_size: Sequence[float],
                 point_cloud_range: Sequence[float]):
        dims = grid_size(point_cloud_range, voxel_size)
        self.gy, self.gz = dims[1], dims[2]
        self.num_points = points.shape[0]
        key, keep = _eager_keys(points, dims, voxel_size, point_cloud_range)
        idx = torch.nonzero(keep)[:, 0]
        skey, spos = torch.sort(key.index_select(0, idx).to(torch.int32), stable=True)
        self.src = idx.index_select(0, spos)
        self.keys, self.sizes = torch.unique_consecutive(skey, return_counts=True)
        self.starts = torch.cumsum(self.sizes, 0) - self.sizes

    def kept_runs(self, max_voxels: int, order: str) -> Tensor | None:
        """Runs of the first ``max_voxels`` voxels by first appearance, in ``order``; None
        when that is every run in grid order. The appearance rank of a run is the number of
        runs whose first point comes earlier in the input."""
        m = self.starts.shape[0]
        if order == "grid" and m <= max_voxels:
            return None
        first = self.src.index_select(0, self.starts)
        seen = torch.zeros(self.num_points, dtype=torch.bool, device=first.device).index_fill_(0, first, True)
        return _first_runs((torch.cumsum(seen, 0) - 1).index_select(0, first), max_voxels, order)

    def coords(self, runs: Tensor | None) -> Tensor:
        """(M, 3) int64 (x, y, z) of the given runs (all when None)."""
        keys = self.keys if runs is None else self.keys.index_select(0, runs)
        return _key_coords(keys, self.gy, self.gz).long()


def _eager_keys(points: Tensor, dims: Sequence[int], voxel_size: Sequence[float],
                point_cloud_range: Sequence[float]) -> tuple[Tensor, Tensor]:
    """Float32 linear keys ``(x * gy + y) * gz + z`` of the points' cells and the mask of
    kept points, in few passes over strided columns (no transpose).

    The cells are the official ``floor((p - min) / size)`` in float32; the keys are exact
    (integers below 2**24). A point's error term sums ``(c - clamp(c, 0, d - 1))**2`` over
    the axes, 0 exactly when every cell is inside the grid, and ``0 * f`` over the feature
    channels, NaN for a NaN or infinite feature: it is kept when the error is 0 (NaN and inf
    cells make it NaN or inf too).
    """
    vs = np.asarray(voxel_size, dtype=np.float32)
    lo = np.asarray(point_cloud_range[:3], dtype=np.float32)
    key = err = None
    for axis in range(3):
        cell = points[:, axis].sub(float(lo[axis])).div_(float(vs[axis])).floor_()
        off = cell.clamp(0, dims[axis] - 1).sub_(cell)
        err = off.mul_(off) if err is None else err.addcmul_(off, off)
        key = cell if key is None else torch.add(cell, key, alpha=dims[axis], out=key)
    for axis in range(3, points.shape[1]):
        err.add_(points[:, axis], alpha=0)
    return key, err == 0


def _hard_voxelize_eager(points: Tensor, voxel_size: Sequence[float],
                         point_cloud_range: Sequence[float], max_num_points: int,
                         max_voxels: int, order: str) -> tuple[Tensor, Tensor, Tensor]:
    """``hard_voxelize``, eager formulation: the same float32 cells and rules in fewer, faster
    passes (``_SortedVoxels``); the voxel slots are filled by one gather + ``index_copy_``
    of the used slots only."""
    sv = _SortedVoxels(points, voxel_size, point_cloud_range)
    runs = sv.kept_runs(max_voxels, order)
    kstart, sizes = (sv.starts, sv.sizes) if runs is None else \
        (sv.starts.index_select(0, runs), sv.sizes.index_select(0, runs))
    m, c, dev = kstart.shape[0], points.shape[1], points.device
    num_points = torch.clamp(sizes, max=max_num_points)
    used = (torch.arange(max_num_points, device=dev) < num_points[:, None]).reshape(-1)
    slots = torch.nonzero(used)[:, 0]
    src = sv.src.index_select(0, _slot_to_sorted(slots, kstart, max_num_points))
    voxels = points.new_zeros(m * max_num_points, c)
    voxels.index_copy_(0, slots, points.index_select(0, src))
    return voxels.reshape(m, max_num_points, c), sv.coords(runs), num_points


def _voxel_means_eager(points: Tensor, voxel_size: Sequence[float],
                       point_cloud_range: Sequence[float], max_num_points: int,
                       max_voxels: int, order: str) -> tuple[Tensor, Tensor, Tensor]:
    """``hard_voxelize`` + ``voxel_mean``, eager formulation, without the padded voxels: one
    ``embedding_bag`` gathers and sums the points of every voxel. Its bags alternate
    between the first ``max_num_points`` sorted points of a run and the rest of the run
    (summed, then dropped); each bag is summed in input order."""
    sv = _SortedVoxels(points, voxel_size, point_cloud_range)
    num_points = torch.clamp(sv.sizes, max=max_num_points)
    bounds = torch.stack([sv.starts, sv.starts + num_points], 1).reshape(-1)
    offsets = torch.cat([bounds, bounds.new_full((1,), sv.src.shape[0])])
    sums = F.embedding_bag(sv.src, points, offsets, mode="sum", include_last_offset=True)[::2]
    runs = sv.kept_runs(max_voxels, order)
    if runs is not None:
        sums, num_points = sums.index_select(0, runs), num_points.index_select(0, runs)
    return sums / num_points.to(points.dtype)[:, None], sv.coords(runs), num_points


def hard_voxelize_mean(points: Tensor, voxel_size: Sequence[float],
                       point_cloud_range: Sequence[float], max_num_points: int,
                       max_voxels: int, order: str = "appearance", *,
                       exportable: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """Voxel means (M, C), coords (M, 3) and point counts (M,): ``hard_voxelize`` followed
    by ``voxel_mean``, fused in the eager formulation (no padded voxels are built)."""
    points, eager = _prepare(points, voxel_size, point_cloud_range, order, exportable)
    if eager:
        return _voxel_means_eager(points, voxel_size, point_cloud_range, max_num_points,
                                  max_voxels, order)
    voxels, coors, num_points = hard_voxelize(points, voxel_size, point_cloud_range,
                                              max_num_points, max_voxels, order,
                                              exportable=exportable)
    return voxel_mean(voxels, num_points), coors, num_points


def _prepare(points: Tensor, voxel_size: Sequence[float], point_cloud_range: Sequence[float],
             order: str, exportable: bool) -> tuple[Tensor, bool]:
    """Checked float32 points, and whether the eager fast path applies (the eager
    formulation, and linear keys exact in float32)."""
    if points.dim() != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, C>=3), got {tuple(points.shape)}")
    if order not in ("appearance", "grid"):
        raise ValueError(f"order must be 'appearance' or 'grid', got {order!r}")
    cells = math.prod(grid_size(point_cloud_range, voxel_size))
    if cells > 2**31:
        raise ValueError(f"a voxel grid of {cells} cells has linear keys beyond 32 bits")
    return points.float(), not exportable and cells < 2**24


def _first_runs(rank: Tensor, max_voxels: int, order: str) -> Tensor:
    """The runs (voxels) whose first-appearance ``rank`` is below ``max_voxels``: ascending,
    i.e. in grid order, or in appearance order."""
    if order == "grid":
        return torch.nonzero(rank < max_voxels)[:, 0]
    return torch.empty_like(rank).scatter(0, rank, _iota(rank))[:max_voxels]


def _key_coords(key: Tensor, gy: int, gz: int) -> Tensor:
    """(x, y, z) voxel indices of linear keys ``(x * gy + y) * gz + z``."""
    return torch.stack([torch.div(key, gy * gz, rounding_mode="floor"),
                        torch.remainder(torch.div(key, gz, rounding_mode="floor"), gy),
                        torch.remainder(key, gz)], dim=1)


def _slot_to_sorted(slots: Tensor, kstart: Tensor, max_num_points: int) -> Tensor:
    """Sorted position of each used flat slot ``v * P + s``: ``kstart[v] + s``."""
    v = torch.div(slots, max_num_points, rounding_mode="floor")
    return kstart.index_select(0, v) + (slots - v * max_num_points)


def _iota(like: Tensor) -> Tensor:
    """0, 1, ..., len(like) - 1 as int64, with the length taken from a tensor (traceable)."""
    return torch.ones_like(like, dtype=torch.long).cumsum(0) - 1


def voxel_mean(voxels: Tensor, num_points: Tensor) -> Tensor:
    """Mean of the point slots of each voxel, as ``MapTR.voxelize`` reduces them."""
    return voxels.sum(dim=1) / num_points.to(voxels.dtype).clamp(min=1)[:, None]


class Voxelization(nn.Module):
    """Hard voxelization module with the official constructor arguments.

    ``max_voxels`` is ``(train, test)`` or one int; the module picks by ``self.training``.
    ``deterministic`` is accepted for config compatibility; the result always is.
    ``exportable`` picks the formulation (see the module docstring); both give the same
    voxels.
    """

    def __init__(self, voxel_size: Sequence[float], point_cloud_range: Sequence[float],
                 max_num_points: int, max_voxels: int | Sequence[int] = 20000,
                 deterministic: bool = True, exportable: bool = False):
        super().__init__()
        self.exportable = bool(exportable)
        self.voxel_size = [float(v) for v in voxel_size]
        self.point_cloud_range = [float(v) for v in point_cloud_range]
        self.max_num_points = int(max_num_points)
        mv = (max_voxels, max_voxels) if isinstance(max_voxels, int) else tuple(max_voxels)
        self.max_voxels = (int(mv[0]), int(mv[1]))
        self.grid_size = grid_size(self.point_cloud_range, self.voxel_size)

    def forward(self, points: Tensor, mean: bool = False, order: str = "appearance") -> tuple[Tensor, Tensor, Tensor]:
        """Voxels (M, P, C) as the official op gives them, or with ``mean`` their means (M, C)
        (:meth:`means`); coords (M, 3) and counts (M,). Called as a module (not through
        :meth:`means`) by the lidar branch, so hooks and export name scopes see the voxelizer."""
        if mean:
            return self.means(points, order)
        if order != "appearance":
            raise ValueError(f"order: the official voxels come in appearance order only, got {order!r}")
        return hard_voxelize(points, self.voxel_size, self.point_cloud_range,
                             self.max_num_points, self.cap, exportable=self.exportable)

    @property
    def cap(self) -> int:
        """The voxel cap of the current mode (train or test)."""
        return self.max_voxels[0] if self.training else self.max_voxels[1]

    def means(self, points: Tensor, order: str = "appearance") -> tuple[Tensor, Tensor, Tensor]:
        """Voxel means (M, C), coords (M, 3) and counts (M,); see ``hard_voxelize_mean``."""
        return hard_voxelize_mean(points, self.voxel_size, self.point_cloud_range,
                                  self.max_num_points, self.cap, order, exportable=self.exportable)

    def extra_repr(self) -> str:
        return (f"voxel_size={self.voxel_size}, point_cloud_range={self.point_cloud_range}, "
                f"max_num_points={self.max_num_points}, max_voxels={self.max_voxels}, "
                f"exportable={self.exportable}")
