"""Sparse convs against dense F.conv3d with spconv's active-site rules, and the eager and
export formulations against each other (both run eagerly)."""
import itertools

import pytest
import torch
import torch.nn.functional as F

import admap.modeling.lidar.sparse_conv as sc
from admap.modeling import kernels
from admap.modeling.lidar.sparse_conv import SparseConv3d, SparseTensor, SubMConv3d, conv_output_shape

SHAPE = (9, 11, 13)


def random_sites(seed: int, n: int = 120, batch: int = 2, shape=SHAPE):
    g = torch.Generator().manual_seed(seed)
    coords = torch.stack([torch.randint(0, batch, (n,), generator=g)]
                         + [torch.randint(0, s, (n,), generator=g) for s in shape], 1)
    coords = torch.unique(coords, dim=0)
    coords = coords[torch.randperm(len(coords), generator=g)]
    return coords, torch.randn(len(coords), 3, generator=g)


def to_dense(coords, feats, shape, batch):
    d = torch.zeros(batch, feats.shape[1], *shape, dtype=feats.dtype)
    d[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]] = feats
    return d


def dense_reference(conv, coords, feats, shape, batch):
    """Dense conv3d; SubM masked to the input sites, strided conv to the sites reached."""
    dense = to_dense(coords, feats, shape, batch)
    w = conv.weight.permute(4, 3, 0, 1, 2)
    out = F.conv3d(dense, w, stride=conv.stride, padding=conv.padding, dilation=conv.dilation)
    occ = to_dense(coords, torch.ones(len(coords), 1), shape, batch)
    if conv.subm:
        out = out[(slice(None), slice(None), *(slice(0, s) for s in shape))]
        active = occ
    else:
        ones = torch.ones(1, 1, *conv.kernel_size)
        active = F.conv3d(occ, ones, stride=conv.stride, padding=conv.padding,
                          dilation=conv.dilation) > 0
    return out * active, active[:, 0].bool()


CASES = [
    (SubMConv3d, dict(kernel_size=3, padding=1)),
    (SubMConv3d, dict(kernel_size=(3, 1, 3), padding=(1, 0, 1))),
    (SubMConv3d, dict(kernel_size=3, padding=2, dilation=2)),
    (SparseConv3d, dict(kernel_size=3, stride=2, padding=1)),
    (SparseConv3d, dict(kernel_size=3, stride=2, padding=(0, 0, 1))),
    (SparseConv3d, dict(kernel_size=3, stride=2, padding=(1, 1, 0))),
    (SparseConv3d, dict(kernel_size=(1, 1, 3), stride=(1, 1, 2), padding=0)),
    (SparseConv3d, dict(kernel_size=3, stride=1, padding=0)),
    (SparseConv3d, dict(kernel_size=2, stride=(2, 3, 1), padding=(1, 0, 0), dilation=(1, 2, 2))),
]


def pair(cls, kw, cin=3, cout=4, **extra):
    """The same conv (same weights) in the eager and in the export formulation."""
    eager = cls(cin, cout, **kw, **extra)
    export = cls(cin, cout, **kw, **extra, exportable=True)
    export.load_state_dict(eager.state_dict())
    assert not eager.exportable
    assert export.exportable
    return eager, export


@pytest.mark.parametrize("exportable", [False, True], ids=["eager", "export"])
@pytest.mark.parametrize(("cls", "kw"), CASES)
def test_conv_matches_dense(cls, kw, exportable):
    """With autograd on: the training path (eager formulation) or the span groups."""
    torch.manual_seed(0)
    coords, feats = random_sites(1)
    conv = cls(3, 4, **kw, exportable=exportable)
    out = conv(SparseTensor(feats, coords, SHAPE, 2))
    ref, active = dense_reference(conv, coords, feats, SHAPE, 2)
    assert out.spatial_shape == tuple(ref.shape[2:])
    got_sites = torch.zeros_like(active)
    got_sites[out.coords[:, 0], out.coords[:, 1], out.coords[:, 2], out.coords[:, 3]] = True
    assert torch.equal(got_sites, active), "active output sites differ from spconv's rule"
    assert len(torch.unique(out.coords, dim=0)) == len(out.coords)
    torch.testing.assert_close(out.dense(), ref, rtol=1e-5, atol=1e-5)


def test_output_shape_formula():
    """The paper config's chain: 200x400x41 -> 99x199x21 -> 49x99x11 -> 25x50x5 -> 25x50x2."""
    k3, s2, one = (3, 3, 3), (2, 2, 2), (1, 1, 1)
    assert conv_output_shape((200, 400, 41), k3, s2, (0, 0, 1), one) == (99, 199, 21)
    assert conv_output_shape((99, 199, 21), k3, s2, (0, 0, 1), one) == (49, 99, 11)
    assert conv_output_shape((49, 99, 11), k3, s2, (1, 1, 0), one) == (25, 50, 5)
    assert conv_output_shape((25, 50, 5), (1, 1, 3), (1, 1, 2), (0, 0, 0), one) == (25, 50, 2)


def test_tap_order_is_row_major_over_k0_k1_k2():
    """Weight only at tap (k0, k1, k2): output p_out reads p_in = p_out * s - pad + k."""
    centre = torch.tensor([4, 5, 6])
    for k in itertools.product(range(3), range(3), range(3)):
        k = torch.tensor(k)
        subm = SubMConv3d(1, 1, 3, padding=1)
        subm.weight.data.zero_()
        subm.weight.data[k[0], k[1], k[2], 0, 0] = 1.0
        coords = torch.stack([torch.cat([torch.zeros(1, dtype=torch.long), centre]),
                              torch.cat([torch.zeros(1, dtype=torch.long), centre + k - 1])])
        coords = torch.unique(coords, dim=0)
        feats = 1.0 + torch.arange(len(coords), dtype=torch.float32)[:, None]
        out = subm(SparseTensor(feats, coords, SHAPE, 1))
        row = int((coords[:, 1:] == centre).all(1).nonzero())
        src = int((coords[:, 1:] == centre + k - 1).all(1).nonzero())
        assert out.features[row, 0].item() == feats[src, 0].item()

        strided = SparseConv3d(1, 1, 3, stride=2, padding=0)
        strided.weight.data.zero_()
        strided.weight.data[k[0], k[1], k[2], 0, 0] = 1.0
        res = strided(SparseTensor(torch.ones(1, 1), torch.cat([torch.zeros(1, dtype=torch.long), centre])[None],
                                   SHAPE, 1))
        hit = res.coords[res.features[:, 0] != 0, 1:]
        if bool(((centre - k) % 2 == 0).all()):
            assert hit.tolist() == [((centre - k) // 2).tolist()]
        else:
            assert hit.numel() == 0


@pytest.mark.parametrize("exportable", [False, True], ids=["eager", "export"])
def test_empty_input(exportable):
    x = SparseTensor(torch.zeros(0, 3), torch.zeros(0, 4, dtype=torch.long), SHAPE, 1)
    for conv in (SubMConv3d(3, 5, 3, padding=1, exportable=exportable),
                 SparseConv3d(3, 5, 3, stride=2, padding=1, exportable=exportable)):
        for grad in (True, False):
            with torch.set_grad_enabled(grad):
                out = conv(x)
            assert out.features.shape == (0, 5)
            assert out.dense().abs().sum() == 0


def test_chunked_gather_equals_single_block(monkeypatch):
    """``gather_matmul``: the eager formulation's row chunks equal the export formulation's
    single block, in the function and through a training-mode conv."""
    coords, feats = random_sites(2, n=400)
    conv = SubMConv3d(3, 6, 3, padding=1)
    x = SparseTensor(feats, coords, SHAPE, 2)
    one = conv(x).features
    rules = sc.tap_rules(coords, x, *conv.geometry())
    w = sc.plane_major_weight(conv.weight.detach())
    single = sc.gather_matmul(feats, rules, w, exportable=True)
    monkeypatch.setattr(kernels, "GATHER_BLOCK_ELEMENTS", 27 * 3 * 5)
    assert kernels.block_rows(27 * 3) < len(coords)
    chunked = conv(SparseTensor(feats, coords, SHAPE, 2)).features
    torch.testing.assert_close(chunked, one, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(sc.gather_matmul(feats, rules, w), single, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(single, one.detach(), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("exportable", [False, True], ids=["eager", "export"])
def test_gradients_match_dense(exportable):
    coords, feats = random_sites(3)
    feats.requires_grad_(True)
    conv = SparseConv3d(3, 4, 3, stride=2, padding=(1, 1, 0), exportable=exportable)
    out = conv(SparseTensor(feats, coords, SHAPE, 2)).dense()
    (out * torch.linspace(-1, 1, out.numel()).reshape(out.shape)).sum().backward()
    g_w, g_f = conv.weight.grad.clone(), feats.grad.clone()
    conv.weight.grad, feats.grad = None, None
    ref, _ = dense_reference(conv, coords, feats, SHAPE, 2)
    (ref * torch.linspace(-1, 1, ref.numel()).reshape(ref.shape)).sum().backward()
    torch.testing.assert_close(conv.weight.grad, g_w, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(feats.grad, g_f, rtol=1e-4, atol=1e-5)


def test_weight_layout_is_vendored_spconv():
    conv = SparseConv3d(5, 7, (1, 1, 3), stride=(1, 1, 2))
    assert tuple(conv.weight.shape) == (1, 1, 3, 5, 7)
    assert list(conv.state_dict()) == ["weight"]


def test_forward_fused_equals_conv_then_affine():
    coords, feats = random_sites(6, n=300)
    for conv in (SubMConv3d(3, 5, 3, padding=1), SparseConv3d(3, 5, 3, stride=2, padding=1, bias=True)):
        scale, shift = torch.rand(5) + 0.5, torch.randn(5)
        ref = conv(SparseTensor(feats, coords, SHAPE, 2))
        got = conv(SparseTensor(feats, coords, SHAPE, 2), scale, shift)
        assert torch.equal(got.coords, ref.coords)
        torch.testing.assert_close(got.features, ref.features * scale + shift, rtol=1e-5, atol=1e-5)


@pytest.fixture(params=["mkl", "onednn"])
def planned_paths(request, monkeypatch):
    """Eager inference path with every plan group kept (no merging of small groups) and
    either GEMM backend forced."""
    monkeypatch.setattr(sc, "PLAN_MIN_ROWS", 1)
    if request.param == "onednn":
        if kernels.ONEDNN_LINEAR is None:
            pytest.fail("this PyTorch build has no oneDNN linear; the onednn path is untested")
        monkeypatch.setattr(kernels, "ONEDNN_MIN_CHANNELS", 1)
        monkeypatch.setattr(kernels, "ONEDNN_MIN_ROWS", 0)
    else:
        monkeypatch.setattr(kernels, "ONEDNN_MIN_CHANNELS", 1 << 30)
    return request.param


@pytest.mark.parametrize(("cls", "kw"), CASES)
def test_planned_inference_matches_dense(cls, kw, planned_paths):
    """The eager no-grad path (plane-span groups, reused gather buffer, out= GEMMs) on the
    same rules as the dense reference, with several groups present."""
    coords, feats = random_sites(1, n=400)
    conv = cls(3, 4, **kw)
    with torch.no_grad():
        x = SparseTensor(feats, coords, SHAPE, 2)
        out = conv(x)
        ref, _ = dense_reference(conv, coords, feats, SHAPE, 2)
    torch.testing.assert_close(out.dense(), ref, rtol=1e-5, atol=1e-5)
    if conv.subm and conv.kernel_size[2] == 3:
        plan = x.cache[("plan", *conv.geometry())]
        assert len(plan.groups) > 1
        assert plan.inverse is not None


def test_plan_groups_skip_absent_planes():
    """A row gathers only the planes (along k2) between its first and last active one:
    site 0 has neighbours below (site 2) and above (site 1), site 1 only below, site 2 only
    above, site 3 none."""
    coords = torch.tensor([[0, 4, 4, 4], [0, 4, 4, 5], [0, 5, 5, 3], [0, 1, 1, 1]])
    x = SparseTensor(torch.ones(4, 1), coords, SHAPE, 1)
    rules = sc.tap_rules(coords, x, (3, 3, 3), (1, 1, 1), (1, 1, 1), (1, 1, 1), dtype=torch.int32)
    plan = sc.TapPlan(rules, 4, 3, min_rows=1)
    spans = {}
    for a, b, lo, hi, sub in plan.groups:
        for row in plan.order[a:b].tolist():
            spans[row] = (lo, hi)
        assert sub.shape == (b - a, hi - lo)
    assert spans == {0: (0, 27), 1: (0, 18), 2: (9, 27), 3: (9, 18)}
    merged = sc.TapPlan(rules, 4, 3, min_rows=2)
    assert [(a, b, lo, hi) for a, b, lo, hi, _ in merged.groups] == [(0, 4, 0, 27)]
    assert merged.order is None


def test_planned_epilogue_and_chaining(planned_paths):
    """Fused bias + residual + ReLU equal the separate ops, and a planned output (a view
    with a zero row after it) feeds the next conv unchanged."""
    coords, feats = random_sites(4, n=500)
    c1, c2 = SubMConv3d(3, 6, 3, padding=1), SubMConv3d(6, 3, 3, padding=1)
    scale, shift = torch.rand(6) + 0.5, torch.randn(6)
    with torch.no_grad():
        y = c1(SparseTensor(feats, coords, SHAPE, 2), scale, shift, relu=True)
        assert y.features._base is not None
        assert not y.features._base[-1].any()
        z = c2(y, residual=feats, relu=True)
    ref1 = torch.relu(c1(SparseTensor(feats, coords, SHAPE, 2)).features * scale + shift)
    ref2 = torch.relu(c2(SparseTensor(ref1, coords, SHAPE, 2)).features + feats)
    torch.testing.assert_close(y.features, ref1, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(z.features, ref2, rtol=1e-5, atol=1e-5)


def test_packed_weights_follow_weight_updates(monkeypatch):
    """oneDNN weights packed in an earlier call are not reused after the weight changes."""
    if kernels.ONEDNN_LINEAR is None:
        pytest.fail("this PyTorch build has no oneDNN linear")
    monkeypatch.setattr(kernels, "ONEDNN_MIN_CHANNELS", 1)
    monkeypatch.setattr(kernels, "ONEDNN_MIN_ROWS", 0)
    coords, feats = random_sites(5, n=300)
    conv = SubMConv3d(3, 4, 3, padding=1)
    with torch.no_grad():
        first = conv(SparseTensor(feats, coords, SHAPE, 2)).features.clone()
        conv.weight.mul_(2)
        second = conv(SparseTensor(feats, coords, SHAPE, 2)).features
    torch.testing.assert_close(second, 2 * first, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(("cls", "kw"), CASES)
def test_export_span_groups_match_gather(cls, kw):
    """The export formulation's grouping (every plane span a group, NonZero rows, inverse
    gather) equals the single padded block, with bias, residual and ReLU."""
    coords, feats = random_sites(2, n=300)
    conv = cls(3, 4, **kw)
    x = SparseTensor(feats, coords, SHAPE, 2)
    geom = conv.geometry()
    out = coords if conv.subm else sc.strided_output_coords(x, *geom)[0]
    rules = sc.tap_rules(out, x, *geom)
    w = sc.plane_major_weight(conv.weight.detach())
    bias, residual = torch.randn(4), torch.randn(len(out), 4)
    groups, inverse = sc.span_groups(rules, len(feats), conv.kernel_size[2])
    if conv.kernel_size[2] == 3:
        assert len(groups) == 6
        assert inverse is not None
        assert sorted(torch.cat([g[0] for g in groups]).tolist()) == list(range(len(out)))
    ref = torch.relu(sc.gather_matmul(feats, rules, w) + bias + residual)
    got = sc.grouped_matmul(feats, groups, inverse, w, bias, residual, relu=True)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
    plain = sc.grouped_matmul(feats, groups, inverse, w, bias, relu=True)
    torch.testing.assert_close(plain, torch.relu(sc.gather_matmul(feats, rules, w) + bias),
                               rtol=1e-5, atol=1e-5)


def test_planned_convs_in_concurrent_threads_match_sequential():
    """Two threads running planned convs on different sites at once get the results of
    sequential calls."""
    import threading

    conv = SubMConv3d(3, 8, 3, padding=1)
    inputs = [random_sites(seed, n=600) for seed in (6, 7)]
    with torch.no_grad():
        expected = [conv(SparseTensor(f, c, SHAPE, 2)).features.clone() for c, f in inputs]
    got, errors = [[], []], []

    def work(i):
        try:
            with torch.no_grad():
                for _ in range(20):
                    c, f = inputs[i]
                    got[i].append(conv(SparseTensor(f, c, SHAPE, 2)).features.clone())
        except Exception as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for i in (0, 1):
        for out in got[i]:
            assert torch.equal(out, expected[i])


@pytest.mark.parametrize(("cls", "kw"), [c for c in CASES if c[0] is SparseConv3d])
def test_export_output_sites_equal_eager(cls, kw):
    """The max-pool formulation of strided output sites (export) lists the same sites, in
    the same order, as the eager OR of strided slices."""
    conv = cls(3, 4, **kw)
    for seed in (8, 9):
        coords, feats = random_sites(seed, n=300)
        geom = conv.geometry()
        eager, shape = sc.strided_output_coords(SparseTensor(feats, coords, SHAPE, 2), *geom)
        export, export_shape = sc.strided_output_coords(SparseTensor(feats, coords, SHAPE, 2), *geom,
                                                        exportable=True)
        assert export_shape == shape
        assert len(eager) > 0
        assert torch.equal(export, eager)


@pytest.mark.parametrize(("cls", "kw"), CASES)
def test_export_formulation_equals_eager(cls, kw, planned_paths):
    """Inference (no grad) of one conv built in both formulations, same weights: the planned
    eager path (several plan groups, either GEMM backend) and the export path (max-pool
    sites, span groups) give the same sites in the same order and the same features, plain
    and with folded affine, residual and ReLU; chained through a second conv too."""
    eager, export = pair(cls, kw, 3, 4, bias=True)
    coords, feats = random_sites(10, n=400)
    scale, shift = torch.rand(4) + 0.5, torch.randn(4)
    with torch.no_grad():
        a = eager(SparseTensor(feats, coords, SHAPE, 2))
        b = export(SparseTensor(feats, coords, SHAPE, 2))
        assert torch.equal(a.coords, b.coords)
        assert a.spatial_shape == b.spatial_shape
        torch.testing.assert_close(a.features, b.features, rtol=1e-5, atol=1e-5)
        residual = torch.randn(len(a.coords), 4)
        a2 = eager(SparseTensor(feats, coords, SHAPE, 2), scale, shift, residual=residual, relu=True)
        b2 = export(SparseTensor(feats, coords, SHAPE, 2), scale, shift, residual=residual, relu=True)
        torch.testing.assert_close(a2.features, b2.features, rtol=1e-5, atol=1e-5)
        assert (a2.features > 0).any()
        assert (a2.features == 0).any()
        nxt_eager, nxt_export = pair(SubMConv3d, dict(kernel_size=3, padding=1), 4, 5)
        torch.testing.assert_close(nxt_eager(a2).features, nxt_export(b2).features, rtol=1e-5, atol=1e-5)


def test_planned_convs_alternate_between_inference_mode_and_no_grad():
    """The gather workspace made under inference_mode is an inference tensor; a later
    no_grad call must not write into it. Runs in a new thread: a fresh workspace."""
    import threading

    conv = SubMConv3d(3, 8, 3, padding=1)
    c, f = random_sites(8, n=600)
    with torch.no_grad():
        expected = conv(SparseTensor(f, c, SHAPE, 2)).features.clone()
    got, errors = [], []

    def work():
        try:
            for mode in (torch.inference_mode, torch.no_grad, torch.inference_mode, torch.no_grad):
                with mode():
                    got.append(conv(SparseTensor(f, c, SHAPE, 2)).features.clone())
        except RuntimeError as exc:
            errors.append(exc)

    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert not errors, errors
    for g in got:
        torch.testing.assert_close(g, expected, rtol=0, atol=0)
