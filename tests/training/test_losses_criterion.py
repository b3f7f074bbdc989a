"""The full criterion: every stack and layer supervised, weights from the config, VDDL modes."""
import numpy as np
import pytest
import torch

from admap.config.resolve import resolve_config
from admap.data import MapElement
from admap.training.losses import COMPONENTS, MapCriterion, official_stack_weights
from admap.training.targets import build_targets

CFG = resolve_config("tiny_camera")


def fake_outputs(seed=0, s=3, layers=2, q=6):
    g = torch.Generator().manual_seed(seed)
    cls = torch.randn((s, layers, 1, q, 3), generator=g).requires_grad_()
    pts = torch.rand((s, layers, 1, q, 20, 2), generator=g).requires_grad_()
    return {"all_cls_scores": cls, "all_pts_preds": pts}


def targets():
    gts = [MapElement("divider", np.array([[-10.0, -20.0], [-9.0, 0.0], [-10.0, 20.0]])),
           MapElement("ped_crossing", np.array([[2.0, 2.0], [8.0, 2.0], [8.0, 6.0], [2.0, 6.0], [2.0, 2.0]]))]
    return [build_targets(gts, CFG.class_names, CFG.pc_range, 20)]


def test_total_is_weighted_sum_over_stacks_and_layers():
    out = fake_outputs()
    crit = MapCriterion.from_config(CFG, vddl_mode="paper")
    res = crit(out, targets())
    weights = dict(zip(COMPONENTS, (CFG.loss_cls_weight, CFG.loss_pts_weight, CFG.loss_dir_weight,
                                    CFG.loss_vddl_weight)))
    assert official_stack_weights(3) == [0.5, 0.5, 1.0]
    expected = 0.0
    for s, sw in enumerate([0.5, 0.5, 1.0]):
        for layer in range(2):
            comp = crit.layer_loss(out["all_cls_scores"][s, layer], out["all_pts_preds"][s, layer], targets())
            expected += sw * sum(weights[k] * comp[k].item() for k in COMPONENTS)
            assert float(comp["num_pos"]) == 2
            assert all(comp[k].item() > 0 for k in COMPONENTS)
    assert res["loss"].item() == pytest.approx(expected, rel=1e-5)
    assert res["loss"].item() == pytest.approx(sum(res[f"loss_{k}"].item() for k in COMPONENTS), rel=1e-6)


def test_every_stack_and_layer_gets_gradient():
    out = fake_outputs()
    MapCriterion.from_config(CFG)(out, targets())["loss"].backward()
    for s in range(3):
        for layer in range(2):
            assert out["all_cls_scores"].grad[s, layer].abs().sum() > 0
            assert out["all_pts_preds"].grad[s, layer].abs().sum() > 0


def grads(mode, cfg=CFG):
    out = fake_outputs()
    res = MapCriterion.from_config(cfg, vddl_mode=mode)(out, targets())
    res["loss"].backward()
    return res, out["all_pts_preds"].grad.clone()


def test_official_vddl_reports_a_value_but_no_gradient():
    off, g_off = grads("off")
    official, g_official = grads("official")
    paper, g_paper = grads("paper")
    assert off["loss_vddl"].item() == 0.0
    assert official["loss_vddl"].item() > 0
    assert paper["loss_vddl"].item() > 0
    assert torch.equal(g_off, g_official)
    assert not torch.allclose(g_off, g_paper)


def test_weights_come_from_the_config():
    no_vddl = CFG.replace(loss_vddl_weight=0.0)
    res, g = grads("paper", no_vddl)
    _, g_off = grads("off")
    assert res["loss_vddl"].item() == 0.0
    assert torch.allclose(g, g_off)
    double = MapCriterion.from_config(CFG.replace(loss_pts_weight=10.0))(fake_outputs(), targets())
    single = MapCriterion.from_config(CFG)(fake_outputs(), targets())
    assert double["loss_pts"].item() == pytest.approx(2 * single["loss_pts"].item(), rel=1e-6)


def test_frame_without_gt_trains_classification_only():
    out = fake_outputs()
    empty = [build_targets([], CFG.class_names, CFG.pc_range, 20)]
    res = MapCriterion.from_config(CFG)(out, empty)
    res["loss"].backward()
    assert res["loss_pts"].item() == 0.0
    assert res["loss_cls"].item() > 0
    assert out["all_pts_preds"].grad is None or float(out["all_pts_preds"].grad.abs().sum()) == 0.0


def test_mismatched_batch_is_an_error():
    with pytest.raises(ValueError, match="1 frames predicted, 2 targets given"):
        MapCriterion.from_config(CFG)(fake_outputs(), targets() * 2)


# ----------------------------------------------------------------------------- auxiliary losses

AUX_CFG = resolve_config("tiny_admapv2")


def aux_outputs(seed=0, s=3, b=1, n=2, q=6, k=3):
    g = torch.Generator().manual_seed(seed)
    out = fake_outputs(seed, s=s, q=q)
    out["one2many_outs"] = {"all_cls_scores": torch.randn((s, 2, b, k * q, 3), generator=g).requires_grad_(),
                            "all_pts_preds": torch.rand((s, 2, b, k * q, 20, 2), generator=g).requires_grad_()}
    out["seg"] = torch.randn((s, b, 1, 8, 4), generator=g).requires_grad_()
    out["pv_seg"] = torch.randn((b, n, 1, 3, 5), generator=g).requires_grad_()
    out["depth"] = torch.softmax(torch.randn((b, n, 68, 3, 5), generator=g), 2).requires_grad_()
    aux = {"bev_seg": (torch.rand((b, 1, 8, 4), generator=g) > 0.5).float(),
           "pv_seg": (torch.rand((b, n, 1, 3, 5), generator=g) > 0.7).float(),
           "depth": torch.randint(-1, 68, (b, n, 3, 5), generator=g)}
    return out, aux


def test_aux_losses_follow_the_config():
    from admap.training.aux_targets import repeat_targets
    from admap.training.losses import depth_loss, seg_loss

    out, aux = aux_outputs()
    crit = MapCriterion.from_config(AUX_CFG)
    assert crit.aux_targets_needed == ("bev_seg", "pv_seg", "depth")
    assert crit.k_one2many == 3
    res = crit(out, targets(), aux)
    # BEV seg: once per stack, no stack weights
    seg = sum(seg_loss(out["seg"][s], aux["bev_seg"], AUX_CFG.seg_pos_weight, AUX_CFG.loss_seg_weight)
              for s in range(3))
    assert res["loss_seg"].item() == pytest.approx(seg.item(), rel=1e-6)
    pv = seg_loss(out["pv_seg"], aux["pv_seg"], AUX_CFG.pv_seg_pos_weight, AUX_CFG.loss_pv_seg_weight)
    assert res["loss_pv_seg"].item() == pytest.approx(pv.item(), rel=1e-6)
    assert res["loss_depth"].item() == pytest.approx(depth_loss(out["depth"], aux["depth"], 3.0).item(), rel=1e-6)
    # one2many: the same set loss on the GT repeated k times
    plain = MapCriterion.from_config(AUX_CFG.replace(num_vec_one2many=0, aux_bev_seg=False, aux_pv_seg=False,
                                                     use_depth_loss=False))
    many = plain(out["one2many_outs"], repeat_targets(targets(), 3))
    for k in COMPONENTS:
        assert res[f"loss_{k}_one2many"].item() == pytest.approx(many[f"loss_{k}"].item(), rel=1e-6)
    one = plain(out, targets())
    for k in COMPONENTS:
        assert res[f"loss_{k}"].item() == pytest.approx(one[f"loss_{k}"].item(), rel=1e-6)
    parts = [v for k, v in res.items() if k.startswith("loss_")]
    assert res["loss"].item() == pytest.approx(sum(p.item() for p in parts), rel=1e-6)
    res["loss"].backward()
    for t in (out["seg"], out["pv_seg"], out["depth"], out["one2many_outs"]["all_pts_preds"]):
        assert t.grad is not None
        assert t.grad.abs().sum() > 0


def test_one2many_lambda_and_missing_aux_targets():
    out, aux = aux_outputs()
    half = MapCriterion.from_config(AUX_CFG.replace(lambda_one2many=0.5))(out, targets(), aux)
    full = MapCriterion.from_config(AUX_CFG)(out, targets(), aux)
    assert half["loss_pts_one2many"].item() == pytest.approx(0.5 * full["loss_pts_one2many"].item(), rel=1e-6)
    with pytest.raises(ValueError, match="aux_targets"):
        MapCriterion.from_config(AUX_CFG)(out, targets())
    # configs without aux parts ignore them and log only the set loss
    res = MapCriterion.from_config(CFG)(out, targets(), aux)
    assert sorted(k for k in res if k.startswith("loss_")) == sorted(f"loss_{k}" for k in COMPONENTS)


def test_maptrv2_presets_have_no_vddl():
    from admap.config.presets import PRESETS

    for name, cfg in PRESETS.items():
        if cfg.family == "maptrv2":
            assert cfg.loss_vddl_weight == 0.0, name
