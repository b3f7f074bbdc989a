"""Hard voxelization against a plain loop over points that follows the official kernel, in
both formulations (eager and export, both run eagerly)."""
import numpy as np
import pytest
import torch

from admap.modeling.lidar.voxelize import Voxelization, grid_size, hard_voxelize, hard_voxelize_mean, voxel_mean

RANGE = [-15.0, -30.0, -5.0, 15.0, 30.0, 3.0]
VOXEL = [0.15, 0.15, 0.2]


def loop_voxelize(points: np.ndarray, voxel_size, pc_range, max_points, max_voxels):
    """The official algorithm, one point at a time, in float32 arithmetic."""
    pts = points.astype(np.float32)
    vs = np.asarray(voxel_size, np.float32)
    lo = np.asarray(pc_range[:3], np.float32)
    grid = np.round((np.asarray(pc_range[3:], np.float32) - lo) / vs).astype(np.int64)
    table, voxels, coors, counts = {}, [], [], []
    for p in pts:
        if not np.isfinite(p).all():
            continue
        c = np.floor((p[:3] - lo) / vs)
        if (c < 0).any() or (c >= grid).any():
            continue
        c = tuple(int(v) for v in c)
        if c not in table:
            if len(voxels) >= max_voxels:
                continue
            table[c] = len(voxels)
            voxels.append(np.zeros((max_points, pts.shape[1]), np.float32))
            coors.append(c)
            counts.append(0)
        v = table[c]
        if counts[v] < max_points:
            voxels[v][counts[v]] = p
            counts[v] += 1
    c = pts.shape[1]
    return (np.stack(voxels) if voxels else np.zeros((0, max_points, c), np.float32),
            np.asarray(coors, np.int64).reshape(-1, 3), np.asarray(counts, np.int64))


def clustered_cloud(seed: int, n_cluster: int = 1500, n_spread: int = 800, n_out: int = 300,
                    channels: int = 5) -> np.ndarray:
    """Dense clusters (many points per voxel), spread points and points out of range."""
    rng = np.random.default_rng(seed)
    centers = rng.uniform([-14, -29, -4.5], [14, 29, 2.5], (40, 3))
    a = centers[rng.integers(0, 40, n_cluster)] + rng.normal(0, 0.08, (n_cluster, 3))
    b = rng.uniform([-15, -30, -5], [15, 30, 3], (n_spread, 3))
    c = rng.uniform([-25, -40, -8], [25, 40, 6], (n_out, 3))
    xyz = np.concatenate([a, b, c])
    feats = rng.uniform(0, 1, (len(xyz), channels - 3))
    pts = np.concatenate([xyz, feats], 1).astype(np.float32)
    return pts[rng.permutation(len(pts))]


def check_equal(points: np.ndarray, max_points=10, max_voxels=120000, voxel=VOXEL, rng_=RANGE,
                exportable=False):
    ref = loop_voxelize(points, voxel, rng_, max_points, max_voxels)
    got = hard_voxelize(torch.from_numpy(points), voxel, rng_, max_points, max_voxels,
                        exportable=exportable)
    for r, g in zip(ref, got):
        assert g.shape == r.shape
        np.testing.assert_array_equal(g.numpy(), r)
    return got


def test_grid_size_official_rounding():
    assert grid_size(RANGE, VOXEL) == [200, 400, 40]


@pytest.mark.parametrize("seed", [0, 1])
def test_matches_loop_reference(seed):
    _voxels, coors, num = check_equal(clustered_cloud(seed))
    assert (num == 10).any()
    assert (num == 1).any()
    assert len(torch.unique(coors, dim=0)) == len(coors)


@pytest.mark.parametrize("cap", [1, 37, 200])
def test_voxel_cap_keeps_first_appearing_voxels(cap):
    pts = clustered_cloud(3)
    _voxels, coors, _num = check_equal(pts, max_voxels=cap)
    assert len(coors) == cap


def test_point_cap_keeps_first_points_in_input_order():
    base = np.array([[0.01, 0.01, 0.01, 0, 0]], np.float32)
    pts = np.repeat(base, 25, axis=0)
    pts[:, 3] = np.arange(25)
    voxels, coors, num = check_equal(pts, max_points=7)
    assert num.tolist() == [7]
    assert voxels[0, :, 3].tolist() == list(range(7))
    assert coors[0].tolist() == [100, 200, 25]


@pytest.mark.parametrize("exportable", [False, True], ids=["eager", "export"])
def test_cell_boundaries_and_range_edges(exportable):
    pts = np.array([[-15.0, -30.0, -5.0, 1, 0],
                    [15.0, 0.0, 0.0, 1, 0],
                    [14.9999, 29.9999, 2.9999, 1, 0],
                    [0.15, 0.3, 0.2, 1, 0],
                    [-15.0001, 0.0, 0.0, 1, 0],
                    [0.45, 0.45, 0.6, 1, 0]], np.float32)
    _voxels, coors, _num = check_equal(pts, exportable=exportable)
    assert coors[0].tolist() == [0, 0, 0]
    # float32: (15 - -15) / 0.15 = 199.99998, so x = 15.0 still lands in the last cell
    assert coors[1].tolist() == [199, 199, 25]
    assert len(coors) == 5


@pytest.mark.parametrize("exportable", [False, True], ids=["eager", "export"])
def test_non_finite_points_are_dropped(exportable):
    pts = clustered_cloud(4, 300, 200, 50)
    bad = pts[:6].copy()
    bad[0, 0] = np.nan
    bad[1, 2] = np.inf
    bad[2, 1] = -np.inf
    bad[3, 3] = np.nan
    bad[4, 4] = np.inf
    bad[5, 0] = 1e30
    mixed = np.concatenate([bad[:3], pts, bad[3:]])
    got = hard_voxelize(torch.from_numpy(mixed), VOXEL, RANGE, 10, 120000, exportable=exportable)
    ref = hard_voxelize(torch.from_numpy(pts), VOXEL, RANGE, 10, 120000, exportable=exportable)
    for g, r in zip(got, ref):
        torch.testing.assert_close(g, r, rtol=0, atol=0)
    assert torch.isfinite(voxel_mean(got[0], got[2])).all()


@pytest.mark.parametrize("exportable", [False, True], ids=["eager", "export"])
@pytest.mark.parametrize("points", [np.zeros((0, 5), np.float32),
                                    np.array([[100.0, 0, 0, 1, 0], [0, -31.0, 0, 1, 0],
                                              [0, 0, 3.0, 1, 0], [np.nan] * 5], np.float32)])
def test_empty_or_all_out_of_range(points, exportable):
    voxels, coors, num = hard_voxelize(torch.from_numpy(points), VOXEL, RANGE, 10, 120000,
                                       exportable=exportable)
    assert voxels.shape == (0, 10, 5)
    assert coors.shape == (0, 3)
    assert num.shape == (0,)
    assert coors.dtype == torch.int64
    assert num.dtype == torch.int64


def test_module_picks_cap_by_mode_and_mean():
    pts = torch.from_numpy(clustered_cloud(5))
    v = Voxelization(VOXEL, RANGE, max_num_points=4, max_voxels=[30, 20])
    assert len(v.train()(pts)[1]) == 30
    voxels, coors, num = v.eval()(pts)
    assert len(coors) == 20
    assert num.max() <= 4
    mean = voxel_mean(voxels, num)
    torch.testing.assert_close(mean[0], voxels[0, :num[0]].mean(0))


def test_rejects_bad_shape():
    with pytest.raises(ValueError, match="points"):
        hard_voxelize(torch.zeros(10, 2), VOXEL, RANGE, 10, 100)


@pytest.mark.parametrize(("seed", "max_points", "max_voxels"),
                         [(6, 10, 120000), (7, 3, 120000), (8, 10, 50), (9, 1, 7)])
def test_fused_means_match_loop_reference(seed, max_points, max_voxels):
    """The eager fused path (no padded voxels) against the per-point loop: same coords and
    counts, means within float32 rounding; clouds with duplicates, points over the point
    cap, voxels over the voxel cap, points out of range and non-finite points."""
    pts = clustered_cloud(seed)
    pts[::97, 3] = np.nan
    pts[5::89, 0] = np.inf
    voxels, coors, counts = loop_voxelize(pts, VOXEL, RANGE, max_points, max_voxels)
    means, got_coors, got_counts = hard_voxelize_mean(torch.from_numpy(pts), VOXEL, RANGE,
                                                      max_points, max_voxels)
    np.testing.assert_array_equal(got_coors.numpy(), coors)
    np.testing.assert_array_equal(got_counts.numpy(), counts)
    assert (counts == max_points).any()
    assert len(coors) <= max_voxels
    ref = voxels.sum(1) / np.maximum(counts, 1)[:, None]
    np.testing.assert_allclose(means.numpy(), ref, rtol=1e-6, atol=1e-6)


def test_fused_means_empty_cloud():
    means, coors, counts = hard_voxelize_mean(torch.zeros(0, 5), VOXEL, RANGE, 10, 100)
    assert means.shape == (0, 5)
    assert coors.shape == (0, 3)
    assert counts.shape == (0,)


@pytest.mark.parametrize("exportable", [False, True], ids=["eager", "export"])
@pytest.mark.parametrize(("seed", "max_points", "max_voxels"), [(10, 10, 120000), (11, 3, 60), (12, 1, 7)])
def test_grid_order_lists_the_same_voxels_sorted(exportable, seed, max_points, max_voxels):
    """``order="grid"``: the voxels the official rules keep (voxel cap by first appearance
    included), sorted by (x, y, z), from the eager and from the export formulation."""
    pts = clustered_cloud(seed)
    pts[::101, 4] = np.nan
    voxels, coors, counts = loop_voxelize(pts, VOXEL, RANGE, max_points, max_voxels)
    order = np.lexsort((coors[:, 2], coors[:, 1], coors[:, 0]))
    got = hard_voxelize(torch.from_numpy(pts), VOXEL, RANGE, max_points, max_voxels, order="grid",
                        exportable=exportable)
    for g, r in zip(got, (voxels[order], coors[order], counts[order])):
        np.testing.assert_array_equal(g.numpy(), r)
    means, got_coors, got_counts = hard_voxelize_mean(torch.from_numpy(pts), VOXEL, RANGE, max_points,
                                                      max_voxels, order="grid", exportable=exportable)
    np.testing.assert_array_equal(got_coors.numpy(), coors[order])
    np.testing.assert_array_equal(got_counts.numpy(), counts[order])
    ref = (voxels.sum(1) / np.maximum(counts, 1)[:, None])[order]
    np.testing.assert_allclose(means.numpy(), ref, rtol=1e-6, atol=1e-6)
    occupied = len(loop_voxelize(pts, VOXEL, RANGE, max_points, 10**9)[1])
    assert len(coors) == min(max_voxels, occupied)
    assert (counts == max_points).any()
    assert (occupied > max_voxels) == (max_voxels < 120000), "the small caps must bind"


def test_export_formulation_matches_loop_reference():
    """The export formulation, run eagerly, in the official first-appearance order."""
    pts = clustered_cloud(13)
    for max_voxels in (120000, 40):
        check_equal(pts, max_points=5, max_voxels=max_voxels, exportable=True)


@pytest.mark.parametrize("exportable", [False, True], ids=["eager", "export"])
def test_fine_grid_beyond_float32_keys(exportable):
    """A grid of more than 2**24 cells (float32 keys inexact): the eager formulation takes
    the sort-based path with a native stable sort, the export one its packed sort."""
    voxel = [0.05, 0.05, 0.05]
    assert np.prod(grid_size(RANGE, voxel)) > 2**24
    pts = clustered_cloud(15, 800, 300, 100)
    check_equal(pts, max_points=3, voxel=voxel, exportable=exportable)
    check_equal(pts, max_points=3, max_voxels=50, voxel=voxel, exportable=exportable)


@pytest.mark.parametrize("order", ["appearance", "grid"])
def test_module_formulations_agree(order):
    """``Voxelization`` built with ``exportable`` True and False: the same padded voxels,
    coordinates and counts (exactly) and the same means, in train and eval mode."""
    pts = clustered_cloud(14)
    pts[::89, 4] = np.nan
    pts = torch.from_numpy(pts)
    eager = Voxelization(VOXEL, RANGE, max_num_points=4, max_voxels=[500, 200])
    export = Voxelization(VOXEL, RANGE, max_num_points=4, max_voxels=[500, 200], exportable=True)
    assert not eager.exportable
    assert export.exportable
    for mode in (True, False):
        eager.train(mode), export.train(mode)
        if order == "appearance":
            for a, b in zip(eager(pts), export(pts)):
                assert torch.equal(a, b)
        a, b = eager.means(pts, order=order), export.means(pts, order=order)
        assert len(a[1]) == (500 if mode else 200)
        assert torch.equal(a[1], b[1])
        assert torch.equal(a[2], b[2])
        torch.testing.assert_close(a[0], b[0], rtol=1e-6, atol=1e-6)


def test_rejects_unknown_order():
    with pytest.raises(ValueError, match="order"):
        hard_voxelize(torch.zeros(10, 5), VOXEL, RANGE, 10, 100, order="random")


@pytest.mark.parametrize(("max_points", "max_voxels"), [(10, 120000), (3, 60)])
def test_export_formulation_ignores_the_order_of_tied_keys(monkeypatch, max_points, max_voxels):
    """The export formulation's sort may return tied keys in any order (OpenVINO's TopK does
    not keep input order): with ties handed back in reverse input order it still keeps each
    voxel's first points in input order and the first-appearing voxels."""
    original = torch.sort

    def reversed_ties(x, *args, stable=False, **kwargs):
        if stable:
            return original(x, *args, stable=True, **kwargs)
        order = np.lexsort((-np.arange(len(x)), x.numpy()))
        pos = torch.from_numpy(order)
        return x.index_select(0, pos), pos

    pts = clustered_cloud(21)
    ref = loop_voxelize(pts, VOXEL, RANGE, max_points, max_voxels)
    assert (ref[2] == max_points).sum() > 5, "voxels over the point cap"
    monkeypatch.setattr(torch, "sort", reversed_ties)
    for order in ("appearance", "grid"):
        got = hard_voxelize(torch.from_numpy(pts), VOXEL, RANGE, max_points, max_voxels, order=order,
                            exportable=True)
        if order == "grid":
            perm = np.lexsort(ref[1].T[::-1])
            ref = tuple(r[perm] for r in ref)
        for r, g in zip(ref, got):
            np.testing.assert_array_equal(g.numpy(), r)


def test_grid_beyond_32_bit_keys_is_refused():
    with pytest.raises(ValueError, match="32 bits"):
        hard_voxelize(torch.zeros(4, 5), [0.001, 0.001, 0.001], RANGE, 3, 10, exportable=True)
