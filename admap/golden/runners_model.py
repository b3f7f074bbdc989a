"""Golden runner for whole-model fixtures (official class ``MapTR``, ``simple_test``)."""
from __future__ import annotations

import numpy as np
import torch

from admap.golden import Fixture, FixtureError, align_topk, register


def _c16(name: str, t: torch.Tensor) -> dict[str, np.ndarray]:
    return {f"{name}_c16": t[:, :16].numpy(), f"{name}_chmean": t.mean(1).numpy()}


@register("MapTR")
def run_maptr(fx: Fixture) -> dict[str, np.ndarray]:
    from admap.config.official import config_from_official
    from admap.modeling.checkpoint import load_checkpoint
    from admap.modeling.model import ADMap

    cfg_file = fx.path / "config.py"
    if not cfg_file.exists():
        raise FixtureError(f"{fx.path}: whole-model fixture needs config.py")
    img = fx.input("img")
    h, w = (int(v) for v in fx.input("img_shape_hw"))
    if tuple(img.shape[-2:]) != (h, w):
        raise FixtureError(f"{fx.path}: img is {tuple(img.shape[-2:])} but img_shape_hw is {(h, w)}")
    cfg = config_from_official(cfg_file, name=fx.path.name, image_size=(h, w), source_image_size=(h, w),
                               image_scale=1.0)
    if cfg.num_cams != img.shape[1]:
        cfg = cfg.replace(camera_names=tuple(f"CAM_{i}" for i in range(img.shape[1])))
    model = ADMap(cfg).eval()
    load_checkpoint(model, fx.state_dict)
    points = fx.input_list("points")[0] if cfg.fusion else None
    out = model.forward_full(img, fx.input("camera2ego"), fx.input("cam_intrinsics"),
                             fx.input("img_aug_matrix"), fx.input("lidar2ego"), points)
    dec = model.pts_bbox_head.coder.decode(out["final_cls_logits"], out["final_pts_norm"])
    keep = dec["valid"][0]
    final = {k: dec[k][0][keep].numpy() for k in ("scores", "labels", "pts", "bboxes")}
    ref_s, ref_l = fx.outputs.get("final_scores"), fx.outputs.get("final_labels")
    if ref_s is not None and ref_l is not None:
        perm = align_topk(final["scores"], ref_s, final["labels"], ref_l)
        final = {k: v[perm] for k, v in final.items()}
    res = {"final_scores": final["scores"], "final_labels": final["labels"], "final_pts": final["pts"],
           "final_boxes": final["bboxes"],
           "final_branch_cls_logits": out["final_cls_logits"].numpy(),
           "final_branch_pts_norm": out["final_pts_norm"].numpy(),
           "all_cls_scores": out["all_cls_scores"].numpy(), "all_pts_preds": out["all_pts_preds"].numpy(),
           "img_feats": out["img_feats"].numpy(), "depth": out["depth"].numpy()}
    for i, m in enumerate(out["bev_embed"]):
        res.update(_c16(f"mpn_out{i}", m))
    res.update(_c16("cam_bev", out["cam_bev"]))
    res.update(_c16("fused_bev", out["fused_bev"]))
    if out.get("lidar_bev") is not None:
        res.update(_c16("lidar_bev", out["lidar_bev"]))
    return res
