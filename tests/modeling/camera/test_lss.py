"""DepthNet / LSSTransform behaviour, exact BEV sum-pooling (the blocked segmented sum of
``pool_cells``, against a float64 loop), the per-calibration geometry cache and ONNX parity."""
import math

import numpy as np
import pytest
import torch

from admap.deploy.onnx_export import export_onnx_graph
from admap.modeling.camera.depthnet import DepthNet
from admap.modeling.camera.lss import (
    POOL_BLOCK,
    LSSTransform,
    bev_pool_sum,
    cell_plan,
    grid_params,
    pool_cells,
    voxel_cells,
)


def _pool_ref(feats, geom, pc_range, voxel_size):
    """Float64 loop with the official cell rule: long() truncation, drop outside, sum."""
    dx, bx, nx = (t.double() for t in grid_params(pc_range, voxel_size))
    nxi = [int(v) for v in nx]
    b, p, c = feats.shape
    out = torch.zeros(b, nxi[2], nxi[1], nxi[0], c, dtype=torch.float64)
    cells = ((geom.double() - (bx - dx / 2)) / dx).long()
    for i in range(b):
        for j in range(p):
            x, y, z = cells[i, j].tolist()
            if 0 <= x < nxi[0] and 0 <= y < nxi[1] and 0 <= z < nxi[2]:
                out[i, z, y, x] += feats[i, j].double()
    return out


def test_bev_pool_sums_duplicates_and_drops_outside():
    gen = torch.Generator().manual_seed(0)
    pc_range, voxel = [-2.0, -3.0, -1.0, 2.0, 3.0, 1.0], [0.5, 0.5, 1.0]
    dx, bx, nx = grid_params(pc_range, voxel)
    grid = tuple(int(v) for v in nx)
    geom = torch.rand(2, 600, 3, generator=gen) * torch.tensor([6.0, 8.0, 3.0]) - torch.tensor([3.0, 4.0, 1.5])
    geom[0, :50] = torch.tensor([0.1, 0.2, 0.3])          # 50 points in one cell
    geom[1, :5] = torch.tensor([-2.2, 0.0, 0.0])          # in (-1, 0) cells: kept at cell 0
    feats = torch.randn(2, 600, 5, generator=gen)
    got = bev_pool_sum(feats, geom, dx, bx, grid)
    ref = _pool_ref(feats, geom, pc_range, voxel)
    cells, kept = voxel_cells(geom, dx, bx, grid)
    assert 0.2 < kept.float().mean() < 0.9
    assert got.shape == (2, 2, 12, 8, 5)
    assert (got.double() - ref).abs().max() < 1e-5
    assert torch.allclose(got[0, 1, 6, 4], feats[0, :50].sum(0) + feats[0, 50:][
        (cells[0, 50:] == torch.tensor([4, 6, 1])).all(-1)].sum(0), atol=1e-5)
    assert kept[1, :5].all()
    assert (cells[1, :5, 0] == 0).all()


@pytest.mark.parametrize("csr", [False, True], ids=["blocked", "csr"])
@pytest.mark.parametrize("entries", [1, POOL_BLOCK - 1, POOL_BLOCK, POOL_BLOCK + 1, 3 * POOL_BLOCK ** 2 + 5])
def test_pool_cells_runs_across_blocks_and_levels(entries, csr):
    """Runs shorter than a block, ending on a block border, and spanning many blocks (a
    carry through three levels): every cell is the float64 sum of its own entries, by the
    export formulation's blocked sums and by the eager one's CSR product."""
    gen = torch.Generator().manual_seed(entries)
    rows = 7
    index = torch.randint(0, rows + 1, (entries,), generator=gen)          # ``rows``: dropped
    index[: entries // 2] = 3                                              # one long run
    source = torch.randint(0, 5, (entries,), generator=gen)
    weights = torch.rand(entries, generator=gen)
    table = torch.randn(5, 6, generator=gen)
    plan = cell_plan(index, source, rows, csr=csr)
    assert (plan.crow is not None) == csr
    got = pool_cells(weights, table, plan)
    ref = torch.zeros(rows + 1, 6, dtype=torch.float64).index_add_(
        0, index, weights.double().unsqueeze(1) * table.double()[source])[:rows]
    assert got.shape == (rows, 6)
    assert (got.double() - ref).abs().max() < 1e-5 * max(1.0, float(ref.abs().max()))
    if entries > POOL_BLOCK ** 2:
        assert len(plan.levels) == 3
    assert int(plan.ends.max()) < plan.order.numel()
    assert plan.order.dtype == torch.int32


def test_pool_cells_is_not_a_difference_of_cumsums():
    """A tiny cell after a huge one keeps its exact value (a cumsum-subtract would lose it)."""
    index = torch.tensor([0] * 40 + [1])
    weights = torch.ones(41)
    table = torch.tensor([[1e7], [1e-3]])
    source = torch.tensor([0] * 40 + [1])
    got = pool_cells(weights, table, cell_plan(index, source, 2))
    assert got[1, 0] == torch.tensor(1e-3)
    assert got[0, 0] == 4e8


def _small_lss(seed=0, downsample=2, voxel_z=4.0, exportable=False):
    torch.manual_seed(seed)
    m = LSSTransform(8, 8, 16, [-6.0, -6.0, -2.0, 6.0, 6.0, 2.0], [1.0, 1.0, voxel_z], [1.0, 9.0, 1.0],
                     downsample=downsample, exportable=exportable)
    for mod in m.modules():
        if isinstance(mod, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            mod.running_mean.uniform_(-0.2, 0.2)
            mod.running_var.uniform_(0.5, 1.5)
    dcn = m.depth_net.depth_conv[4]
    torch.nn.init.normal_(dcn.conv_offset.weight, std=0.3)
    torch.nn.init.normal_(dcn.conv_offset.bias, std=2.0)
    return m.eval()


def _calib(b, n):
    base = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c2e = torch.eye(4).repeat(b, n, 1, 1)
    for i in range(b):
        for j in range(n):
            a = 2 * math.pi * j / n + 0.3 * i
            rz = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
            c2e[i, j, :3, :3] = rz @ base
            c2e[i, j, :3, 3] = torch.tensor([0.5, 0.1 * j, 1.0])
    k = torch.eye(4).repeat(b, n, 1, 1)
    k[..., 0, 0], k[..., 1, 1], k[..., 0, 2], k[..., 1, 2] = 60.0, 60.0, 48.0, 32.0
    aug = torch.eye(4).repeat(b, n, 1, 1)
    aug[..., 0, 0], aug[..., 1, 1], aug[..., 1, 3] = 0.5, 0.5, -4.0
    l2e = torch.eye(4).repeat(b, 1, 1)
    l2e[:, :3, 3] = torch.tensor([0.3, 0.0, 1.8])
    return c2e, k, aug, l2e


def test_lss_output_shapes_and_depth_normalised():
    m = _small_lss()
    x = torch.randn(2, 3, 8, 4, 6)
    with torch.no_grad():
        out = m(x, *_calib(2, 3), (64, 96))
    assert out["bev"].shape == (2, 8, 6, 6)
    assert out["bev_pooled"].shape == (2, 8, 12, 12)
    assert out["depth"].shape == (2, 3, 8, 4, 6)
    assert out["geom"].shape == (2, 3, 8, 4, 6, 3)
    assert out["mlp_input"].shape == (2, 3, 22)
    assert torch.allclose(out["depth"].sum(2), torch.ones(2, 3, 4, 6), atol=1e-5)
    with pytest.raises(ValueError, match="image height 32 // 16 != feature height 4"):
        m(x, *_calib(2, 3), (32, 96))


@pytest.mark.parametrize("exportable", [False, True], ids=["eager", "export"])
@pytest.mark.parametrize(("downsample", "voxel_z"), [(2, 4.0), (1, 2.0)])
def test_lss_pooling_equals_reference_and_batches_are_independent(downsample, voxel_z, exportable):
    m = _small_lss(1, downsample, voxel_z, exportable)
    assert m.exportable == exportable
    nz = m.grid[2]
    x = torch.randn(2, 2, 8, 4, 6)
    calib = _calib(2, 2)
    with torch.no_grad():
        out = m(x, *calib, (64, 96))
        depth, context = m.get_cam_feats(x, out["mlp_input"])
        frustum_feats = (depth.unsqueeze(-1) * context.permute(0, 2, 3, 1).unsqueeze(1)).reshape(2, -1, 8)
        ref = _pool_ref(frustum_feats, out["geom"].reshape(2, -1, 3), m.pc_range, m.voxel_size)
        single = m(x[1:], *(c[1:] for c in calib), (64, 96))
    # Official layout: (B, nz, ny, nx, C) -> channels z-major (z * C + c), then (y, x).
    ref = ref.permute(0, 1, 4, 2, 3).reshape(2, nz * 8, 12, 12)
    assert out["bev_pooled"].shape == (2, nz * 8, 12, 12)
    assert (out["bev_pooled"].double() - ref).abs().max() < 1e-5
    assert torch.allclose(single["bev"][0], out["bev"][1], atol=1e-5)


def test_lss_formulations_agree():
    """``LSSTransform`` built with ``exportable`` True and False (same seed, same weights)
    gives the same outputs, every one of them; only the BEV sum's order differs."""
    eager, export = _small_lss(3), _small_lss(3, exportable=True)
    assert not eager.exportable
    assert export.exportable
    sd = eager.state_dict()
    assert all(torch.equal(sd[k], v) for k, v in export.state_dict().items())
    x, calib = torch.randn(2, 3, 8, 4, 6), _calib(2, 3)
    with torch.no_grad():
        a, b = eager(x, *calib, (64, 96)), export(x, *calib, (64, 96))
    assert a.keys() == b.keys()
    assert float(a["bev_pooled"].abs().max()) > 0.1
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-5)


def test_lss_keeps_only_what_it_reads():
    """Config-only arguments are accepted (the official config passes them) but not kept."""
    m = LSSTransform(8, 8, 16, [-6.0, -6.0, -2.0, 6.0, 6.0, 2.0], [1.0, 1.0, 4.0], [1.0, 9.0, 1.0],
                     loss_depth_weight=3.0, grid_config=dict(depth=[1.0, 9.0, 1.0]))
    assert not {"loss_depth_weight", "grid_config", "depthnet_cfg", "in_channels"} & set(vars(m))


def test_depthnet_eval_deterministic_train_differs():
    torch.manual_seed(0)
    net = DepthNet(16, 16, 8, 10)
    x, cam = torch.randn(2, 16, 5, 7), torch.randn(1, 2, 22)
    net.eval()
    with torch.no_grad():
        a, b = net(x, cam), net(x, cam)
        assert a.shape == (2, 18, 5, 7)
        assert torch.equal(a, b)
        net.train()
        c = net(x, cam)
    assert (a - c).abs().max() > 1e-3


def test_depthnet_variants_keys():
    full = DepthNet(16, 16, 8, 10).state_dict()
    assert "depth_conv.4.conv_offset.weight" in full
    assert "depth_conv.3.aspp4.bn.running_var" in full
    only = DepthNet(16, 16, 0, 10, use_dcn=False, use_aspp=False)
    keys = only.state_dict()
    assert not any(k.startswith(("context_", "depth_conv.4", "depth_conv.5")) for k in keys)
    assert keys["depth_conv.3.weight"].shape == (10, 16, 1, 1)
    assert only.eval()(torch.randn(1, 16, 3, 3), torch.randn(1, 22)).shape == (1, 10, 3, 3)


def test_lss_onnx_export_parity(tmp_path):
    """Dynamo export of the export formulation runs on onnxruntime and equals eager PyTorch
    (the eager formulation, same weights), incl. shared and dropped cells."""
    import onnx
    import onnxruntime as ort

    m = _small_lss(2, exportable=True)
    hw = (64, 96)

    class Wrapped(torch.nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, x, c2e, k, aug, l2e):
            o = self.inner(x, c2e, k, aug, l2e, hw)
            return o["bev"], o["depth"], o["mlp_input"], o["geom"], o["bev_pooled"]

    wrapped = Wrapped(m).eval()
    args = (torch.randn(2, 2, 8, 4, 6), *_calib(2, 2))
    with torch.no_grad():
        ref = Wrapped(_small_lss(2)).eval()(*args)
    cells, kept = voxel_cells(ref[3].reshape(2, -1, 3), m.dx, m.bx, m.grid)
    n_cells = sum(torch.unique(cells[i][kept[i]], dim=0).shape[0] for i in range(2))
    assert 0.2 < kept.float().mean() < 0.9, "test needs both kept and dropped points"
    assert kept.sum() > 2 * n_cells, "test needs many points per cell"

    path = tmp_path / "lss.onnx"
    export_onnx_graph(wrapped, args, path)
    graph = onnx.load(str(path)).graph
    ops = {n.op_type for n in graph.node}
    # no scatter sums anything: the cells are sorted and summed by masked matmuls
    scatters = [n for n in graph.node if n.op_type.startswith("Scatter")]
    assert not any(a.name == "reduction" and a.s != b"none" for n in scatters for a in n.attribute)
    assert {"TopK", "MatMul", "Gather"} <= ops
    assert not any(n.op_type in ("Inverse", "If", "Loop", "NonZero") for n in graph.node)

    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    feed = {i.name: a.numpy() for i, a in zip(sess.get_inputs(), args)}
    outs = sess.run(None, feed)
    for _ in range(5):
        again = sess.run(None, feed)
        assert all(np.array_equal(a, o) for a, o in zip(again, outs)), "onnxruntime results vary"
    errs = [float(np.abs(r.numpy() - o).max()) for r, o in zip(ref, outs)]
    print("onnx max abs err (bev, depth, mlp_input, geom, bev_pooled):", errs)
    assert max(errs) < 1e-4
    assert float(ref[4].abs().max()) > 0.1


def _outputs_equal(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_geometry_cache_same_outputs_and_never_stale():
    """The eager LSS computes the geometry once per calibration: the outputs with the cache
    are the bits of those without it, and any change of the calibration (another rig, one
    ulp of one entry, an input tensor rewritten in place) is computed afresh."""
    cached = _small_lss(4)

    class Fresh:
        """A new eager LSS (empty cache) per call, the same weights; and the export one."""

        def __call__(self, *args):
            out = _small_lss(4)(*args)
            torch.testing.assert_close(out, _small_lss(4, exportable=True)(*args), rtol=1e-5, atol=1e-5)
            return out

    fresh = Fresh()
    x = torch.randn(1, 3, 8, 4, 6)
    c2e, k, aug, l2e = _calib(1, 3)
    with torch.no_grad():
        first = cached(x, c2e, k, aug, l2e, (64, 96))
        again = cached(x, c2e.clone(), k.clone(), aug.clone(), l2e.clone(), (64, 96))
        ref = fresh(x, c2e, k, aug, l2e, (64, 96))
        assert cached.geometry_cache.hits == 1
        assert cached.geometry_cache.misses == 1
        assert _outputs_equal(first, again)
        assert _outputs_equal(first, ref)

        moved = l2e.clone()
        moved[0, 0, 3] += 0.7
        got, want = cached(x, c2e, k, aug, moved, (64, 96)), fresh(x, c2e, k, aug, moved, (64, 96))
        assert cached.geometry_cache.misses == 2
        assert _outputs_equal(got, want)
        assert not torch.equal(got["bev_pooled"], first["bev_pooled"])

        ulp = c2e.clone()
        ulp[0, 1, 0, 3] = torch.nextafter(ulp[0, 1, 0, 3], torch.tensor(1e9))
        cached(x, ulp, k, aug, l2e, (64, 96))
        assert cached.geometry_cache.misses == 3

        k[0, 2, 0, 0] *= 1.5                 # the caller rewrites its calibration buffer
        got, want = cached(x, c2e, k, aug, l2e, (64, 96)), fresh(x, c2e, k, aug, l2e, (64, 96))
        assert cached.geometry_cache.misses == 4
        assert _outputs_equal(got, want)
        assert not torch.equal(got["geom"], first["geom"])
    assert len(cached.geometry_cache) <= cached.geometry_cache.size


def test_geometry_cache_keeps_inference_mode_apart():
    """A plan made under inference_mode is not reused by a later forward with autograd."""
    m = _small_lss(5)
    x = torch.randn(1, 2, 8, 4, 6)
    calib = _calib(1, 2)
    with torch.inference_mode():
        m(x, *calib, (64, 96))
    m.train()
    out = m(x.requires_grad_(), *calib, (64, 96))
    out["bev"].sum().backward()
    assert m.geometry_cache.misses == 2
    assert x.grad is not None
    assert float(x.grad.abs().sum()) > 0
