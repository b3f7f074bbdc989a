"""The LSS cell plan (admap.structures.cell_plan) and the planned pooling it feeds
(admap.modeling.camera.lss.pool_planned): every cell the plain sum of its own entries."""
import numpy as np
import pytest
import torch

from admap.modeling.camera.lss import pool_planned
from admap.structures.cell_plan import MIN_PLAN_DIM, PLAN_INPUTS, plan_cells


def _reference(index, depth, context, grid):
    """float64 cell sums of depth * context by entry, (nz, C, ny * nx)."""
    nx, ny, nz = grid
    rows = nx * ny * nz
    n, d, fh, fw = depth.shape
    c = context.shape[1]
    hw = fh * fw
    out = np.zeros((rows + 1, c))
    e = np.arange(index.size)
    weight = depth.reshape(-1).astype(np.float64)
    ctx = context.reshape(n, c, hw).transpose(0, 2, 1).astype(np.float64)
    np.add.at(out, index, weight[:, None] * ctx[e // (d * hw), e % hw])
    return out[:rows].reshape(nz, ny * nx, c).transpose(0, 2, 1)


def _pool(index, depth, context, grid):
    n, d, fh, fw = depth.shape
    plan = plan_cells(index, grid, n, d, fh * fw)
    args = [torch.from_numpy(plan[k]) for k in PLAN_INPUTS]
    nx, ny, nz = grid
    bev = pool_planned(torch.from_numpy(depth), torch.from_numpy(context), *args, grid).numpy()
    assert bev.shape == (1, nz * context.shape[1], ny, nx)  # the BEV map, z-major channels
    return plan, bev.reshape(nz, context.shape[1], ny * nx)


@pytest.mark.parametrize(("seed", "nz"), [(0, 1), (1, 1), (2, 3)])
def test_planned_sums_equal_the_float64_sums(seed, nz):
    """Entries outside the grid, a pixel whose two bins share a cell, cells seen by
    several cameras, one or several z levels: each cell equals its float64 sum to float32
    rounding."""
    rng = np.random.default_rng(seed)
    grid, n, d, fh, fw, c = (7, 5, nz), 3, 4, 2, 3, 8
    rows = grid[0] * grid[1] * grid[2]
    index = rng.integers(0, rows + 1, size=n * d * fh * fw)  # rows = outside the grid
    index[rng.random(index.size) < 0.3] = rows
    per_cam, hw = d * fh * fw, fh * fw
    index[0], index[hw] = 4, 4  # camera 0, pixel 0: bins 0 and 1 in one cell
    index[per_cam + 2] = 4  # camera 1 in that cell too
    depth = rng.random((n, d, fh, fw), dtype=np.float32)
    context = rng.standard_normal((n, c, fh, fw), dtype=np.float32)
    plan, got = _pool(index, depth, context, grid)
    ref = _reference(index, depth, context, grid)
    assert got.shape == ref.shape == (nz, c, grid[0] * grid[1])
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6)
    assert np.count_nonzero(np.abs(ref).sum(1)) == len(set(index[index < rows].tolist()))
    assert plan["lss_pair_entry"].shape[1] >= MIN_PLAN_DIM
    assert min(plan["lss_cell_pairs"].shape) >= MIN_PLAN_DIM


def test_no_entry_in_the_grid_gives_zeros():
    grid, n, d, fh, fw, c = (4, 3, 1), 2, 3, 2, 2, 5
    index = np.full(n * d * fh * fw, 12)
    depth = np.ones((n, d, fh, fw), np.float32)
    context = np.ones((n, c, fh, fw), np.float32)
    plan, got = _pool(index, depth, context, grid)
    assert not got.any()
    assert all(plan[k].size for k in PLAN_INPUTS)


def test_the_plan_is_deterministic_and_refuses_bad_cells():
    index = np.random.default_rng(3).integers(0, 41, size=2 * 3 * 4)
    a, b = plan_cells(index, (5, 8, 1), 2, 3, 4), plan_cells(index.copy(), (5, 8, 1), 2, 3, 4)
    assert all(np.array_equal(a[k], b[k]) for k in PLAN_INPUTS)
    with pytest.raises(ValueError, match="lss_cell_index"):
        plan_cells(np.full(24, 41), (5, 8, 1), 2, 3, 4)
    with pytest.raises(ValueError, match="expected 24 entries"):
        plan_cells(index[:-1], (5, 8, 1), 2, 3, 4)
    with pytest.raises(TypeError, match="integer"):
        plan_cells(index.astype(np.float32), (5, 8, 1), 2, 3, 4)
