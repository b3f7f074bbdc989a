"""MapTRHead with MapTRv2 decoupled layers, one-to-many queries, aux heads and 3-D points."""
import pytest
import torch
from torch import nn

from admap.config.official import parse_config_text
from admap.config.translate import ADMAP_LAYER, DECOUPLED_LAYER, head_kwargs
from admap.modeling.transformer.head import MapTRHead
from tests.config.official_configs import maptrv2_config_text

C, VEC, MANY, PTS, H, W = 32, 5, 7, 4, 8, 6


def v2_head(**kw):
    torch.manual_seed(0)
    args = dict(embed_dims=C, num_heads=4, ffn_dims=2 * C, num_layers=2, num_vec=VEC, num_pts=PTS,
                num_classes=3, bev_h=H, bev_w=W, neck=None, msda_points=2, max_num=8,
                layer_type=DECOUPLED_LAYER, num_vec_one2many=MANY, aux_bev_seg=True, aux_pv_seg=True)
    args.update(kw)
    return MapTRHead(**args).eval()


@pytest.fixture(scope="module")
def bev():
    torch.manual_seed(1)
    return torch.randn(2, C, H, W)


def test_decoupled_head_outputs(bev):
    head = v2_head()
    feats = torch.randn(2, 3, C, 2, 4)
    with torch.no_grad():
        out = head(bev, img_feats=feats)
        cls, pts = head.forward_deploy(bev)
    assert head.instance_embedding.weight.shape == (VEC + MANY, 2 * C)
    assert out["all_cls_scores"].shape == (1, 2, 2, VEC, 3)
    assert out["all_pts_preds"].shape == (1, 2, 2, VEC, PTS, 2)
    many = out["one2many_outs"]
    assert many["all_cls_scores"].shape == (1, 2, 2, MANY, 3)
    assert many["all_bbox_preds"].shape == (1, 2, 2, MANY, 4)
    assert out["seg"].shape == (1, 2, 1, H, W)
    assert out["pv_seg"].shape == (2, 3, 1, 2, 4)
    assert "pv_seg" not in head(bev)  # no camera features given
    torch.testing.assert_close(cls, out["all_cls_scores"][0, -1], atol=1e-5, rtol=0)
    torch.testing.assert_close(pts, out["all_pts_preds"][0, -1], atol=1e-6, rtol=0)


def test_training_structure_masks_the_groups(bev):
    """Without the blocking mask the one2one outputs would depend on the one2many queries."""
    head = v2_head()
    stack = head.transformer.decoder
    query, query_pos, ref = head._queries(2, VEC + MANY)
    value = bev.flatten(2).permute(2, 0, 1)
    with torch.no_grad():
        masked, _ = stack(query, query_pos, value, ref, [(H, W)], reg_branches=head.reg_branches)
        open_mask = torch.zeros(VEC + MANY, VEC + MANY, dtype=torch.bool)
        unmasked, _ = stack(query, query_pos, value, ref, [(H, W)], reg_branches=head.reg_branches,
                            self_attn_mask=open_mask)
        alone, _ = stack(query[:VEC * PTS], query_pos[:VEC * PTS], value, ref[:, :VEC * PTS], [(H, W)],
                         reg_branches=head.reg_branches)
    torch.testing.assert_close(masked[:, :VEC * PTS], alone, atol=1e-5, rtol=0)  # states ~ 1 after LN
    assert float((unmasked[:, :VEC * PTS] - alone).abs().max()) > 1e-3


def test_admap_head_runs_all_queries(bev):
    """ADMap layers with one2many queries: IIA built for all instances, deploy slices outputs."""
    neck = dict(in_channels=C, out_channels=[C, 2 * C], layer_nums=[1, 1], layer_strides=[1, 2])
    head = v2_head(layer_type=ADMAP_LAYER, neck=neck, num_decoders=3)
    iia = head.transformer.decoder[0].layers[0].attentions[2]
    assert iia.num_instance == VEC + MANY
    with torch.no_grad():
        out = head(bev)
        cls, pts = head.forward_deploy(bev)
    assert out["seg"].shape == (3, 2, 1, H, W)  # one per MPN map
    assert out["one2many_outs"]["all_pts_preds"].shape == (3, 2, 2, MANY, PTS, 2)
    torch.testing.assert_close(cls, out["all_cls_scores"][2, -1], atol=1e-5, rtol=0)
    assert cls.shape == (2, VEC, 3)
    assert pts.shape == (2, VEC, PTS, 2)


def test_3d_head_and_decode(bev):
    head = v2_head(code_size=3, aux_bev_seg=False, aux_pv_seg=False,
                   pc_range=(-30.0, -15.0, -5.0, 30.0, 15.0, 3.0))
    assert not hasattr(head, "seg_head")
    assert not hasattr(head, "pv_seg_head")
    with torch.no_grad():
        out = head(bev)
        dec = head.decode(*head.forward_deploy(bev))
    assert out["all_pts_preds"].shape[-1] == 3
    assert out["all_bbox_preds"].shape[-1] == 4
    assert dec["pts"].shape == (2, 8, PTS, 3)
    assert dec["bboxes"].shape == (2, 8, 4)
    z = dec["pts"][..., 2]
    assert float(z.min()) >= -5.0
    assert float(z.max()) <= 3.0


def test_layout_errors():
    with pytest.raises(ValueError, match="neck"):
        v2_head(neck=dict(in_channels=C, out_channels=[C], layer_nums=[1], layer_strides=[1]))
    with pytest.raises(ValueError, match="code_size"):
        v2_head(code_size=4)


def test_translated_maptrv2_head_layout():
    """head_kwargs of the published MapTRv2 head builds the official key layout."""
    cfg = parse_config_text(maptrv2_config_text("av2", centerline=True))["model"]["pts_bbox_head"]
    kw = head_kwargs(cfg)
    with torch.device("meta"):
        head = MapTRHead(**kw)
    sd = {k: tuple(v.shape) for k, v in head.state_dict().items()}
    assert sd["instance_embedding.weight"] == (370, 512)
    assert sd["reg_branches.0.4.weight"] == (3, 256)
    assert sd["transformer.reference_points.weight"] == (3, 256)
    assert sd["cls_branches.5.6.bias"] == (4,)
    assert sd["transformer.decoder.layers.5.attentions.1.attn.in_proj_weight"] == (768, 256)
    assert not any(k.startswith(("neck.", "transformer.decoder.0")) for k in sd)
    assert isinstance(head.seg_head[1], nn.ReLU)
    assert sd["pv_seg_head.2.weight"] == (1, 256, 1, 1)
