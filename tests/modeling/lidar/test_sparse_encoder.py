"""SparseEncoder / LidarBranch: official key layout and a dense re-computation."""
import pytest
import torch
import torch.nn.functional as F

from admap.modeling.lidar.branch import LidarBranch
from admap.modeling.lidar.sparse_conv import SparseConv3d, SubMConv3d
from admap.modeling.lidar.sparse_encoder import SparseBasicBlock, SparseEncoder, SparseSequential

VOXELIZE = dict(max_num_points=10, point_cloud_range=[-15.0, -30.0, -5.0, 15.0, 30.0, 3.0],
                voxel_size=[0.15, 0.15, 0.2], max_voxels=[90000, 120000])
PAPER = dict(type="SparseEncoder", in_channels=5, sparse_shape=[200, 400, 41], output_channels=128,
             order=["conv", "norm", "act"],
             encoder_channels=[[16, 16, 32], [32, 32, 64], [64, 64, 128], [128, 128]],
             encoder_paddings=[[0, 0, 1], [0, 0, 1], [0, 0, [1, 1, 0]], [0, 0]],
             block_type="basicblock")
TINY = dict(in_channels=5, sparse_shape=[20, 24, 41], output_channels=6, base_channels=3,
            encoder_channels=[[3, 3, 4], [4, 4, 5], [5, 5, 6], [6, 6]],
            encoder_paddings=[[0, 0, 1], [0, 0, 1], [0, 0, [1, 1, 0]], [0, 0]],
            block_type="basicblock")


def randomize(module, seed=0):
    g = torch.Generator().manual_seed(seed)
    for name, t in module.state_dict().items():
        if t.dtype.is_floating_point:
            v = torch.rand(t.shape, generator=g) + 0.5 if name.endswith("running_var") \
                else torch.randn(t.shape, generator=g) * (0.5 if t.dim() > 1 else 0.3)
            t.copy_(v)


def dense_apply(m, x, active):
    """Our sparse layers re-computed on dense grids, masking to the spconv active sites."""
    mask = active[:, None].to(x.dtype)
    if isinstance(m, SparseSequential):
        for layer in m:
            x, active = dense_apply(layer, x, active)
        return x, active
    if isinstance(m, SparseBasicBlock):
        out, _ = dense_apply(m.conv1, x, active)
        out = F.relu(dense_apply(m.bn1, out, active)[0])
        out, _ = dense_apply(m.conv2, out, active)
        out = dense_apply(m.bn2, out, active)[0] + x
        return F.relu(out), active
    if isinstance(m, (SubMConv3d, SparseConv3d)):
        w = m.weight.permute(4, 3, 0, 1, 2)
        y = F.conv3d(x, w, stride=m.stride, padding=m.padding, dilation=m.dilation)
        if m.subm:
            y = y[..., :x.shape[2], :x.shape[3], :x.shape[4]]
            return y * mask, active
        ones = torch.ones(1, 1, *m.kernel_size)
        active = F.conv3d(mask, ones, stride=m.stride, padding=m.padding, dilation=m.dilation)[:, 0] > 0
        return y * active[:, None], active
    if isinstance(m, torch.nn.BatchNorm1d):
        shape = (1, -1, 1, 1, 1)
        y = (x - m.running_mean.view(shape)) / torch.sqrt(m.running_var.view(shape) + m.eps)
        return (y * m.weight.view(shape) + m.bias.view(shape)) * mask, active
    if isinstance(m, torch.nn.ReLU):
        return F.relu(x), active
    raise TypeError(type(m))


def dense_encoder(enc: SparseEncoder, feats, coords, batch):
    shape = enc.sparse_shape
    x = torch.zeros(batch, feats.shape[1], *shape)
    x[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]] = feats
    active = torch.zeros(batch, *shape, dtype=torch.bool)
    active[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]] = True
    for part in (enc.conv_input, enc.encoder_layers, enc.conv_out):
        x, active = dense_apply(part, x, active)
    b, c, d0, d1, d2 = x.shape
    return x.permute(0, 1, 4, 2, 3).reshape(b, c * d2, d0, d1)


def test_paper_state_dict_matches_official_keys(golden_root):
    tsv = golden_root / "keys" / "ADMap_fusion_24e.tsv"
    prefix = "lidar_modal_extractor."
    official = {}
    for line in tsv.read_text().splitlines():
        key, shape, _ = line.split("\t")
        if key.startswith(prefix):
            official[key[len(prefix):]] = tuple(int(v) for v in shape.strip("()").split(",") if v.strip())
    branch = LidarBranch(VOXELIZE, PAPER)
    ours = {k: tuple(v.shape) for k, v in branch.state_dict().items()}
    assert len(official) > 100
    assert ours == official


@pytest.mark.parametrize("block_type", ["basicblock", "conv_module"])
def test_encoder_matches_dense_computation(block_type):
    cfg = dict(TINY, block_type=block_type)
    if block_type == "conv_module":
        cfg.update(encoder_channels=[[3], [4, 4, 4], [5, 5, 5], [6, 6, 6]],
                   encoder_paddings=[[1], [1, 1, 1], [1, 1, 1], [[0, 1, 1], 1, 1]])
    enc = SparseEncoder(**cfg).eval()
    randomize(enc)
    g = torch.Generator().manual_seed(1)
    coords = torch.stack([torch.randint(0, 2, (900,), generator=g)]
                         + [torch.randint(0, s, (900,), generator=g) for s in cfg["sparse_shape"]], 1)
    coords = torch.unique(coords, dim=0)
    feats = torch.randn(len(coords), 5, generator=g)
    with torch.no_grad():
        got = enc(feats, coords, 2)
        ref = dense_encoder(enc, feats, coords, 2)
    assert got.shape == ref.shape
    assert ref.abs().max() > 0.1
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-4)


def test_paper_output_shape_and_empty_cloud():
    branch = LidarBranch(VOXELIZE, dict(PAPER, output_channels=8, base_channels=4,
                                        encoder_channels=[[4, 4, 4], [4, 4, 4], [4, 4, 8], [8, 8]])).eval()
    randomize(branch)
    with torch.no_grad():
        for pts in (torch.zeros(0, 5), torch.tensor([[40.0, 0, 0, 1, 0], [0, 0, -6.0, 1, 0]])):
            out = branch(pts)
            assert out.shape == (1, 16, 25, 50)
            assert torch.count_nonzero(out) == 0
        pts = torch.tensor([[1.0, 2.0, 0.5, 0.3, 0.0], [float("nan"), 0, 0, 0, 0], [1.0, 2.0, 0.5, float("inf"), 0]])
        out = branch(pts)
    assert torch.isfinite(out).all()
    assert out.abs().sum() > 0


def test_branch_uses_train_and_test_voxel_caps():
    branch = LidarBranch(dict(VOXELIZE, max_voxels=[7, 3]), TINY | dict(sparse_shape=[200, 400, 41]))
    pts = torch.rand(500, 5) * torch.tensor([30.0, 60.0, 8.0, 1, 1]) - torch.tensor([15.0, 30.0, 5.0, 0, 0])
    assert branch.train().voxel_features(pts)[0].shape[0] == 7
    feats, coords, sizes = branch.eval().voxel_features(pts)
    assert feats.shape == (3, 5)
    assert coords[:, 0].eq(0).all()
    assert sizes.shape == (3,)
    assert list(branch.voxelize.state_dict()) == []


def test_training_step_runs():
    enc = SparseEncoder(**TINY).train()
    coords = torch.unique(torch.stack([torch.zeros(300, dtype=torch.long), torch.randint(0, 20, (300,)),
                                       torch.randint(0, 24, (300,)), torch.randint(0, 41, (300,))], 1), dim=0)
    out = enc(torch.randn(len(coords), 5), coords, 1)
    out.square().mean().backward()
    assert enc.conv_input[0].weight.grad is not None
    assert enc.conv_input[1].num_batches_tracked.item() == 1


def test_golden_runner_batches_samples(tmp_path):
    from admap.golden import Fixture
    from admap.golden.runners_lidar import run_sparse_encoder

    backbone = dict(TINY, sparse_shape=[200, 400, 41])
    branch = LidarBranch(VOXELIZE, backbone).eval()
    randomize(branch)
    g = torch.Generator().manual_seed(2)
    clouds = [torch.rand(n, 5, generator=g) * torch.tensor([30.0, 60.0, 8.0, 1, 1])
              - torch.tensor([15.0, 30.0, 5.0, 0, 0]) for n in (700, 400)]
    outputs = ["voxels_0", "coors_1", "num_points_1", "voxel_feats", "voxel_coords", "voxel_sizes",
               "lidar_bev"]
    meta = dict(official_class="SparseEncoder", inputs=["points_0", "points_1"], outputs=outputs,
                module_kwargs=dict(voxelize=VOXELIZE, backbone=backbone))
    fixture = Fixture(tmp_path, meta, branch.state_dict(),
                      {f"points_{i}": c.numpy() for i, c in enumerate(clouds)}, {})
    with torch.no_grad():
        out = run_sparse_encoder(fixture)
        singles = [branch(c) for c in clouds]
        v1 = branch.voxelize(clouds[1])
    assert sorted(out) == sorted(outputs)
    assert out["lidar_bev"].shape[0] == 2
    for i, ref in enumerate(singles):
        torch.testing.assert_close(torch.from_numpy(out["lidar_bev"][i:i + 1]), ref)
    n0 = len(branch.voxelize(clouds[0])[1])
    assert (out["voxel_coords"][:n0, 0] == 0).all()
    assert (out["voxel_coords"][n0:, 0] == 1).all()
    assert (out["coors_1"] == v1[1].numpy()).all()
    assert (out["num_points_1"] == v1[2].numpy()).all()


@pytest.mark.parametrize("block_type", ["basicblock", "conv_module"])
def test_eval_bn_folding_equals_separate_bn(monkeypatch, block_type):
    """Eval mode folds each BN into the preceding conv (eager only); the result equals the
    separate conv -> BN path, and training mode never folds."""
    from admap.modeling.lidar.sparse_encoder import SparseBatchNorm

    cfg = dict(TINY, block_type=block_type)
    enc = SparseEncoder(**cfg).eval()
    randomize(enc)
    g = torch.Generator().manual_seed(3)
    coords = torch.unique(torch.stack([torch.randint(0, 2, (700,), generator=g)]
                                      + [torch.randint(0, s, (700,), generator=g)
                                         for s in cfg["sparse_shape"]], 1), dim=0)
    feats = torch.randn(len(coords), 5, generator=g)
    calls = []
    orig = SparseBatchNorm.folded
    monkeypatch.setattr(SparseBatchNorm, "folded", lambda self: calls.append(1) or orig(self))
    with torch.no_grad():
        fused = enc(feats, coords, 2)
    assert calls
    monkeypatch.setattr(SparseBatchNorm, "folded", lambda self: None)
    with torch.no_grad():
        plain = enc(feats, coords, 2)
    torch.testing.assert_close(fused, plain, rtol=1e-5, atol=1e-5)
    enc.train()
    assert all(m.folded() is None for m in enc.modules() if isinstance(m, SparseBatchNorm))


def _all_flags(module):
    return {type(m).__name__: m.exportable for m in module.modules() if hasattr(m, "exportable")}


@pytest.mark.parametrize("block_type", ["basicblock", "conv_module"])
def test_encoder_formulations_agree(block_type):
    """The encoder built with ``exportable`` True and False (same weights): every sparse conv
    takes the flag; both give the same BEV on sites in a shuffled order (the eager one sorts
    them first, the export one takes them as given) and in grid order."""
    cfg = dict(TINY, block_type=block_type)
    if block_type == "conv_module":
        cfg.update(encoder_channels=[[3], [4, 4, 4], [5, 5, 5], [6, 6, 6]],
                   encoder_paddings=[[1], [1, 1, 1], [1, 1, 1], [[0, 1, 1], 1, 1]])
    eager = SparseEncoder(**cfg).eval()
    randomize(eager)
    export = SparseEncoder(**cfg, exportable=True).eval()
    export.load_state_dict(eager.state_dict())
    convs = [m for m in export.modules() if isinstance(m, (SubMConv3d, SparseConv3d))]
    assert len(convs) > 5
    assert all(m.exportable for m in convs)
    assert export.exportable
    assert not any(m.exportable for m in eager.modules() if hasattr(m, "exportable"))
    g = torch.Generator().manual_seed(4)
    coords = torch.unique(torch.stack([torch.randint(0, 2, (900,), generator=g)]
                                      + [torch.randint(0, s, (900,), generator=g)
                                         for s in cfg["sparse_shape"]], 1), dim=0)
    feats = torch.randn(len(coords), 5, generator=g)
    shuffle = torch.randperm(len(coords), generator=g)
    with torch.no_grad():
        for c, f in ((coords, feats), (coords[shuffle], feats[shuffle])):
            a, b = eager(f, c, 2), export(f, c, 2)
            assert a.abs().max() > 0.1
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_branch_formulations_agree():
    """``LidarBranch(exportable=...)`` reaches the voxelizer and every sparse layer; both
    formulations give the same voxel features and BEV."""
    backbone = dict(TINY, sparse_shape=[200, 400, 41])
    eager = LidarBranch(VOXELIZE, backbone).eval()
    randomize(eager)
    export = LidarBranch(VOXELIZE, backbone, exportable=True).eval()
    export.load_state_dict(eager.state_dict())
    assert set(_all_flags(export).values()) == {True}
    assert set(_all_flags(eager).values()) == {False}
    assert {"Voxelization", "SparseEncoder", "SubMConv3d", "SparseConv3d"} == set(_all_flags(export))
    g = torch.Generator().manual_seed(5)
    pts = torch.rand(3000, 5, generator=g) * torch.tensor([34.0, 64.0, 9.0, 1, 1]) \
        - torch.tensor([17.0, 32.0, 5.5, 0, 0])
    with torch.no_grad():
        fa, ca, na = eager.voxel_features(pts)
        fb, cb, nb = export.voxel_features(pts)
        assert torch.equal(ca, cb)
        assert torch.equal(na, nb)
        torch.testing.assert_close(fa, fb, rtol=1e-6, atol=1e-6)
        a, b = eager(pts), export(pts)
    assert a.abs().max() > 0.1
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
