"""ResNet + FPN: shapes, official key layout, training-mode behaviour, golden e2e slice."""
import ast
import json

import numpy as np
import pytest
import torch

from admap.golden import NOISE_BOUNDS, load_strict
from admap.modeling.camera.fpn import FPN
from admap.modeling.camera.lss import LSSTransform
from admap.modeling.camera.resnet import ResNet


def _tsv(golden_root, prefix: str) -> dict[str, tuple[int, ...]]:
    out = {}
    for line in (golden_root / "keys" / "ADMap_fusion_24e.tsv").read_text().splitlines():
        key, shape, _ = line.split("\t")
        if key.startswith(prefix):
            out[key[len(prefix):]] = tuple(ast.literal_eval(shape))
    return out


def _shapes(module: torch.nn.Module) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in module.state_dict().items()}


def test_resnet18_all_stages_shapes():
    net = ResNet(18, out_indices=(0, 1, 2, 3)).eval()
    with torch.no_grad():
        outs = net(torch.randn(2, 3, 64, 96))
    assert [tuple(o.shape) for o in outs] == [(2, 64, 16, 24), (2, 128, 8, 12), (2, 256, 4, 6),
                                               (2, 512, 2, 3)]
    assert net.out_channels == (64, 128, 256, 512)


def test_resnet50_fpn_official_shapes():
    net = ResNet(50, out_indices=(3,)).eval()
    neck = FPN([2048], 256, 1, start_level=0, add_extra_convs="on_output",
               relu_before_extra_convs=True).eval()
    with torch.no_grad():
        (c5,) = net(torch.randn(1, 3, 64, 96))
        (p5,) = neck([c5])
    assert c5.shape == (1, 2048, 2, 3)
    assert p5.shape == (1, 256, 2, 3)


@pytest.mark.parametrize(("prefix", "build"), [
    ("img_backbone.", lambda: ResNet(50, out_indices=(3,), frozen_stages=1, norm_eval=True)),
    ("img_neck.", lambda: FPN([2048], 256, 1, add_extra_convs="on_output", relu_before_extra_convs=True)),
    ("pts_bbox_head.transformer.encoder.", lambda: LSSTransform(
        256, 256, 32, [-15.0, -30.0, -10.0, 15.0, 30.0, 10.0], [0.15, 0.15, 20], [1.0, 35.0, 0.5], 2)),
])
def test_state_dict_matches_paper_checkpoint(prefix, build, golden_root):
    assert _shapes(build()) == _tsv(golden_root, prefix)


def test_lss_frozen_grid_constants():
    m = LSSTransform(256, 256, 32, [-15.0, -30.0, -10.0, 15.0, 30.0, 10.0], [0.15, 0.15, 20],
                     [1.0, 35.0, 0.5], 2)
    assert m.grid == (200, 400, 1)
    assert m.D == 68
    assert torch.allclose(m.bx, torch.tensor([-14.925, -29.925, 0.0]))
    assert not any(p.requires_grad for p in (m.dx, m.bx, m.nx))


def test_norm_eval_keeps_running_stats_and_frozen_stages():
    net = ResNet(18, out_indices=(3,), frozen_stages=1, norm_eval=True).train()
    before = {k: v.clone() for k, v in net.state_dict().items() if "running" in k}
    net(torch.randn(2, 3, 64, 64))
    after = net.state_dict()
    assert all(torch.equal(v, after[k]) for k, v in before.items())
    assert not any(p.requires_grad for p in net.conv1.parameters())
    assert not any(p.requires_grad for p in net.layer1.parameters())
    assert all(p.requires_grad for p in net.layer2.parameters())
    assert not net.layer1.training
    assert not net.bn1.training


def test_train_mode_uses_batch_stats_without_norm_eval():
    torch.manual_seed(0)
    net = ResNet(18, out_indices=(3,))
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        y_eval = net.eval()(x)[0]
        y_train = net.train()(x)[0]
    assert (y_eval - y_train).abs().max() > 1e-3


@pytest.mark.parametrize("mode", [False, "on_input", "on_lateral", "on_output"])
def test_fpn_extra_levels(mode):
    neck = FPN([8, 16, 32], 12, num_outs=5, add_extra_convs=mode,
               relu_before_extra_convs=True).eval()
    feats = [torch.randn(1, 8, 16, 16), torch.randn(1, 16, 8, 8), torch.randn(1, 32, 4, 4)]
    with torch.no_grad():
        outs = neck(feats)
    assert [o.shape[-1] for o in outs] == [16, 8, 4, 2, 1]
    assert all(o.shape[1] == 12 for o in outs)
    n_convs = 5 if mode else 3
    assert len(neck.fpn_convs) == n_convs
    if mode == "on_input":
        assert neck.fpn_convs[3].conv.in_channels == 32


def test_fpn_top_down_sum():
    torch.manual_seed(0)
    neck = FPN([4, 6], 5, num_outs=2).eval()
    a, b = torch.randn(1, 4, 8, 8), torch.randn(1, 6, 4, 4)
    with torch.no_grad():
        p4, p5 = neck([a, b])
        lat_a = neck.lateral_convs[0](a)
        lat_b = neck.lateral_convs[1](b)
        up = lat_b.repeat_interleave(2, dim=2).repeat_interleave(2, dim=3)
        torch.testing.assert_close(p4, neck.fpn_convs[0](lat_a + up))
        torch.testing.assert_close(p5, neck.fpn_convs[1](lat_b))


def test_camera_branch_matches_e2e_intermediates(golden_root):
    """ResNet-18 + FPN + LSS with the official reduced model's weights and inputs."""
    e2e = golden_root / "e2e_fusion_small"
    with np.load(golden_root / "weights" / "fusion_nus_r18_dec2.npz") as z:
        weights = {k: torch.from_numpy(np.array(z[k])) for k in z.files}

    def sub(prefix):
        return {k[len(prefix):]: v for k, v in weights.items() if k.startswith(prefix)}

    inputs, outputs = np.load(e2e / "inputs.npz"), np.load(e2e / "outputs.npz")
    t = lambda k: torch.from_numpy(np.array(inputs[k]))
    backbone = ResNet(18, out_indices=(3,), frozen_stages=1, norm_eval=True).eval()
    neck = FPN([512], 256, 1, add_extra_convs="on_output", relu_before_extra_convs=True).eval()
    lss = LSSTransform(256, 256, 32, [-15.0, -30.0, -10.0, 15.0, 30.0, 10.0], [0.15, 0.15, 20],
                       [1.0, 35.0, 0.5], 2).eval()
    load_strict(backbone, sub("img_backbone."))
    load_strict(neck, sub("img_neck."))
    load_strict(lss, sub("pts_bbox_head.transformer.encoder."))
    img = t("img")
    b, n = img.shape[:2]
    hw = tuple(int(v) for v in inputs["img_shape_hw"])
    with torch.no_grad():
        feats = neck(backbone(img.flatten(0, 1)))[0]
        feats = feats.view(b, n, *feats.shape[1:])
        out = lss(feats, t("camera2ego"), t("cam_intrinsics"), t("img_aug_matrix"), t("lidar2ego"), hw)
    err = lambda a, ref: float((a - torch.from_numpy(np.array(outputs[ref]))).abs().max())
    # the fixture's tolerance (its depth alone is 2e-4 from a float64 evaluation), and the
    # measured float32 noise bound of the camera BEV (admap.golden.NOISE_BOUNDS)
    tol = json.loads((e2e / "meta.json").read_text())["tolerance"]
    assert err(feats, "img_feats") < tol
    assert err(out["depth"], "depth") < tol
    assert err(out["bev"][:, :16], "cam_bev_c16") < NOISE_BOUNDS[("e2e_fusion_small", "cam_bev_c16")]
    assert err(out["bev"].mean(1), "cam_bev_chmean") < tol
