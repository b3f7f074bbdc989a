"""The two DepthNet variants: ADMap (DCN, ASPP mid = width) and MapTRv2 (no DCN, ASPP mid 96)."""
import torch

from admap.modeling.camera.deform_conv import DeformConv2dPack
from admap.modeling.camera.depthnet import DepthNet
from admap.modeling.camera.lss import LSSTransform


def test_maptrv2_depthnet_layout_and_forward():
    torch.manual_seed(0)
    net = DepthNet(16, 16, 16, 10, use_dcn=False, aspp_mid_channels=6).eval()
    sd = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert sd["depth_conv.3.conv1.weight"] == (16, 30, 1, 1)  # 5 x 6 ASPP branches
    assert sd["depth_conv.3.aspp2.atrous_conv.weight"] == (6, 16, 3, 3)
    assert sd["depth_conv.4.weight"] == (10, 16, 1, 1)  # the depth logits right after the ASPP
    assert not any(k.startswith("depth_conv.5") or "offset" in k for k in sd)
    with torch.no_grad():
        out = net(torch.randn(2, 16, 4, 6), torch.randn(2, 22))
    assert out.shape == (2, 26, 4, 6)


def test_admap_depthnet_layout():
    net = DepthNet(16, 16, 16, 10)
    assert isinstance(net.depth_conv[4], DeformConv2dPack)
    sd = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert sd["depth_conv.3.conv1.weight"] == (16, 80, 1, 1)
    assert sd["depth_conv.5.weight"] == (10, 16, 1, 1)


def test_lss_passes_the_variant_and_returns_the_depth_softmax():
    torch.manual_seed(0)
    lss = LSSTransform(8, 8, 16, [-6.0, -6.0, -2.0, 6.0, 6.0, 2.0], [1.0, 1.0, 4.0], [1.0, 9.0, 1.0],
                       depthnet_cfg=dict(use_dcn=False, aspp_mid_channels=4)).eval()
    assert lss.depth_net.depth_conv[4].out_channels == lss.D == 8
    eye = torch.eye(4).expand(1, 2, 4, 4).clone()
    k = eye.clone()
    k[..., 0, 0] = k[..., 1, 1] = 20.0
    k[..., 0, 2], k[..., 1, 2] = 48.0, 32.0
    with torch.no_grad():
        out = lss(torch.randn(1, 2, 8, 4, 6), eye, k, eye, torch.eye(4)[None], (64, 96))
    assert out["depth"].shape == (1, 2, 8, 4, 6)
    torch.testing.assert_close(out["depth"].sum(2), torch.ones(1, 2, 4, 6))
