"""Attention, deformable attention, IIA, decoder, MPN, fuser and coder at tiny sizes."""
import ast

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from admap.modeling.fuser import ConvFuser
from admap.modeling.transformer.attention import MultiheadAttention
from admap.modeling.transformer.coder import MapTRNMSFreeCoder
from admap.modeling.transformer.decoder import MapTRDecoder, inverse_sigmoid
from admap.modeling.transformer.deformable_attention import CustomMSDeformableAttention
from admap.modeling.transformer.head import reg_branch
from admap.modeling.transformer.instance_attention import CustomInstanceSelfAttention
from admap.modeling.transformer.neck import FastPN
from tests import REPO

C, HEADS, VEC, PTS, B = 32, 4, 5, 3, 2
MODULE_FILES = ["transformer/attention.py", "transformer/deformable_attention.py",
                "transformer/instance_attention.py", "transformer/decoder.py", "transformer/neck.py",
                "fuser.py", "transformer/coder.py", "transformer/head.py"]


def _randomize_bn(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.running_mean.normal_(0, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.normal_(0, 0.1)


def test_no_data_dependent_equal_branch():
    """No ``torch.equal`` / ``Tensor.equal`` call in the code (docstrings may mention it)."""
    root = REPO / "admap" / "modeling"
    for name in MODULE_FILES:
        tree = ast.parse((root / name).read_text())
        calls = [n for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr == "equal"]
        assert not calls, f"{name}: .equal used at line {calls[0].lineno}"


@pytest.mark.parametrize("same_kv", [True, False])
def test_mha_matches_torch_reference(same_kv):
    torch.manual_seed(0)
    ours = MultiheadAttention(C, HEADS, dropout=0.1).eval()
    ref = nn.MultiheadAttention(C, HEADS, dropout=0.1).eval()
    ref.load_state_dict({k.removeprefix("attn."): v for k, v in ours.state_dict().items()})
    nn.init.normal_(ours.attn.in_proj_bias)
    ref.in_proj_bias.data.copy_(ours.attn.in_proj_bias.data)
    q, pos = torch.randn(7, B, C), torch.randn(7, B, C)
    k = torch.randn(9, B, C)
    v = k if same_kv else torch.randn(9, B, C)
    kpos = torch.randn(9, B, C)
    mask = torch.rand(7, 9) > 0.7
    mask[:, 0] = False
    got = ours(q, k, v, query_pos=pos, key_pos=kpos, attn_mask=mask)
    want = q + ref(q + pos, k + kpos, v, attn_mask=mask)[0]
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    # self-attention: key defaults to query, key_pos to query_pos, value gets no pos
    got = ours(q, query_pos=pos)
    want = q + ref(q + pos, q + pos, q)[0]
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_mha_dropout_only_in_training():
    torch.manual_seed(0)
    mha = MultiheadAttention(C, HEADS, dropout=0.5)
    q = torch.randn(6, B, C)
    mha.eval()
    assert torch.equal(mha(q), mha(q))
    mha.train()
    assert not torch.allclose(mha(q), mha(q))


def _bilinear_zero_pad(img, x, y):
    """img (D, H, W); pixel-space x, y with centres at integer + 0.5 -> (D,)."""
    d, h, w = img.shape
    x, y = x - 0.5, y - 0.5
    x0, y0 = int(torch.floor(x)), int(torch.floor(y))
    out = torch.zeros(d)
    for yy in (y0, y0 + 1):
        for xx in (x0, x0 + 1):
            wgt = (1 - abs(x - xx)) * (1 - abs(y - yy))
            if 0 <= xx < w and 0 <= yy < h:
                out += wgt * img[:, yy, xx]
    return out


def test_msda_matches_naive_bilinear_sampling():
    torch.manual_seed(0)
    h, w, nq, points = 5, 4, 6, 3
    attn = CustomMSDeformableAttention(C, HEADS, num_levels=1, num_points=points, dropout=0.0).eval()
    nn.init.normal_(attn.sampling_offsets.weight, std=0.3)
    nn.init.normal_(attn.attention_weights.weight, std=0.3)
    query, pos, value = torch.randn(nq, 1, C), torch.randn(nq, 1, C), torch.randn(h * w, 1, C)
    ref_pts = torch.rand(1, nq, 1, 2)
    got = attn(query, value, ref_pts, [(h, w)], query_pos=pos)

    q = (query + pos)[:, 0]
    v = attn.value_proj(value[:, 0]).view(h, w, HEADS, C // HEADS).permute(2, 3, 0, 1)
    off = attn.sampling_offsets(q).view(nq, HEADS, points, 2)
    wts = attn.attention_weights(q).view(nq, HEADS, points).softmax(-1)
    out = torch.zeros(nq, HEADS, C // HEADS)
    for i in range(nq):
        for hd in range(HEADS):
            for p in range(points):
                lx = ref_pts[0, i, 0, 0] + off[i, hd, p, 0] / w
                ly = ref_pts[0, i, 0, 1] + off[i, hd, p, 1] / h
                out[i, hd] += wts[i, hd, p] * _bilinear_zero_pad(v[hd], lx * w, ly * h)
    want = attn.output_proj(out.reshape(nq, C))[:, None] + query
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_msda_rejects_wrong_spatial_shape():
    attn = CustomMSDeformableAttention(C, HEADS, num_levels=1)
    with pytest.raises(ValueError, match=r"spatial_shapes \[\(3, 4\)\] do not cover 10 values"):
        attn(torch.randn(4, 1, C), torch.randn(10, 1, C), torch.rand(1, 4, 1, 2), [(3, 4)])


def _iia():
    torch.manual_seed(0)
    iia = CustomInstanceSelfAttention(C, HEADS, num_instance=VEC, num_pts=PTS, dropout=0.3)
    _randomize_bn(iia)
    nn.init.normal_(iia.in_proj_bias, std=0.1)
    return iia


def test_iia_shape_and_instance_permutation_equivariance():
    iia = _iia().eval()
    q, pos = torch.randn(VEC * PTS, B, C), torch.randn(VEC * PTS, B, C)
    out = iia(q, pos)
    assert out.shape == q.shape
    perm = torch.tensor([3, 0, 4, 1, 2])
    rows = (perm[:, None] * PTS + torch.arange(PTS)).flatten()
    torch.testing.assert_close(iia(q[rows], pos[rows]), out[rows], atol=1e-5, rtol=1e-5)
    # samples of the batch do not mix
    torch.testing.assert_close(iia(q[:, :1], pos[:, :1]), out[:, :1], atol=1e-5, rtol=1e-5)


def test_iia_dropout_only_in_training():
    iia = _iia()
    q, pos = torch.randn(VEC * PTS, B, C), torch.randn(VEC * PTS, B, C)
    iia.eval()
    assert torch.equal(iia(q, pos), iia(q, pos))
    iia.train()
    for m in iia.modules():
        if isinstance(m, nn.BatchNorm1d):
            m.eval()
    assert not torch.allclose(iia(q, pos), iia(q, pos))
    iia.dropout = 0.0
    train_out = iia(q, pos)
    iia.eval()
    torch.testing.assert_close(train_out, iia(q, pos))


def test_iia_state_dict_keys():
    keys = set(CustomInstanceSelfAttention(C, HEADS, VEC, PTS).state_dict())
    for k in ("in_proj_weight", "in_proj_bias", "out_proj.weight", "out_proj_instance.bias",
              "instance_compress.0.weight", "instance_compress.1.running_var",
              "instance_compress_pos.0.bias", "instance_compress_pos.1.num_batches_tracked"):
        assert k in keys
    assert CustomInstanceSelfAttention(C, HEADS, VEC, PTS).instance_compress[0].weight.shape == (C, PTS * C, 1)


def _decoder(num_layers=2, dropout=0.2):
    torch.manual_seed(0)
    dec = MapTRDecoder(num_layers, embed_dims=C, num_heads=HEADS, feedforward_channels=2 * C,
                       num_vec=VEC, num_pts=PTS, num_points=2, dropout=dropout)
    _randomize_bn(dec)
    regs = nn.ModuleList([reg_branch(C) for _ in range(num_layers)])
    return dec, regs


def _decoder_inputs(h=4, w=3):
    q = torch.randn(VEC * PTS, B, C)
    return q, torch.randn_like(q), torch.randn(h * w, B, C), torch.rand(B, VEC * PTS, 2), [(h, w)]


def test_decoder_layer_keys():
    dec, _ = _decoder()
    keys = set(dec.state_dict())
    for k in ("layers.0.attentions.0.attn.in_proj_weight", "layers.0.attentions.0.attn.out_proj.bias",
              "layers.1.attentions.1.sampling_offsets.weight", "layers.1.attentions.1.value_proj.bias",
              "layers.0.attentions.2.out_proj_instance.weight", "layers.0.ffns.0.layers.0.0.weight",
              "layers.0.ffns.0.layers.1.bias", "layers.1.norms.3.weight"):
        assert k in keys
    assert not any(k.startswith("layers.2.") for k in keys)


def test_decoder_refinement_and_detach():
    dec, regs = _decoder()
    dec.eval()
    q, pos, value, ref, shapes = _decoder_inputs()
    ref.requires_grad_(True)
    states, refs, pts = dec(q, pos, value, ref, shapes, reg_branches=regs, return_points=True)
    assert states.shape == (2, VEC * PTS, B, C)
    assert refs.shape == (2, B, VEC * PTS, 2)
    assert not refs.requires_grad
    assert pts.requires_grad
    torch.testing.assert_close(refs, pts.detach())
    expected0 = (regs[0](states[0].permute(1, 0, 2)) + inverse_sigmoid(ref)).sigmoid()
    torch.testing.assert_close(pts[0], expected0)
    expected1 = (regs[1](states[1].permute(1, 0, 2)) + inverse_sigmoid(refs[0])).sigmoid()
    torch.testing.assert_close(pts[1], expected1)
    # without reg branches the reference points stay put
    _, refs_fixed = dec(q, pos, value, ref, shapes)
    torch.testing.assert_close(refs_fixed, ref.detach()[None].expand(2, -1, -1, -1))


def test_decoder_dropout_only_in_training():
    dec, regs = _decoder()
    inputs = _decoder_inputs()
    dec.eval()
    a, _ = dec(*inputs, reg_branches=regs)
    assert torch.equal(a, dec(*inputs, reg_branches=regs)[0])
    dec.train()
    for m in dec.modules():
        if isinstance(m, nn.BatchNorm1d):
            m.eval()
    assert not torch.allclose(dec(*inputs, reg_branches=regs)[0], a)


def test_inverse_sigmoid_is_clamped():
    x = torch.tensor([-0.5, 0.0, 0.5, 1.0, 2.0])
    y = inverse_sigmoid(x)
    assert torch.isfinite(y).all()
    torch.testing.assert_close(y[2], torch.tensor(0.0))
    torch.testing.assert_close(y[1], torch.log(torch.tensor(1e-5)))


def _neck(test_mode=False):
    torch.manual_seed(0)
    neck = FastPN(16, [16, 32], [1, 1], [1, 2], test_mode=test_mode)
    _randomize_bn(neck)
    return neck.eval()


def test_fastpn_outputs_and_deploy_path():
    neck = _neck()
    x = torch.randn(1, 16, 8, 6)
    outs = neck(x)
    assert len(outs) == neck.num_outputs == 3
    assert all(o.shape == x.shape for o in outs)
    assert torch.equal(neck.forward_deploy(x), outs[-1])
    torch.testing.assert_close(
        outs[-1], neck.channel_compress(torch.cat(outs[:2], dim=1)))
    assert neck.blocks[0][1].eps == 1e-3
    assert neck.channel_compress[1].eps == 1e-5
    assert neck.deblocks[1][0].weight.shape == (32, 16, 2, 2)


def test_fastpn_test_mode_returns_only_compressed():
    full, test = _neck(False), _neck(True)
    test.load_state_dict(full.state_dict())
    x = torch.randn(1, 16, 8, 6)
    outs = test(x)
    assert len(outs) == test.num_outputs == 1
    assert torch.equal(outs[0], full(x)[-1])


def test_convfuser():
    torch.manual_seed(0)
    fuser = ConvFuser([8, 4], 8)
    _randomize_bn(fuser)
    fuser.eval()
    cam, lidar = torch.randn(1, 8, 5, 4), torch.randn(1, 4, 5, 4)
    want = F.relu(fuser[1](F.conv2d(torch.cat([cam, lidar], 1), fuser[0].weight, padding=1)))
    torch.testing.assert_close(fuser([cam, lidar]), want)
    assert set(fuser.state_dict()) == {"0.weight", "1.weight", "1.bias", "1.running_mean",
                                       "1.running_var", "1.num_batches_tracked"}


def test_coder_topk_labels_boxes_and_range_mask():
    coder = MapTRNMSFreeCoder([-15, -30, -10, 15, 30, 10], [-20, -35, -20, -35, 20, 35, 20, 35],
                              max_num=4, num_classes=3)
    logits = torch.full((1, 3, 3), -10.0)
    logits[0, 2, 1], logits[0, 0, 2], logits[0, 1, 0], logits[0, 0, 0] = 4.0, 3.0, 2.0, 1.0
    pts = torch.rand(1, 3, 5, 2) * 0.5 + 0.25
    pts[0, 1, 2] = torch.tensor([1.3, 0.5])  # x = 24 m: outside the +-20 m range
    out = coder.decode(logits, pts)
    assert out["labels"].dtype == torch.int64
    assert out["labels"].tolist() == [[1, 2, 0, 0]]
    torch.testing.assert_close(out["scores"], torch.tensor([[4.0, 3.0, 2.0, 1.0]]).sigmoid())
    want_pts = pts[0, [2, 0, 1, 0]] * torch.tensor([30.0, 60.0]) + torch.tensor([-15.0, -30.0])
    torch.testing.assert_close(out["pts"][0], want_pts)
    want_box = torch.cat([want_pts.amin(1), want_pts.amax(1)], dim=-1)
    torch.testing.assert_close(out["bboxes"][0], want_box, atol=1e-5, rtol=0)
    assert out["valid"].tolist() == [[True, True, False, True]]
    kept = coder.to_list(out)[0]
    assert kept["labels"].tolist() == [1, 2, 0]
    assert kept["pts"].shape == (3, 5, 2)
