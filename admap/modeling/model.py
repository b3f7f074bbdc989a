"""The ADMap / MapTRv2 detector: camera branch, lidar branch, fuser, MPN, decoders, head.

Module paths mirror the official detectors (``img_backbone``, ``img_neck``,
``lidar_modal_extractor``, ``pts_bbox_head`` with ``transformer.encoder`` = LSS and
``transformer.fuser``) so official state_dicts load without renaming. The config picks the
family: ADMap (IIA decoder layers, MPN) or MapTRv2 (decoupled decoder layers, no MPN, the
decoder attends to the fused BEV), each optionally with one-to-many queries, auxiliary
segmentation heads, depth supervision and 3-D points.

Two forwards:
- :meth:`ADMap.forward_deploy` computes only the final branch as the official inference
  does (what is exported; no auxiliary head runs);
- :meth:`ADMap.forward_full` runs the official training/eval structure (all MPN maps,
  all decoder stacks, every layer's predictions, one-to-many queries, auxiliary heads) and
  returns intermediates too (camera features, depth softmax, BEV maps).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from admap.config.presets import ADMapConfig
from admap.config.resolve import resolve_config
from admap.config.translate import ADMAP_LAYER, DECOUPLED_LAYER
from admap.modeling.bicubic import bicubic_resize
from admap.modeling.camera.fpn import FPN
from admap.modeling.camera.lss import LSSTransform
from admap.modeling.camera.resnet import ResNet
from admap.modeling.fuser import ConvFuser
from admap.modeling.inputs import validate_inputs
from admap.modeling.transformer.head import MapTRHead


def _intrinsics4x4(k: torch.Tensor) -> torch.Tensor:
    """Accept K as 3x3 or 4x4; the LSS path takes the official 4x4 form."""
    if k.shape[-1] == 4:
        return k
    top = F.pad(k, (0, 1))
    bottom = F.pad(torch.ones_like(k[..., :1, :1]), (3, 0))
    return torch.cat([top, bottom], dim=-2)


class ADMap(nn.Module):
    """ADMap / MapTR fusion or camera-only model, batch size 1 at deploy time.

    ``exportable`` builds the layers that have an eager and an export formulation (LSS
    pooling, voxelizer, sparse convs) in the export one, for tracing or export; both give
    the same outputs. ``admap.deploy.strip.set_exportable`` switches a built model.
    """

    def __init__(self, cfg: ADMapConfig, exportable: bool = False):
        super().__init__()
        self.cfg = cfg
        self.img_backbone = ResNet(depth=cfg.resnet_depth, base_channels=cfg.resnet_base_channels, out_indices=(3,))
        self.img_neck = FPN(in_channels=[cfg.resnet_out_channels], out_channels=cfg.embed_dims,
                            num_outs=1, start_level=0, add_extra_convs="on_output",
                            relu_before_extra_convs=True)
        encoder = LSSTransform(in_channels=cfg.embed_dims, out_channels=cfg.embed_dims,
                               feat_down_sample=cfg.feat_down_sample, pc_range=list(cfg.pc_range),
                               voxel_size=list(cfg.lss_voxel_size), dbound=list(cfg.dbound),
                               downsample=cfg.lss_downsample, loss_depth_weight=cfg.loss_depth_weight,
                               depthnet_cfg=dict(use_dcn=cfg.depthnet_dcn,
                                                 aspp_mid_channels=cfg.aspp_mid_channels),
                               exportable=exportable)
        fuser = None
        if cfg.fusion:
            from admap.modeling.lidar.branch import LidarBranch

            self.lidar_modal_extractor = LidarBranch.from_config(cfg, exportable=exportable)
            fuser = ConvFuser(in_channels=[cfg.embed_dims, cfg.lidar_bev_channels],
                              out_channels=cfg.embed_dims)
        neck = None
        if cfg.use_mpn:
            neck = dict(in_channels=cfg.embed_dims, out_channels=list(cfg.mpn_out_channels),
                        layer_nums=list(cfg.mpn_layer_nums), layer_strides=list(cfg.mpn_layer_strides),
                        test_mode=cfg.mpn_test_mode)
        self.pts_bbox_head = MapTRHead(
            embed_dims=cfg.embed_dims, num_heads=cfg.num_heads, ffn_dims=cfg.ffn_dims,
            num_layers=cfg.num_decoder_layers, num_decoders=cfg.num_decoders, num_vec=cfg.num_vec,
            num_pts=cfg.num_pts, num_classes=cfg.num_classes, bev_h=cfg.bev_h, bev_w=cfg.bev_w,
            neck=neck, msda_points=cfg.msda_points, dropout=cfg.dropout, pc_range=list(cfg.pc_range),
            post_center_range=list(cfg.post_center_range), max_num=cfg.max_num,
            encoder=encoder, fuser=fuser,
            layer_type=DECOUPLED_LAYER if cfg.decoder_layer == "decoupled" else ADMAP_LAYER,
            num_vec_one2many=cfg.num_vec_one2many, code_size=cfg.code_size,
            aux_bev_seg=cfg.aux_bev_seg, aux_pv_seg=cfg.aux_pv_seg, seg_classes=cfg.seg_classes)

    # -- shared stages ---------------------------------------------------------------
    def image_features(self, img: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, H, W) -> FPN map (B, N, C, H/32, W/32)."""
        b, n = img.shape[:2]
        feats = self.img_neck(self.img_backbone(img.flatten(0, 1)))
        f = feats[-1]
        return f.view(b, n, *f.shape[1:])

    def lidar_bev(self, points: torch.Tensor) -> torch.Tensor:
        """Raw points -> sparse encoder map (1, C*Z, X', Y') (official layout)."""
        return self.lidar_modal_extractor(points)

    def fuse(self, cam_bev: torch.Tensor, lidar_bev: torch.Tensor) -> torch.Tensor:
        """Official get_bev_features: (x, y) -> (y, x), bicubic resize to the BEV size, ConvFuser.

        The resize is torch's bicubic (``align_corners=False``) written as two matrix products
        (``admap.modeling.bicubic``): the same values to float32 rounding, at GEMM rate.
        """
        lidar = lidar_bev.permute(0, 1, 3, 2)
        lidar = bicubic_resize(lidar, (self.cfg.bev_h, self.cfg.bev_w))
        return self.pts_bbox_head.transformer.fuser([cam_bev, lidar])

    def bev(self, img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, points=None,
            return_intermediates: bool = False, plan_inputs=None):
        """``plan_inputs``: the deploy graph's LSS plan (:meth:`LSSTransform.forward`)."""
        feats = self.image_features(img)
        lss = self.pts_bbox_head.transformer.encoder(
            feats, camera2ego, _intrinsics4x4(camera_intrinsics), img_aug_matrix, lidar2ego,
            tuple(self.cfg.image_size), plan_inputs=plan_inputs)
        bev = cam_bev = lss["bev"]
        lidar = None
        if self.cfg.fusion:
            lidar = self.lidar_bev(points)
            bev = self.fuse(cam_bev, lidar)
        if return_intermediates:
            return bev, dict(img_feats=feats, depth=lss["depth"], cam_bev=cam_bev,
                             lidar_bev=lidar, fused_bev=bev)
        return bev

    # -- forwards ----------------------------------------------------------------------
    def forward_deploy(self, img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego,
                       points=None, plan_inputs=None) -> dict[str, torch.Tensor]:
        """The exported computation: sensors -> decoded map elements of the final branch
        (``plan_inputs``: the deploy graph's LSS plan, :mod:`admap.structures.cell_plan`)."""
        bev = self.bev(img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, points,
                       plan_inputs=plan_inputs)
        cls_logits, pts_norm = self.pts_bbox_head.forward_deploy(bev)
        dec = self.pts_bbox_head.coder.decode(cls_logits, pts_norm)
        return dict(scores=dec["scores"], labels=dec["labels"], pts=dec["pts"],
                    cls_logits=cls_logits, pts_norm=pts_norm)

    def forward_full(self, img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego,
                     points=None) -> dict[str, torch.Tensor]:
        """Official training structure: every MPN map and decoder stack, every layer's
        predictions, all instance queries.

        Keys: the head's (:meth:`MapTRHead.forward`: ``all_cls_scores``, ``all_pts_preds``,
        ``all_bbox_preds`` of the one-to-one queries, ``bev_embed``, and when configured
        ``one2many_outs``, ``seg``, ``pv_seg``), the intermediates of :meth:`bev`
        (``img_feats``, ``depth`` = the DepthNet softmax (B, N, D, fh, fw) the depth loss
        reads, ``cam_bev``, ``lidar_bev``, ``fused_bev``) and ``final_cls_logits`` /
        ``final_pts_norm``, the one-to-one predictions official inference decodes.
        """
        bev, inter = self.bev(img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, points,
                              return_intermediates=True)
        out = self.pts_bbox_head(bev, img_feats=inter["img_feats"])
        out.update(inter)
        s = self.cfg.final_decoder_index
        out["final_cls_logits"] = out["all_cls_scores"][s, -1]
        out["final_pts_norm"] = out["all_pts_preds"][s, -1]
        return out

    forward = forward_deploy

    @torch.no_grad()
    def predict(self, img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego,
                points=None) -> dict[str, torch.Tensor]:
        """Validated eager inference; raises :class:`~admap.structures.specs.InputError` on bad input."""
        validate_inputs(self.cfg, img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, points)
        return self.forward_deploy(img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, points)


def build_model(name_or_config: str | ADMapConfig | dict = "nuscenes_fusion", seed: int | None = None,
                exportable: bool = False) -> ADMap:
    """Build the model for any config :func:`admap.config.resolve_config` accepts (preset, dict, file).

    ``seed`` gives reproducible random weights (architecture checks, export without weights);
    ``exportable`` builds the export formulation of the layers that have two (see
    :class:`ADMap`), which does not change the weights a seed gives.
    """
    cfg = resolve_config(name_or_config)
    if seed is not None:
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            return ADMap(cfg, exportable=exportable)
    return ADMap(cfg, exportable=exportable)
