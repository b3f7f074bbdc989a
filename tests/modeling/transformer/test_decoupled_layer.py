"""MapTRv2 decoupled decoder layer: official keys, one2one/one2many mask, stack, ONNX export."""
import ast
import json

import numpy as np
import pytest
import torch
from torch import nn

from admap.config.translate import DECOUPLED_LAYER, decoder_kwargs
from admap.deploy.onnx_export import export_onnx_graph
from admap.golden import Fixture
from admap.modeling.transformer.decoder import DecoderLayer, MapTRDecoder
from admap.modeling.transformer.decoupled_layer import DecoupledDetrTransformerDecoderLayer, one2many_attn_mask
from admap.modeling.transformer.head import reg_branch
from tests import REPO

C, HEADS, ONE, MANY, PTS, B, H, W = 32, 4, 3, 4, 3, 2, 4, 5
FIXTURE = "maptrv2_decoder"


def _randomize(module: nn.Module, seed: int = 0) -> nn.Module:
    """Random weights everywhere, biases and LayerNorm affine included (nothing trivial)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            scale = 0.5 if "sampling_offsets" in name else 0.2
            offset = 1.0 if "norms." in name and name.endswith("weight") else 0.0
            p.copy_(torch.randn(p.shape, generator=gen) * scale + offset)
    return module


def _layer(num_vec_one2many=MANY, seed=0) -> DecoupledDetrTransformerDecoderLayer:
    torch.manual_seed(seed)
    layer = DecoupledDetrTransformerDecoderLayer(
        C, HEADS, 2 * C, num_vec_one2one=ONE, num_vec_one2many=num_vec_one2many,
        num_pts_per_vec=PTS, num_points=2)
    return _randomize(layer, seed).eval()


def _inputs(num_vec=ONE + MANY, seed=1):
    gen = torch.Generator().manual_seed(seed)
    q = torch.randn(num_vec * PTS, B, C, generator=gen)
    return (q, torch.randn(q.shape, generator=gen), torch.randn(H * W, B, C, generator=gen),
            torch.rand(B, num_vec * PTS, 1, 2, generator=gen), [(H, W)])


def _fixture(golden_root) -> Fixture:
    path = golden_root / FIXTURE
    if not (path / "meta.json").exists():
        pytest.fail(f"golden fixture {FIXTURE} missing under {golden_root}")
    return Fixture.load(path)


def test_layer_and_stack_load_fixture_state_dict_strictly(golden_root):
    fixture = _fixture(golden_root)
    kw = decoder_kwargs(fixture.kwargs)
    assert kw["layer_type"] == DECOUPLED_LAYER
    assert (kw["num_vec_one2one"], kw["num_vec_one2many"], kw["num_pts_per_vec"]) == (6, 12, 5)
    decoder = MapTRDecoder(**kw)
    assert all(isinstance(layer, DecoupledDetrTransformerDecoderLayer) for layer in decoder.layers)
    layer_sd = {k.removeprefix("layers.0."): v for k, v in fixture.state_dict.items()
                if k.startswith("layers.0.")}
    decoder.layers[0].load_state_dict(layer_sd, strict=True)
    stack_sd = {k: v for k, v in fixture.state_dict.items() if k.startswith("layers.")}
    decoder.load_state_dict(stack_sd, strict=True)
    assert set(decoder.state_dict()) == set(stack_sd)  # the mask buffer is not a checkpoint key


def test_config_mask_is_the_fixture_mask(golden_root):
    fixture = _fixture(golden_root)
    want = fixture.input("self_attn_mask")
    assert torch.equal(one2many_attn_mask(6, 12), want)
    layer = MapTRDecoder(**decoder_kwargs(fixture.kwargs)).layers[0]
    assert torch.equal(layer.instance_attn_mask(18), want)
    assert layer.instance_attn_mask(6) is None  # inference: one2one queries only
    with pytest.raises(ValueError, match=r"7 instances; the layer is configured for 6 one2one \(\+ 12 one2many\)"):
        layer.instance_attn_mask(7)


def test_mask_blocks_one2many_from_one2one():
    layer = _layer()
    q, pos, value, ref, shapes = _inputs()
    split = ONE * PTS
    with torch.no_grad():
        base = layer(q, pos, value, ref, shapes)
        # other one2many queries, positions and reference points: one2one rows unchanged
        q2, pos2, ref2 = q.clone(), pos.clone(), ref.clone()
        q2[split:] = torch.randn_like(q2[split:]) * 3
        pos2[split:] = torch.randn_like(pos2[split:])
        ref2[:, split:] = torch.rand_like(ref2[:, split:])
        out = layer(q2, pos2, value, ref2, shapes)
        assert (out[:split] - base[:split]).abs().max() <= 1e-6
        assert (out[split:] - base[split:]).abs().max() > 1e-2
        # another one2one instance: the other one2one instances see it, one2many ones do not
        q3 = q.clone()
        q3[:PTS] = torch.randn_like(q3[:PTS]) * 3
        out = layer(q3, pos, value, ref, shapes)
        assert (out[PTS:split] - base[PTS:split]).abs().max() > 1e-2
        assert (out[split:] - base[split:]).abs().max() <= 1e-6
        # without the mask the groups do mix
        unmasked = layer(q2, pos2, value, ref2, shapes,
                         self_attn_mask=torch.zeros(ONE + MANY, ONE + MANY, dtype=torch.bool))
        assert (unmasked[:split] - base[:split]).abs().max() > 1e-2


def test_one2one_only_run_equals_one2one_slice():
    """MapTRv2 inference drops the one2many queries: exact, thanks to the mask."""
    layer = _layer()
    q, pos, value, ref, shapes = _inputs()
    split = ONE * PTS
    with torch.no_grad():
        full = layer(q, pos, value, ref, shapes)
        alone = layer(q[:split], pos[:split], value, ref[:, :split], shapes)
    assert (alone - full[:split]).abs().max() <= 1e-6


def test_stack_keeps_one2one_independent_of_one2many():
    torch.manual_seed(0)
    decoder = _randomize(MapTRDecoder(2, layer_type=DECOUPLED_LAYER, embed_dims=C, num_heads=HEADS,
                                      feedforward_channels=2 * C, num_vec_one2one=ONE,
                                      num_vec_one2many=MANY, num_pts_per_vec=PTS, num_points=2))
    regs = _randomize(nn.ModuleList([reg_branch(C) for _ in range(2)]), seed=3)
    decoder.eval()
    q, pos, value, ref, shapes = _inputs()
    ref = ref[:, :, 0]
    split = ONE * PTS
    with torch.no_grad():
        states, refs = decoder(q, pos, value, ref, shapes, reg_branches=regs)
        q2, ref2 = q.clone(), ref.clone()
        q2[split:] += 2.0
        ref2[:, split:] = torch.rand_like(ref2[:, split:])
        states2, refs2 = decoder(q2, pos, value, ref2, shapes, reg_branches=regs)
    assert states.shape == (2, (ONE + MANY) * PTS, B, C)
    assert refs.shape == (2, B, (ONE + MANY) * PTS, 2)
    assert (states2[:, :split] - states[:, :split]).abs().max() <= 1e-6
    assert (refs2[:, :, :split] - refs[:, :, :split]).abs().max() <= 1e-6
    assert (states2[:, split:] - states[:, split:]).abs().max() > 1e-2


def test_without_one2many_queries():
    layer = _layer(num_vec_one2many=0)
    assert layer.instance_attn_mask(ONE) is None
    q, pos, value, ref, shapes = _inputs(num_vec=ONE)
    # head-style inputs: one query set expanded over the batch (not contiguous)
    q, pos = q[:, :1].expand(-1, B, -1), pos[:, :1].expand(-1, B, -1)
    with torch.no_grad():
        out = layer(q, pos, value, ref, shapes)
    assert out.shape == (ONE * PTS, B, C)
    assert torch.isfinite(out).all()
    with pytest.raises(ValueError, match="queries are not instances of 3 points"):
        layer(q[:-1], pos[:-1], value, ref[:, :-1], shapes)


def test_admap_config_still_builds_admap_layers(golden_root):
    meta = json.loads((golden_root / "decoder" / "meta.json").read_text())
    kw = decoder_kwargs(meta["module_kwargs"])
    assert kw["layer_type"] == "CustomDetrTransformerDecoderLayer"
    assert all(type(layer) is DecoderLayer for layer in MapTRDecoder(**kw).layers)
    bad = json.loads(json.dumps(meta["module_kwargs"]))
    bad["transformerlayers"]["type"] = DECOUPLED_LAYER  # ADMap attentions / order: rejected
    with pytest.raises(ValueError, match=r"unsupported operation_order .* for DecoupledDetrTransformerDecoderLayer"):
        decoder_kwargs(bad)


def test_no_data_dependent_calls():
    tree = ast.parse((REPO / "admap/modeling/transformer/decoupled_layer.py").read_text())
    calls = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
    assert not calls & {"equal", "item", "tolist", "nonzero", "masked_select"}, calls


def test_decoupled_layer_dynamo_onnx_matches_torch(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    onnx = pytest.importorskip("onnx")

    class _Layer(nn.Module):
        def __init__(self, layer):
            super().__init__()
            self.layer = layer

        def forward(self, query, query_pos, value, reference_points):
            return self.layer(query, query_pos, value, reference_points, [(H, W)])

    model = _Layer(_layer()).eval()
    q, pos, value, ref, _ = _inputs()
    path = tmp_path / "decoupled_layer.onnx"
    export_onnx_graph(model, (q, pos, value, ref), path,
                      input_names=["query", "query_pos", "value", "reference_points"])
    ops = {n.op_type for n in onnx.load(str(path)).graph.node}
    assert "GridSample" in ops
    assert not ops & {"If", "Loop", "Scan", "NonZero"}, ops
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    for seed in (1, 5):  # also inputs other than the traced ones
        q, pos, value, ref, _ = _inputs(seed=seed)
        feed = dict(zip([i.name for i in sess.get_inputs()], (t.numpy() for t in (q, pos, value, ref))))
        got = sess.run(None, feed)[0]
        with torch.no_grad():
            want = model(q, pos, value, ref).numpy()
        assert got.shape == want.shape
        assert np.abs(got - want).max() <= 1e-4
