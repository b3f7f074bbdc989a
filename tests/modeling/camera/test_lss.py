"""DepthNet / LSSTransform behaviour, exact BEV sum-pooling in both formulations (eager
``index_put``, export ``scatter_add``) and ONNX parity."""
import math

import numpy as np
import pytest
import torch

from admap.deploy.onnx_export import export_onnx_graph
from admap.modeling.camera.depthnet import DepthNet
from admap.modeling.camera.lss import LSSTransform, bev_pool_sum, grid_params, voxel_cells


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


@pytest.mark.parametrize("exportable", [False, True], ids=["eager", "export"])
def test_bev_pool_sums_duplicates_and_drops_outside(exportable):
    gen = torch.Generator().manual_seed(0)
    pc_range, voxel = [-2.0, -3.0, -1.0, 2.0, 3.0, 1.0], [0.5, 0.5, 1.0]
    dx, bx, nx = grid_params(pc_range, voxel)
    grid = tuple(int(v) for v in nx)
    geom = torch.rand(2, 600, 3, generator=gen) * torch.tensor([6.0, 8.0, 3.0]) - torch.tensor([3.0, 4.0, 1.5])
    geom[0, :50] = torch.tensor([0.1, 0.2, 0.3])          # 50 points in one cell
    geom[1, :5] = torch.tensor([-2.2, 0.0, 0.0])          # in (-1, 0) cells: kept at cell 0
    feats = torch.randn(2, 600, 5, generator=gen)
    got = bev_pool_sum(feats, geom, dx, bx, grid, exportable=exportable)
    ref = _pool_ref(feats, geom, pc_range, voxel)
    cells, kept = voxel_cells(geom, dx, bx, grid)
    assert 0.2 < kept.float().mean() < 0.9
    assert got.shape == (2, 2, 12, 8, 5)
    assert (got.double() - ref).abs().max() < 1e-5
    assert torch.allclose(got[0, 1, 6, 4], feats[0, :50].sum(0) + feats[0, 50:][
        (cells[0, 50:] == torch.tensor([4, 6, 1])).all(-1)].sum(0), atol=1e-5)
    assert kept[1, :5].all() and (cells[1, :5, 0] == 0).all()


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
    with pytest.raises(ValueError):
        m(x, *_calib(2, 3), (32, 96))


@pytest.mark.parametrize("exportable", [False, True], ids=["eager", "export"])
@pytest.mark.parametrize("downsample,voxel_z", [(2, 4.0), (1, 2.0)])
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
    assert not eager.exportable and export.exportable
    sd = eager.state_dict()
    assert all(torch.equal(sd[k], v) for k, v in export.state_dict().items())
    x, calib = torch.randn(2, 3, 8, 4, 6), _calib(2, 3)
    with torch.no_grad():
        a, b = eager(x, *calib, (64, 96)), export(x, *calib, (64, 96))
    assert a.keys() == b.keys() and float(a["bev_pooled"].abs().max()) > 0.1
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
    assert "depth_conv.4.conv_offset.weight" in full and "depth_conv.3.aspp4.bn.running_var" in full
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
    scatters = [n for n in graph.node if n.op_type.startswith("Scatter")]
    assert scatters and all(
        any(a.name == "reduction" and a.s == b"add" for a in n.attribute) for n in scatters)
    # ScatterND's add is run in parallel by onnxruntime and loses updates to shared cells
    assert all(n.op_type == "ScatterElements" for n in scatters)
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
