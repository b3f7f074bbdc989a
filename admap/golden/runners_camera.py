"""Golden runners for the camera branch: official ``DepthNet`` and ``LSSTransform``."""
from __future__ import annotations

import numpy as np
import torch

from admap.golden import Fixture, FixtureError, load_strict, register
from admap.modeling.camera.depthnet import DepthNet
from admap.modeling.camera.lss import LSSTransform


def _dcn_layer(net: DepthNet):
    from admap.modeling.camera.deform_conv import DeformConv2dPack

    for m in net.depth_conv:
        if isinstance(m, DeformConv2dPack):
            return m
    return None


@register("DepthNet")
def run_depthnet(fx: Fixture) -> dict[str, np.ndarray]:
    net = DepthNet(**fx.kwargs).eval()
    load_strict(net, fx.state_dict)
    captured: dict[str, torch.Tensor] = {}
    dcn = _dcn_layer(net)
    handle = None
    if dcn is not None:
        handle = dcn.conv_offset.register_forward_hook(
            lambda _m, _i, out: captured.__setitem__("dcn_offset", out))
    try:
        out = net(fx.input("x").float(), fx.input("mlp_input").float())
    finally:
        if handle is not None:
            handle.remove()
    produced = {"output": out}
    if "dcn_offset" in fx.meta["outputs"]:
        if "dcn_offset" not in captured:
            raise FixtureError("fixture asks for dcn_offset but the DepthNet has no DCN")
        produced["dcn_offset"] = captured["dcn_offset"]
    return {k: v.numpy() for k, v in produced.items()}


@register("LSSTransform")
def run_lss(fx: Fixture) -> dict[str, np.ndarray]:
    model = LSSTransform(**fx.kwargs).eval()
    load_strict(model, fx.state_dict)
    hw = [int(v) for v in np.asarray(fx.inputs["img_shape_hw"]).reshape(-1)[:2]]
    out = model(fx.input("images").float(), fx.input("camera2ego").float(),
                fx.input("cam_intrinsics").float(), fx.input("img_aug_matrix").float(),
                fx.input("lidar2ego").float(), (hw[0], hw[1]))
    missing = [k for k in fx.meta["outputs"] if k not in out]
    if missing:
        raise FixtureError(f"LSSTransform produces no {missing}")
    return {k: out[k].numpy() for k in fx.meta["outputs"]}
