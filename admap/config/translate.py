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


def head_kwargs(cfg: dict) -> dict:
    """Official ``pts_bbox_head`` config dict -> ``MapTRHead`` kwargs; ValueError if unsupported."""
    unsupported = {
        "num_vec_one2many": cfg.get("num_vec_one2many", 0) != 0,
        "with_box_refine": not cfg.get("with_box_refine", False),
        "as_two_stage": cfg.get("as_two_stage", False),
        "query_embed_type": cfg.get("query_embed_type", "all_pts") != "instance_pts",
        "code_size": cfg.get("code_size", 10) != 2,
        "num_reg_fcs": cfg.get("num_reg_fcs", 2) != 2,
        "aux_seg": (cfg.get("aux_seg") or {}).get("use_aux_seg", False),
        "z_cfg": (cfg.get("z_cfg") or {}).get("gt_z_flag", False),
        "transform_method": cfg.get("transform_method", "minmax") != "minmax",
        "score_threshold": cfg["bbox_coder"].get("score_threshold") is not None,
    }
    bad = [k for k, v in unsupported.items() if v]
    if bad:
        raise ValueError(f"unsupported MapTRHead settings: {bad}")
    tcfg = cfg["transformer"]
    dec = decoder_kwargs(tcfg["decoder"])
    if dec["layer_type"] != ADMAP_LAYER:
        raise ValueError(f"the ADMap head takes {ADMAP_LAYER} decoder layers, not {dec['layer_type']}")
    num_vec = cfg.get("num_vec_one2one", 50)
    num_pts = cfg.get("num_pts_per_vec", 2)
    if (dec["num_vec"], dec["num_pts"]) != (num_vec, num_pts):
        raise ValueError(f"IIA built for {dec['num_vec']}x{dec['num_pts']} queries, "
                         f"head has {num_vec}x{num_pts}")
    if dec["num_levels"] != 1:
        raise ValueError(f"CustomMSDeformableAttention.num_levels={dec['num_levels']}: the decoder attends "
                         "to a single BEV level (num_levels=1)")
    use_neck = cfg.get("use_fast_perception_neck", False)
    if use_neck != tcfg.get("use_fast_perception_neck", True):
        raise ValueError("head and transformer disagree on use_fast_perception_neck")
    coder = cfg["bbox_coder"]
    return dict(embed_dims=dec["embed_dims"], num_heads=dec["num_heads"],
                ffn_dims=dec["feedforward_channels"], num_layers=dec["num_layers"],
                num_decoders=tcfg.get("num_decoders", 3), num_vec=num_vec, num_pts=num_pts,
                num_classes=cfg["num_classes"], bev_h=cfg.get("bev_h", 30),
                bev_w=cfg.get("bev_w", 30),
                neck=fastpn_kwargs(cfg["neck"]) if use_neck else None,
                msda_points=dec["num_points"], msda_heads=dec["msda_heads"],
                dropout=dec["dropout"], ffn_dropout=dec["ffn_drop"],
                msda_dropout=dec["msda_dropout"], iia_dropout=dec["iia_dropout"],
                pc_range=coder["pc_range"], post_center_range=coder.get("post_center_range"),
                max_num=coder.get("max_num", 100))
