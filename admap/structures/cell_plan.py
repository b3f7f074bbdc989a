"""The LSS cell plan: which frustum entries sum into which BEV cell, from the cell of each entry.

The plan depends only on the calibration (through the cell of every frustum entry), so the
runtimes make it once per calibration (:mod:`admap.deploy.geometry`) and feed it to the graph,
which then sums only the entries inside the grid, into only the cells they hit.

Entries are ordered like the frustum, (camera, depth bin, feature row, feature column); entry
``e`` of camera ``n`` weighs the context of pixel ``e % hw`` of that camera. A *pair* is a
(camera, cell) with at least one kept entry (cell < ``rows``) and at most one entry per pixel
(a pixel with two bins in one cell makes a second pair). The graph takes

* ``lss_pair_entry`` (N, P, hw): the entry of each (camera, pair, pixel), ``E`` for none:
  gathered from the depth weights (a zero appended), the pair x pixel weights ``W``;
* ``W @ context`` per camera: each pair's feature, a plain sum over its pixels (exact zeros
  elsewhere) at the GEMM rate;
* ``lss_cell_pairs`` (K, J): the pairs (flat over cameras, ``N * P`` for none) of each of the
  K hit cells, summed;
* ``lss_cell_slot`` (nz, ny * nx): the row of each BEV cell among the hit cells, K for empty.

So each cell is a plain sum of its own entries, the same sum as any other order up to float32
rounding, and every plan shape comes from a plan tensor. Making the plan is integer work only:
exact and deterministic.
"""
from __future__ import annotations

import numpy as np

from admap.config.presets import ADMapConfig
from admap.structures.specs import TensorSpec, input_specs

__all__ = ["GEOMETRY_INPUTS", "GEOMETRY_OUTPUT", "MIN_PLAN_DIM", "PLAN_INPUTS", "geometry_specs", "plan_cells",
           "plan_from_layout", "plan_layout", "plan_specs"]

PLAN_INPUTS = ("lss_pair_entry", "lss_cell_pairs", "lss_cell_slot")
# the calibration inputs the plan depends on: the geometry graph's inputs, the cache's key
GEOMETRY_INPUTS = ("camera2ego", "camera_intrinsics", "img_aug_matrix", "lidar2ego")
GEOMETRY_OUTPUT = "lss_cell_index"
# every dynamic plan dimension is at least this (padding), so that no export specialises on 1
MIN_PLAN_DIM = 2


def plan_layout(cfg: ADMapConfig) -> dict:
    """The sizes a plan of ``cfg``'s LSS depends on: BEV grid (nx, ny, nz), cameras, depth
    bins, feature pixels per camera (the manifest's ``geometry.plan``), by the LSS's own rules."""
    grid = [int((cfg.pc_range[i + 3] - cfg.pc_range[i]) / cfg.lss_voxel_size[i]) for i in range(3)]
    bins = int((cfg.dbound[1] - cfg.dbound[0]) / cfg.dbound[2])
    fh, fw = (s // cfg.feat_down_sample for s in cfg.image_size)
    return {"grid": grid, "num_cams": cfg.num_cams, "depth_bins": bins, "pixels": fh * fw}


def geometry_specs(cfg: ADMapConfig) -> tuple[list[TensorSpec], list[TensorSpec]]:
    """Inputs and output of the geometry graph: the calibration -> the cell of every entry."""
    lay = plan_layout(cfg)
    entries = lay["num_cams"] * lay["depth_bins"] * lay["pixels"]
    inputs = [s for s in input_specs(cfg) if s.name in GEOMETRY_INPUTS]
    out = TensorSpec(GEOMETRY_OUTPUT, (entries,), "int64",
                     "flat BEV cell (z * ny + y) * nx + x of every frustum entry (camera, depth bin, feature "
                     "row, feature column); nx * ny * nz outside the grid")
    return inputs, [out]


def plan_specs(cfg: ADMapConfig) -> list[TensorSpec]:
    """Specs of the plan inputs of ``cfg``'s graph."""
    lay = plan_layout(cfg)
    nx, ny, nz = lay["grid"]
    how = f"LSS cell plan (admap.structures.cell_plan.plan_cells of the geometry graph's {GEOMETRY_OUTPUT})"
    return [
        TensorSpec("lss_pair_entry", (lay["num_cams"], "plan_pairs", lay["pixels"]), "int32",
                   f"{how}: the frustum entry of each camera, pair and pixel"),
        TensorSpec("lss_cell_pairs", ("plan_cells", "plan_pairs_per_cell"), "int32",
                   f"{how}: the pairs of each hit cell"),
        TensorSpec("lss_cell_slot", (nz, ny * nx), "int32", f"{how}: the row of each BEV cell among the hit cells"),
    ]


def plan_from_layout(index: np.ndarray, layout: dict) -> dict[str, np.ndarray]:
    """:func:`plan_cells` with the sizes of a manifest's ``geometry.plan``."""
    return plan_cells(index, tuple(layout["grid"]), layout["num_cams"], layout["depth_bins"], layout["pixels"])


def plan_cells(index: np.ndarray, grid: tuple[int, int, int], num_cams: int, depth_bins: int,
               pixels: int) -> dict[str, np.ndarray]:
    """The plan inputs (see the module docstring) of entries whose cells are ``index`` (E,)
    with E = ``num_cams * depth_bins * pixels``: a flat cell ``(z * ny + y) * nx + x``, or
    ``nx * ny * nz`` for an entry outside the grid. Padding keeps every dynamic dimension
    at least :data:`MIN_PLAN_DIM` (padding pairs weigh nothing, padding cells no BEV cell reads)."""
    nx, ny, nz = grid
    rows = nx * ny * nz
    index = np.asarray(index).reshape(-1)
    if index.dtype.kind not in "iu":
        raise TypeError(f"{GEOMETRY_OUTPUT}: expected integer cells, got {index.dtype}")
    per_cam = depth_bins * pixels
    total = num_cams * per_cam
    if index.size != total:
        raise ValueError(f"{GEOMETRY_OUTPUT}: expected {total} entries "
                         f"({num_cams} cameras x {depth_bins} bins x {pixels} pixels), got {index.size}")
    if index.min() < 0 or index.max() > rows:
        raise ValueError(f"{GEOMETRY_OUTPUT}: cells must lie in [0, {rows}], got [{index.min()}, {index.max()}]")
    entry = np.flatnonzero(index < rows)
    cam, pixel, cell = entry // per_cam, entry % pixels, index[entry].astype(np.int64)
    # rank of an entry among those of its (camera, cell, pixel): 0 unless a pixel repeats a cell
    key = (cam * (rows + 1) + cell) * pixels + pixel
    order = np.argsort(key, kind="stable")
    entry, cam, pixel, cell, key = entry[order], cam[order], pixel[order], cell[order], key[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    rank = np.arange(key.size) - np.repeat(start, np.diff(np.r_[start, key.size]))
    repeats = int(rank.max(initial=0)) + 1
    pairs, pair_of = np.unique((cam * (rows + 1) + cell) * repeats + rank, return_inverse=True)
    pair_cam = pairs // ((rows + 1) * repeats)
    pair_cell = pairs // repeats % (rows + 1)
    width = max(MIN_PLAN_DIM, int(np.bincount(pair_cam, minlength=num_cams).max(initial=0)))
    local = np.arange(pairs.size) - np.searchsorted(pair_cam, pair_cam)
    pair_entry = np.full((num_cams, width, pixels), total, np.int32)
    pair_entry[cam, local[pair_of], pixel] = entry
    flat_pair = pair_cam * width + local
    # the pairs of each hit cell, in camera order; pair N * P is the zero row
    by_cell = np.lexsort((flat_pair, pair_cell))
    cells, first, per_cell = np.unique(pair_cell[by_cell], return_index=True, return_counts=True)
    shape = (max(MIN_PLAN_DIM, cells.size), max(MIN_PLAN_DIM, int(per_cell.max(initial=0))))
    cell_pairs = np.full(shape, num_cams * width, np.int32)
    cell_pairs[np.repeat(np.arange(cells.size), per_cell), np.arange(by_cell.size) - np.repeat(first, per_cell)] = \
        flat_pair[by_cell]
    # row K of the cell table is zero: the empty cells read it
    cell_slot = np.full(rows, shape[0], np.int32)
    cell_slot[cells] = np.arange(cells.size)
    return {"lss_pair_entry": pair_entry, "lss_cell_pairs": cell_pairs, "lss_cell_slot": cell_slot.reshape(nz, ny * nx)}
