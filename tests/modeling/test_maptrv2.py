"""MapTRv2 and ADMapv2 models: every output's shape, the one-to-many query group, 3-D points,
paper-size layouts (on the meta device, no forward)."""
import pytest
import torch

from admap import build_model
from admap.config.presets import PRESETS
from admap.deploy.elements import OutputError, decode_elements, elements_for
from admap.deploy.sample_inputs import sample_inputs
from admap.modeling.model import ADMap
from admap.structures.specs import output_specs
from tests import built_once


def _shapes(out: dict) -> dict:
    return {k: (_shapes(v) if isinstance(v, dict) else None if v is None else tuple(v.shape))
            for k, v in out.items()}


def _run(name: str):
    """(model, inputs, bev, intermediates, forward_full, forward_deploy) of one tiny preset."""
    model = build_model(name, seed=0).eval()
    inputs = sample_inputs(model.cfg, num_points=2000, seed=1)
    with torch.no_grad():
        bev, inter = model.bev(**inputs, return_intermediates=True)
        full = model.forward_full(**inputs)
        dep = model.forward_deploy(**inputs)
    return model, inputs, bev, inter, full, dep


@pytest.fixture(scope="module")
def runs():
    """name -> :func:`_run` of it, each built once for this module."""
    return built_once(_run)


@pytest.fixture(params=["tiny_maptrv2", "tiny_admapv2"])
def run(request, runs):
    return runs(request.param)


def test_training_structure_shapes(run):
    model, _, _, _, full, _ = run
    c = model.cfg
    s, nl, q, m, p, k = c.num_decoders, c.num_decoder_layers, c.num_vec, c.num_vec_one2many, c.num_pts, c.num_classes
    fh, fw = c.image_size[0] // 32, c.image_size[1] // 32
    e, n, d = c.embed_dims, c.num_cams, int((c.dbound[1] - c.dbound[0]) / c.dbound[2])
    want = {
        "all_cls_scores": (s, nl, 1, q, k), "all_pts_preds": (s, nl, 1, q, p, 2),
        "all_bbox_preds": (s, nl, 1, q, 4), "bev_embed": (s, 1, e, c.bev_h, c.bev_w),
        "one2many_outs": {"all_cls_scores": (s, nl, 1, m, k), "all_pts_preds": (s, nl, 1, m, p, 2),
                          "all_bbox_preds": (s, nl, 1, m, 4)},
        "seg": (s, 1, c.seg_classes, c.bev_h, c.bev_w), "pv_seg": (1, n, c.seg_classes, fh, fw),
        "img_feats": (1, n, e, fh, fw), "depth": (1, n, d, fh, fw),
        "cam_bev": (1, e, c.bev_h, c.bev_w), "fused_bev": (1, e, c.bev_h, c.bev_w),
        "lidar_bev": (1, c.lidar_bev_channels, 8, 15) if c.fusion else None,
        "final_cls_logits": (1, q, k), "final_pts_norm": (1, q, p, 2),
    }
    assert _shapes(full) == want
    assert s == (1 if c.family == "maptrv2" else 3)
    depth = full["depth"]
    torch.testing.assert_close(depth.sum(2), torch.ones_like(depth[:, :, 0]))  # a softmax over the bins


def test_deploy_shapes_and_specs(run):
    model, _, _, _, full, dep = run
    specs = {sp.name: sp.shape for sp in output_specs(model.cfg)}
    assert _shapes(dep) == specs
    assert len(elements_for(model.cfg, dep)) == model.cfg.max_num
    torch.testing.assert_close(dep["cls_logits"], full["final_cls_logits"], atol=1e-5, rtol=0)
    torch.testing.assert_close(dep["pts_norm"], full["final_pts_norm"], atol=1e-5, rtol=0)


def test_aux_inputs(run):
    """BEV seg runs on the maps the decoders attend to, PV seg on the FPN features."""
    model, _, bev, inter, full, _ = run
    head = model.pts_bbox_head
    with torch.no_grad():
        maps = head.bev_maps(bev)
        torch.testing.assert_close(full["seg"], torch.stack([head.seg_head(x) for x in maps]))
        feats = inter["img_feats"]
        pv = head.pv_seg_head(feats.flatten(0, 1)).view(*feats.shape[:2], -1, *feats.shape[-2:])
    torch.testing.assert_close(full["pv_seg"], pv)
    if model.cfg.family == "maptrv2":  # the fused BEV itself (camera-only: the LSS BEV)
        torch.testing.assert_close(full["bev_embed"][0], full["fused_bev"])


def _head_outputs(head, bev):
    with torch.no_grad():
        out = head(bev)
        cls, pts = head.forward_deploy(bev)
    return out, cls, pts


def _perturb_one2many(head):
    with torch.no_grad():
        head.instance_embedding.weight[head.num_vec:] += 3.0 * torch.randn_like(
            head.instance_embedding.weight[head.num_vec:], generator=torch.Generator().manual_seed(0))


def test_maptrv2_one2one_ignores_one2many(runs):
    model, _, bev, _, _, _ = runs("tiny_maptrv2")
    head = model.pts_bbox_head
    before, cls, pts = _head_outputs(head, bev)
    # inference runs the one2one queries alone and equals the training structure's one2one part
    torch.testing.assert_close(cls, before["all_cls_scores"][0, -1], atol=1e-5, rtol=0)
    torch.testing.assert_close(pts, before["all_pts_preds"][0, -1], atol=1e-6, rtol=0)
    saved = head.instance_embedding.weight.detach().clone()
    try:
        _perturb_one2many(head)
        after, cls2, pts2 = _head_outputs(head, bev)
    finally:
        with torch.no_grad():
            head.instance_embedding.weight.copy_(saved)
    for key in ("all_cls_scores", "all_pts_preds"):
        torch.testing.assert_close(after[key], before[key], atol=1e-6, rtol=0)
        assert float((after["one2many_outs"][key] - before["one2many_outs"][key]).abs().max()) > 1e-3
    assert torch.equal(cls2, cls)
    assert torch.equal(pts2, pts)


def test_admapv2_one2many_queries_change_one2one(runs):
    """ADMap's layers never mask the groups (IIA / self-attention see all instances)."""
    model, _, bev, _, _, _ = runs("tiny_admapv2")
    head = model.pts_bbox_head
    before, cls, pts = _head_outputs(head, bev)
    torch.testing.assert_close(cls, before["all_cls_scores"][head.final_stack, -1], atol=1e-5, rtol=0)
    saved = head.instance_embedding.weight.detach().clone()
    try:
        _perturb_one2many(head)
        after, cls2, pts2 = _head_outputs(head, bev)
    finally:
        with torch.no_grad():
            head.instance_embedding.weight.copy_(saved)
    assert float((after["all_cls_scores"] - before["all_cls_scores"]).abs().max()) > 1e-4
    assert float((cls2 - cls).abs().max()) > 1e-4
    assert float((pts2 - pts).abs().max()) > 1e-5


def test_training_forward_has_gradients_everywhere():
    model = build_model("tiny_maptrv2", seed=0).train()
    out = model.forward_full(**sample_inputs(model.cfg, seed=2))
    loss = (out["all_pts_preds"].sum() + out["one2many_outs"]["all_cls_scores"].sum()
            + out["seg"].sum() + out["pv_seg"].sum() + out["depth"].square().sum())
    loss.backward()
    head = model.pts_bbox_head
    for p in (head.instance_embedding.weight, head.seg_head[0].weight, head.pv_seg_head[2].bias,
              head.transformer.decoder.layers[0].attentions[0].attn.in_proj_weight,
              head.transformer.encoder.depth_net.depth_conv[4].weight):
        assert p.grad is not None
        assert float(p.grad.abs().sum()) > 0


def test_3d_points():
    cfg = PRESETS["tiny_maptrv2"].replace(name="tiny_maptrv2_3d", code_size=3, num_vec_one2many=20, k_one2many=2)
    model = build_model(cfg, seed=0).eval()
    head = model.pts_bbox_head
    assert head.transformer.reference_points.weight.shape == (3, cfg.embed_dims)
    assert all(b[4].weight.shape == (3, cfg.embed_dims) for b in head.reg_branches)
    with torch.no_grad():
        inputs = sample_inputs(cfg, seed=3)
        full, dep = model.forward_full(**inputs), model.forward_deploy(**inputs)
    assert full["all_pts_preds"].shape[-1] == 3
    assert full["one2many_outs"]["all_pts_preds"].shape[-1] == 3
    assert full["all_bbox_preds"].shape[-1] == 4  # boxes from (x, y) only
    specs = {sp.name: sp.shape for sp in output_specs(cfg)}
    assert dep["pts"].shape == specs["pts"] == (1, cfg.max_num, cfg.num_pts, 3)
    assert dep["pts_norm"].shape == specs["pts_norm"] == (1, cfg.num_vec, cfg.num_pts, 3)
    z = dep["pts"][..., 2]
    assert float(z.min()) >= cfg.pc_range[2] - 1e-4
    assert float(z.max()) <= cfg.pc_range[5] + 1e-4
    torch.testing.assert_close(dep["pts_norm"], full["final_pts_norm"], atol=1e-5, rtol=0)
    els = elements_for(cfg, dep)
    assert els[0].points.shape == (cfg.num_pts, 3)
    with pytest.raises(OutputError, match="pts"):
        decode_elements(dep, cfg.class_names, cfg.max_num, cfg.num_pts)  # 2-D expected by default


PAPER = {
    # name: (instance queries, reg/ref out, depth logits key, ASPP conv1, decoder layer key)
    "maptrv2_nuscenes": (350, 2, "depth_conv.4", (256, 480, 1, 1), "decoder.layers.5.attentions.1.attn.in_proj_weight"),
    "maptrv2_nuscenes_centerline": (370, 2, "depth_conv.4", (256, 480, 1, 1), "decoder.layers.5.norms.3.bias"),
    "maptrv2_av2_3d": (350, 3, "depth_conv.4", (256, 480, 1, 1), "decoder.layers.0.attentions.2.value_proj.bias"),
    "maptrv2_av2_3d_centerline": (370, 3, "depth_conv.4", (256, 480, 1, 1), "decoder.layers.0.ffns.0.layers.1.bias"),
    "admapv2_nuscenes_fusion": (200, 2, "depth_conv.5", (256, 1280, 1, 1),
                                "decoder.2.layers.5.attentions.2.instance_compress.0.weight"),
}


@pytest.mark.parametrize("name", sorted(PAPER))
def test_paper_size_layouts(name):
    with torch.device("meta"):
        model = ADMap(PRESETS[name])
    sd = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    cfg = model.cfg
    queries, out, depth_key, conv1, dec_key = PAPER[name]
    h = "pts_bbox_head."
    dn = h + "transformer.encoder.depth_net."
    assert sd[h + "instance_embedding.weight"] == (queries, 512)
    assert sd[h + "pts_embedding.weight"] == (20, 512)
    assert sd[h + "transformer.reference_points.weight"] == (out, 256)
    assert sd[h + "reg_branches.5.4.weight"] == (out, 256)
    assert sd[h + "cls_branches.5.6.weight"] == (cfg.num_classes, 256)
    assert sd[dn + depth_key + ".weight"] == (68, 256, 1, 1)
    assert sd[dn + "depth_conv.3.conv1.weight"] == conv1
    assert h + "transformer." + dec_key in sd
    for seg in ("seg_head", "pv_seg_head"):
        assert (sd[h + seg + ".0.weight"], sd[h + seg + ".2.weight"], sd[h + seg + ".2.bias"]) == \
            ((256, 256, 3, 3), (1, 256, 1, 1), (1,))
    if cfg.family == "maptrv2":
        assert not any(k.startswith((h + "neck.", h + "transformer.decoder.0.", dn + "depth_conv.5"))
                       for k in sd)
        assert not any("offset" in k for k in sd if k.startswith(dn))  # no DCN
        assert sd[dn + "depth_conv.3.aspp1.atrous_conv.weight"] == (96, 256, 1, 1)
        assert (h + "transformer.fuser.0.weight" in sd) == cfg.fusion
        assert sd["img_backbone.conv1.weight"] == (64, 3, 7, 7)
    else:
        assert sd[dn + "depth_conv.4.conv_offset.weight"] == (18, 256, 3, 3)
        assert sd[h + "neck.channel_compress.0.weight"][1] == 512
    n_params = sum(p.numel() for p in model.parameters())
    assert (35e6 < n_params < 45e6) if cfg.family == "maptrv2" else (120e6 < n_params < 130e6)
