"""MapTRHead: output structure, deploy path == final slice, train/eval, checkpoint layout."""
import pytest
import torch
from torch import nn

from admap.modeling.checkpoint import DEAD_HEAD_PREFIXES
from admap.modeling.transformer.head import MapTRHead
from tests.conftest import GOLDEN

C, VEC, PTS, H, W = 32, 5, 4, 8, 6
NECK = dict(in_channels=C, out_channels=[C, 2 * C], layer_nums=[1, 1], layer_strides=[1, 2])


def tiny_head(neck=NECK, dropout=0.1, **kw):
    torch.manual_seed(0)
    head = MapTRHead(embed_dims=C, num_heads=4, ffn_dims=2 * C, num_layers=2, num_decoders=3,
                     num_vec=VEC, num_pts=PTS, num_classes=3, bev_h=H, bev_w=W, neck=neck,
                     msda_points=2, dropout=dropout, max_num=8, **kw)
    for m in head.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.running_mean.normal_(0, 0.3)
            m.running_var.uniform_(0.5, 2.0)
    return head.eval()


@pytest.fixture(scope="module")
def bev():
    torch.manual_seed(1)
    return torch.randn(2, C, H, W)


def test_forward_shapes(bev):
    out = tiny_head()(bev)
    assert out["all_cls_scores"].shape == (3, 2, 2, VEC, 3)
    assert out["all_pts_preds"].shape == (3, 2, 2, VEC, PTS, 2)
    assert out["all_bbox_preds"].shape == (3, 2, 2, VEC, 4)
    assert out["bev_embed"].shape == (3, 2, C, H, W)
    pts = out["all_pts_preds"]
    assert ((pts > 0) & (pts < 1)).all()
    box = out["all_bbox_preds"]
    torch.testing.assert_close(box[..., 0], (pts[..., 0].amin(-1) + pts[..., 0].amax(-1)) / 2)
    torch.testing.assert_close(box[..., 3], pts[..., 1].amax(-1) - pts[..., 1].amin(-1))


@pytest.mark.parametrize(("neck", "final"), [(NECK, 2), (dict(NECK, test_mode=True), 0), (None, 0)])
def test_forward_deploy_is_final_slice_of_forward(bev, neck, final):
    head = tiny_head(neck)
    assert head.final_stack == final
    with torch.no_grad():
        out = head(bev)
        cls, pts = head.forward_deploy(bev)
    assert out["all_cls_scores"].shape[0] == final + 1
    assert torch.equal(cls, out["all_cls_scores"][final, -1])
    assert torch.equal(pts, out["all_pts_preds"][final, -1])
    # the other stacks really differ (they see other maps / weights)
    if final:
        assert not torch.allclose(out["all_pts_preds"][0, -1], pts)


def test_decode_and_predict(bev):
    head = tiny_head()
    with torch.no_grad():
        cls, pts = head.forward_deploy(bev)
        dec = head.decode(cls, pts)
        preds = head.predict(bev)
    assert dec["scores"].shape == (2, 8)
    assert dec["pts"].shape == (2, 8, PTS, 2)
    assert dec["bboxes"].shape == (2, 8, 4)
    assert dec["valid"].dtype == torch.bool
    assert dec["labels"].dtype == torch.int64
    assert torch.all(dec["scores"][:, :-1] >= dec["scores"][:, 1:])
    assert len(preds) == 2
    assert preds[0]["pts"].shape[1:] == (PTS, 2)
    assert dec["pts"][..., 0].abs().max() <= 15
    assert dec["pts"][..., 1].abs().max() <= 30


def test_train_vs_eval(bev):
    head = tiny_head()
    with torch.no_grad():
        ref = head(bev)["all_pts_preds"]
        head.train()
        for m in head.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.eval()
        noisy = head(bev)["all_pts_preds"]
    assert not torch.allclose(ref, noisy)
    head = tiny_head(dropout=0.0)
    with torch.no_grad():
        ref = head(bev)["all_pts_preds"]
        head.train()
        for m in head.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.eval()
        torch.testing.assert_close(head(bev)["all_pts_preds"], ref)


def test_training_forward_has_gradients(bev):
    head = tiny_head().train()
    out = head(bev)
    (out["all_pts_preds"].sum() + out["all_cls_scores"].sum()).backward()
    assert head.transformer.reference_points.weight.grad.abs().sum() > 0
    assert head.reg_branches[1][-1].weight.grad.abs().sum() > 0
    assert head.transformer.decoder[0].layers[0].attentions[2].in_proj_weight.grad.abs().sum() > 0


def test_encoder_fuser_placement_and_no_dead_modules():
    enc, fus = nn.Conv2d(3, 4, 1), nn.Conv2d(4, 4, 1)
    keys = set(tiny_head(encoder=enc, fuser=fus).state_dict())
    assert {"transformer.encoder.weight", "transformer.fuser.bias"} <= keys
    assert not any(k.startswith(tuple(DEAD_HEAD_PREFIXES)) for k in keys)
    assert not any(k.startswith(("transformer.encoder", "transformer.fuser"))
                   for k in tiny_head().state_dict())


def _paper_keys():
    path = GOLDEN / "keys" / "ADMap_fusion_24e.tsv"
    if not path.exists():
        pytest.fail(f"{path} missing")
    keys = {}
    for line in path.read_text().splitlines():
        name, shape, _ = line.split("\t")
        if name.startswith("pts_bbox_head."):
            keys[name.removeprefix("pts_bbox_head.")] = tuple(int(s) for s in shape.strip("()").split(",") if s.strip())
    return keys


def test_paper_size_key_layout():
    """Every live key of the published fusion checkpoint, with its shape, and nothing else."""
    with torch.device("meta"):
        head = MapTRHead(neck=dict(in_channels=256, out_channels=[256, 512], layer_nums=[5, 5],
                                   layer_strides=[1, 2]))
    ours = {k: tuple(v.shape) for k, v in head.state_dict().items()}
    skip = (*DEAD_HEAD_PREFIXES, "transformer.encoder.", "transformer.fuser.")
    theirs = {k: v for k, v in _paper_keys().items() if not k.startswith(skip)}
    assert sorted(set(theirs) - set(ours)) == []
    assert sorted(set(ours) - set(theirs)) == []
    assert {k: v for k, v in ours.items() if theirs[k] != v} == {}
