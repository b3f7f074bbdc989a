"""Official mmdet3d config dicts -> constructor arguments of the modules that mirror them.

The one translation of the official module settings, with the official constructors'
defaults: :func:`admap.config.official.config_from_official` reads the head through it, and
the golden runners build their modules from the fixtures' ``module_kwargs`` with it. Pure
dict functions (no torch); each raises ``ValueError`` on a setting it does not support.
"""
from __future__ import annotations

ADMAP_LAYER = "CustomDetrTransformerDecoderLayer"
DECOUPLED_LAYER = "DecoupledDetrTransformerDecoderLayer"
ADMAP_OPERATION_ORDER = ("self_attn", "norm", "cross_attn", "norm", "self_attn", "norm", "ffn", "norm")
ADMAP_ATTENTION_TYPES = ("MultiheadAttention", "CustomMSDeformableAttention", "CustomInstanceSelfAttention")
DECOUPLED_OPERATION_ORDER = ("self_attn", "norm", "self_attn", "norm", "cross_attn", "norm", "ffn", "norm")
DECOUPLED_ATTENTION_TYPES = ("MultiheadAttention", "MultiheadAttention", "CustomMSDeformableAttention")
ADMAP_HEAD = "MapTRHead"
MAPTRV2_HEAD = "MapTRv2Head"


def _pick(*values):
    """The first value that is not None."""
    return next(v for v in values if v is not None)


def decoder_kwargs(cfg: dict, num_vec_one2one: int | None = None,
                               num_vec_one2many: int | None = None,
                               num_pts_per_vec: int | None = None) -> dict:
    """Official ``MapTRDecoder`` config dict -> ``MapTRDecoder`` kwargs; ValueError if unsupported.

    ``transformerlayers.type`` picks the layer: ADMap's ``CustomDetrTransformerDecoderLayer``
    (also when absent) or MapTRv2's ``DecoupledDetrTransformerDecoderLayer``. The decoupled
    layer's query layout is head configuration in the official code (the head passes
    ``num_vec`` / ``num_pts_per_vec`` and the mask at call time): give it as arguments, else
    it is read from ``cfg``'s top-level ``num_vec_one2one`` / ``num_vec_one2many`` /
    ``num_pts_per_vec``, else from the layer's ``num_vec`` (all one2one) and
    ``num_pts_per_vec`` (official defaults 50 and 20).
    """
    layer = cfg["transformerlayers"]
    layer_type = layer.get("type", ADMAP_LAYER)
    if layer_type == ADMAP_LAYER:
        order, attention_types = ADMAP_OPERATION_ORDER, ADMAP_ATTENTION_TYPES
    elif layer_type == DECOUPLED_LAYER:
        order, attention_types = DECOUPLED_OPERATION_ORDER, DECOUPLED_ATTENTION_TYPES
    else:
        raise ValueError(f"unsupported decoder layer type {layer_type!r}")
    if tuple(layer.get("operation_order") or ()) != order:
        raise ValueError(f"unsupported operation_order {layer.get('operation_order')} "
                         f"for {layer_type}")
    types = tuple(a.get("type") for a in layer["attn_cfgs"])
    if types != attention_types:
        raise ValueError(f"unsupported attention types {types} for {layer_type}")
    ffn = dict(layer.get("ffn_cfgs") or {})
    if ffn.get("num_fcs", layer.get("ffn_num_fcs", 2)) != 2:
        raise ValueError("only 2-fc FFNs are supported")
    if (ffn.get("act_cfg") or {}).get("type", "ReLU") != "ReLU":
        raise ValueError(f"unsupported FFN activation {ffn['act_cfg']}")
    if (layer.get("norm_cfg") or {}).get("type", "LN") != "LN":
        raise ValueError(f"unsupported norm {layer['norm_cfg']}")
    common = dict(num_layers=cfg["num_layers"], layer_type=layer_type,
                  feedforward_channels=ffn.get("feedforward_channels",
                                               layer.get("feedforward_channels")),
                  ffn_drop=ffn.get("ffn_drop", layer.get("ffn_dropout", 0.0)))
    if layer_type == DECOUPLED_LAYER:
        inter, intra, msda = layer["attn_cfgs"]
        embed_dims = inter["embed_dims"]
        if intra["embed_dims"] != embed_dims or msda.get("embed_dims", 256) != embed_dims:
            raise ValueError("attention widths differ")
        for name in ("num_heads", "dropout"):
            if inter.get(name) != intra.get(name):
                raise ValueError(f"inter- and intra-instance attention differ in {name}")
        if inter.get("batch_first", False) or intra.get("batch_first", False):
            raise ValueError("batch_first self-attention is not supported")
        return dict(common, embed_dims=embed_dims, num_heads=inter["num_heads"],
                    num_vec_one2one=_pick(num_vec_one2one, cfg.get("num_vec_one2one"),
                                          layer.get("num_vec"), 50),
                    num_vec_one2many=_pick(num_vec_one2many, cfg.get("num_vec_one2many"), 0),
                    num_pts_per_vec=_pick(num_pts_per_vec, cfg.get("num_pts_per_vec"),
                                          layer.get("num_pts_per_vec"), 20),
                    num_levels=msda.get("num_levels", 4), num_points=msda.get("num_points", 4),
                    msda_heads=msda.get("num_heads", 8), dropout=inter.get("dropout", 0.0),
                    msda_dropout=msda.get("dropout", 0.1))
    mha, msda, iia = layer["attn_cfgs"]
    embed_dims = mha["embed_dims"]
    if msda.get("embed_dims", 256) != embed_dims or iia["embed_dims"] != embed_dims:
        raise ValueError("attention widths differ")
    if iia["num_heads"] != mha["num_heads"]:
        raise ValueError("IIA and self-attention head counts differ")
    return dict(common, embed_dims=embed_dims, num_heads=mha["num_heads"],
                num_vec=iia.get("num_instance", 50), num_pts=iia.get("num_pts", 20),
                num_levels=msda.get("num_levels", 4), num_points=msda.get("num_points", 4),
                msda_heads=msda.get("num_heads", 8), dropout=mha.get("dropout", 0.0),
                msda_dropout=msda.get("dropout", 0.1), iia_dropout=iia.get("dropout", 0.0))


def fastpn_kwargs(cfg: dict) -> dict:
    """Official ``FastPN`` config dict -> constructor kwargs; ValueError if unsupported."""
    norm = cfg.get("norm_cfg") or {"type": "BN", "eps": 1e-3, "momentum": 0.01}
    if norm.get("type", "BN") not in ("BN", "BN2d"):
        raise ValueError(f"unsupported FastPN norm {norm}")
    if (cfg.get("conv_cfg") or {"bias": False}).get("bias", True) or \
            (cfg.get("upsample_cfg") or {"bias": False}).get("bias", True):
        raise ValueError("FastPN with biased convs/deconvs is not supported")
    return dict(in_channels=cfg.get("in_channels", 128),
                out_channels=list(cfg.get("out_channels", [256, 256, 256])),
                layer_nums=list(cfg.get("layer_nums", [3, 5, 5])),
                layer_strides=list(cfg.get("layer_strides", [2, 2, 2])),
                norm_eps=norm.get("eps", 1e-5), norm_momentum=norm.get("momentum", 0.1),
                use_conv_for_no_stride=cfg.get("use_conv_for_no_stride", False),
                test_mode=cfg.get("test_mode", False))


def head_type(cfg: dict) -> str:
    """The head's official type: ADMap's ``MapTRHead`` (also when absent) or ``MapTRv2Head``."""
    t = cfg.get("type", ADMAP_HEAD)
    if t not in (ADMAP_HEAD, MAPTRV2_HEAD):
        raise ValueError(f"unsupported head type {t!r} (supported: {ADMAP_HEAD}, {MAPTRV2_HEAD})")
    return t


def head_code_size(cfg: dict) -> int:
    """Point coordinates the head predicts: 2 (x, y) or 3 (x, y, z); ValueError if unsupported.

    ``MapTRv2Head``: 3 when ``z_cfg.pred_z_flag`` (and ``code_size`` is given), else 2; the
    official code slices the regression to ``gt_z_flag`` coordinates and builds the
    transformer's reference points from the transformer's ``z_cfg``, so all three must agree.
    ADMap's ``MapTRHead`` regresses ``code_size`` values (official default 10): only 2 with
    ``gt_z_flag`` off is supported.
    """
    z = cfg.get("z_cfg") or {}
    pred_z, gt_z = bool(z.get("pred_z_flag", False)), bool(z.get("gt_z_flag", False))
    tz = (cfg.get("transformer") or {}).get("z_cfg") or {}
    if head_type(cfg) == MAPTRV2_HEAD:
        code_size = 3 if (pred_z and "code_size" in cfg) else 2
    else:
        code_size = cfg.get("code_size", 10)
        if code_size != 2:
            raise ValueError(f"code_size={code_size}: the ADMap head supports code_size=2 only")
    if gt_z != (code_size == 3) or bool(tz.get("gt_z_flag", False)) != gt_z:
        raise ValueError(f"z_cfg: regression of {code_size} coordinates needs z_cfg.gt_z_flag="
                         f"{code_size == 3} in the head and the transformer (got head pred_z_flag={pred_z}, "
                         f"gt_z_flag={gt_z}, transformer gt_z_flag={bool(tz.get('gt_z_flag', False))})")
    coder_z = (cfg.get("bbox_coder") or {}).get("z_cfg") or {}
    if bool(coder_z.get("gt_z_flag", False)) != gt_z:
        raise ValueError(f"bbox_coder.z_cfg.gt_z_flag must equal the head's z_cfg.gt_z_flag ({gt_z})")
    return code_size


def aux_seg_settings(cfg: dict) -> dict:
    """The head's ``aux_seg`` -> ``aux_bev_seg``, ``aux_pv_seg``, ``seg_classes``.

    Off (both False, 1 class) unless ``use_aux_seg``; then ``bev_seg`` / ``pv_seg`` say which
    head is built (official: at least one). ``feat_down_sample`` (PV mask stride) must be 32,
    the FPN level the PV head runs on; ``pv_thickness`` (PV mask line width) must be 1.
    """
    aux = cfg.get("aux_seg") or {}
    if not aux.get("use_aux_seg", False):
        return dict(aux_bev_seg=False, aux_pv_seg=False, seg_classes=1)
    bev, pv = bool(aux.get("bev_seg", False)), bool(aux.get("pv_seg", False))
    if not (bev or pv):
        raise ValueError("aux_seg.use_aux_seg=True needs bev_seg or pv_seg")
    if aux.get("feat_down_sample", 32) != 32:
        raise ValueError(f"aux_seg.feat_down_sample={aux['feat_down_sample']}: the PV head runs on the "
                         "stride-32 FPN level (32 only)")
    if pv and aux.get("pv_thickness", 1) != 1:
        raise ValueError(f"aux_seg.pv_thickness={aux['pv_thickness']}: only 1 is supported")
    seg_classes = int(aux.get("seg_classes", 1))
    if seg_classes < 1:
        raise ValueError(f"aux_seg.seg_classes={seg_classes} must be >= 1")
    return dict(aux_bev_seg=bev, aux_pv_seg=pv, seg_classes=seg_classes)


def _loss_cfg(cfg: dict, key: str) -> dict | None:
    v = cfg.get(key)
    return v if isinstance(v, dict) else None


def head_training_settings(cfg: dict) -> dict:
    """The training-only settings of an official head: loss weights, the BCE ``pos_weight``
    of the segmentation losses and the one-to-many group's ``k`` / ``lambda``.

    Values absent from ``cfg`` take the official constructors' defaults (segmentation
    ``pos_weight`` 2.13, weight 1.0; ``lambda_one2many`` 1); ``k_one2many`` is 0 when there are
    no one-to-many queries (it has no effect there). ``MapTRv2Head`` has no VDDL
    (``loss_diff_pts``): its weight is 0. ValueError for a segmentation loss other than
    ``SimpleLoss`` on an enabled head.
    """
    aux = aux_seg_settings(cfg)

    def weight(key, default, field="loss_weight"):
        v = _loss_cfg(cfg, key)
        return float(v.get(field, default)) if v is not None else float(default)

    for key, on in (("loss_seg", aux["aux_bev_seg"]), ("loss_pv_seg", aux["aux_pv_seg"])):
        v = _loss_cfg(cfg, key)
        if on and v is not None and v.get("type", "SimpleLoss") != "SimpleLoss":
            raise ValueError(f"{key}.type={v['type']!r}: only SimpleLoss (BCE with logits) is supported")
    many = int(cfg.get("num_vec_one2many", 0))
    return dict(
        loss_cls_weight=weight("loss_cls", 2.0), loss_pts_weight=weight("loss_pts", 5.0),
        loss_dir_weight=weight("loss_dir", 0.005),
        loss_vddl_weight=0.0 if head_type(cfg) == MAPTRV2_HEAD else weight("loss_diff_pts", 1.0),
        loss_seg_weight=weight("loss_seg", 1.0), seg_pos_weight=weight("loss_seg", 2.13, "pos_weight"),
        loss_pv_seg_weight=weight("loss_pv_seg", 1.0),
        pv_seg_pos_weight=weight("loss_pv_seg", 2.13, "pos_weight"),
        k_one2many=int(cfg.get("k_one2many", 0)) if many else 0,
        lambda_one2many=float(cfg.get("lambda_one2many", 1)))


def lss_kwargs(cfg: dict) -> dict:
    """Official ``LSSTransform`` config dict -> ``LSSTransform`` kwargs; ValueError if unsupported.

    ``depthnet_cfg`` keeps ``use_dcn`` (official default True), ``aspp_mid_channels`` (-1 =
    the DepthNet width) and ``with_cp`` (memory only); ``use_aspp=False`` is not supported.
    ``grid_config['depth']`` (the depth-loss bins) must equal ``dbound`` when given.
    """
    if cfg.get("type", "LSSTransform") != "LSSTransform":
        raise ValueError(f"unsupported BEV encoder {cfg.get('type')!r} (supported: LSSTransform)")
    dn = dict(cfg.get("depthnet_cfg") or {})
    unknown = sorted(set(dn) - {"use_dcn", "use_aspp", "with_cp", "aspp_mid_channels"})
    if unknown:
        raise ValueError(f"unsupported depthnet_cfg keys {unknown}")
    if not dn.get("use_aspp", True):
        raise ValueError("depthnet_cfg.use_aspp=False is not supported")
    dbound = [float(v) for v in cfg["dbound"]]
    grid = cfg.get("grid_config")
    if isinstance(grid, dict) and "depth" in grid and [float(v) for v in grid["depth"]] != dbound:
        raise ValueError(f"grid_config['depth']={list(grid['depth'])} differs from dbound={dbound}")
    return dict(in_channels=cfg["in_channels"], out_channels=cfg["out_channels"],
                feat_down_sample=cfg.get("feat_down_sample", 32),
                pc_range=[float(v) for v in cfg["pc_range"]],
                voxel_size=[float(v) for v in cfg["voxel_size"]], dbound=dbound,
                downsample=cfg.get("downsample", 1),
                loss_depth_weight=float(cfg.get("loss_depth_weight", 3.0)),
                depthnet_cfg=dict(use_dcn=bool(dn.get("use_dcn", True)),
                                  aspp_mid_channels=int(dn.get("aspp_mid_channels", -1)),
                                  with_cp=bool(dn.get("with_cp", False))))


def head_kwargs(cfg: dict) -> dict:
    """Official ``pts_bbox_head`` config dict -> ``MapTRHead`` kwargs; ValueError if unsupported.

    Both official heads: ADMap's ``MapTRHead`` (IIA decoder layers, optional FastPN neck
    with one decoder stack per output) and ``MapTRv2Head`` (decoupled decoder layers, no
    neck, one stack). Their query layout (one2one + one2many instances), aux segmentation
    heads and 2-D / 3-D points are read too; training-only settings are
    :func:`head_training_settings`.
    """
    kind = head_type(cfg)
    unsupported = {
        "with_box_refine": not cfg.get("with_box_refine", False),
        "as_two_stage": cfg.get("as_two_stage", False),
        "query_embed_type": cfg.get("query_embed_type", "all_pts") != "instance_pts",
        "num_reg_fcs": cfg.get("num_reg_fcs", 2) != 2,
        "transform_method": cfg.get("transform_method", "minmax") != "minmax",
        "score_threshold": cfg["bbox_coder"].get("score_threshold") is not None,
    }
    bad = [k for k, v in unsupported.items() if v]
    if bad:
        raise ValueError(f"unsupported {kind} settings: {bad}")
    code_size = head_code_size(cfg)
    num_vec = cfg.get("num_vec_one2one", 50)
    num_many = cfg.get("num_vec_one2many", 0)
    num_pts = cfg.get("num_pts_per_vec", 2)
    if not isinstance(num_many, int) or num_many < 0:
        raise ValueError(f"num_vec_one2many={num_many!r} must be an integer >= 0")
    tcfg = cfg["transformer"]
    want_layer = ADMAP_LAYER if kind == ADMAP_HEAD else DECOUPLED_LAYER
    dec = decoder_kwargs(tcfg["decoder"], num_vec_one2one=num_vec, num_vec_one2many=num_many,
                         num_pts_per_vec=num_pts)
    if dec["layer_type"] != want_layer:
        raise ValueError(f"{kind} takes {want_layer} decoder layers, not {dec['layer_type']}")
    if kind == ADMAP_HEAD and (dec["num_vec"], dec["num_pts"]) != (num_vec + num_many, num_pts):
        raise ValueError(f"IIA built for {dec['num_vec']}x{dec['num_pts']} queries, head has "
                         f"({num_vec} + {num_many} one2many)x{num_pts}: num_instance must be "
                         "num_vec_one2one + num_vec_one2many")
    if dec["num_levels"] != 1:
        raise ValueError(f"CustomMSDeformableAttention.num_levels={dec['num_levels']}: the decoder attends "
                         "to a single BEV level (num_levels=1)")
    if kind == ADMAP_HEAD:
        use_neck = cfg.get("use_fast_perception_neck", False)
        if use_neck != tcfg.get("use_fast_perception_neck", True):
            raise ValueError("head and transformer disagree on use_fast_perception_neck")
    else:
        use_neck = False
    coder = cfg["bbox_coder"]
    return dict(embed_dims=dec["embed_dims"], num_heads=dec["num_heads"],
                ffn_dims=dec["feedforward_channels"], num_layers=dec["num_layers"],
                num_decoders=tcfg.get("num_decoders", 3) if use_neck else 1, num_vec=num_vec,
                num_pts=num_pts, num_classes=cfg["num_classes"], bev_h=cfg.get("bev_h", 30),
                bev_w=cfg.get("bev_w", 30),
                neck=fastpn_kwargs(cfg["neck"]) if use_neck else None,
                msda_points=dec["num_points"], msda_heads=dec["msda_heads"],
                dropout=dec["dropout"], ffn_dropout=dec["ffn_drop"],
                msda_dropout=dec["msda_dropout"], iia_dropout=dec.get("iia_dropout"),
                pc_range=coder["pc_range"], post_center_range=coder.get("post_center_range"),
                max_num=coder.get("max_num", 100), layer_type=want_layer,
                num_vec_one2many=num_many, code_size=code_size, **aux_seg_settings(cfg))
