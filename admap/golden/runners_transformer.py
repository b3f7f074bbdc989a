"""Golden runners for the transformer half: IIA, MSDA, decoder (ADMap and MapTRv2), MPN,
fuser, head, coder.

Each runner translates the official constructor kwargs stored in the fixture into our
constructors, loads the fixture's state_dict strictly and returns every output the fixture
lists.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from admap.config.translate import DECOUPLED_LAYER, decoder_kwargs, fastpn_kwargs, head_kwargs
from admap.golden import Fixture, FixtureError, align_topk, load_strict, register
from admap.modeling.checkpoint import DEAD_HEAD_PREFIXES
from admap.modeling.fuser import ConvFuser
from admap.modeling.transformer.coder import MapTRNMSFreeCoder
from admap.modeling.transformer.decoder import MapTRDecoder
from admap.modeling.transformer.deformable_attention import CustomMSDeformableAttention, as_spatial_shapes
from admap.modeling.transformer.head import MapTRHead, reg_branch
from admap.modeling.transformer.instance_attention import CustomInstanceSelfAttention
from admap.modeling.transformer.neck import FastPN

DECODED = ("bboxes", "scores", "labels", "pts")


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def _loaded(module: nn.Module, fixture: Fixture, ignore: tuple[str, ...] = ()) -> nn.Module:
    load_strict(module, fixture.state_dict, ignore)
    return module.eval()


def _translated(build, *args):
    """Run a config translation, reporting unsupported settings as a fixture problem."""
    try:
        return build(*args)
    except (ValueError, KeyError) as exc:
        raise FixtureError(f"cannot build from official kwargs: {exc}") from exc


def _per_sample(decoded: dict[str, torch.Tensor], ref: dict[str, np.ndarray],
                prefix: str) -> dict[str, np.ndarray]:
    """Masked per-sample rows ``{prefix}{bboxes,scores,labels,pts}_{i}``, reordered like the
    reference where near-tied top-k entries flipped."""
    out = {}
    for i, sample in enumerate(MapTRNMSFreeCoder.to_list(decoded)):
        got = {k: _np(v) for k, v in sample.items()}
        ref_scores, ref_labels = ref.get(f"{prefix}scores_{i}"), ref.get(f"{prefix}labels_{i}")
        if ref_scores is not None and ref_labels is not None:
            perm = align_topk(got["scores"], ref_scores, got["labels"], ref_labels)
            got = {k: v[perm] for k, v in got.items()}
        out.update({f"{prefix}{name}_{i}": got[name] for name in DECODED})
    return out


@register("CustomInstanceSelfAttention")
def run_iia(fixture: Fixture) -> dict[str, np.ndarray]:
    kw = fixture.kwargs
    module = CustomInstanceSelfAttention(kw["embed_dims"], kw["num_heads"],
                                         num_instance=kw.get("num_instance", 50),
                                         num_pts=kw.get("num_pts", 20),
                                         dropout=kw.get("dropout", 0.0))
    module = _loaded(module, fixture)
    return {"output": _np(module(fixture.input("query"), fixture.input("query_pos")))}


@register("CustomMSDeformableAttention")
def run_msda(fixture: Fixture) -> dict[str, np.ndarray]:
    kw = fixture.kwargs
    module = CustomMSDeformableAttention(kw.get("embed_dims", 256), kw.get("num_heads", 8),
                                         kw.get("num_levels", 4), kw.get("num_points", 4),
                                         kw.get("dropout", 0.1))
    module = _loaded(module, fixture)
    shapes = as_spatial_shapes(fixture.input("spatial_shapes"))
    query_pos = fixture.input("query_pos") if "query_pos" in fixture.inputs else None
    out = module(fixture.input("query"), fixture.input("value"),
                 fixture.input("reference_points"), shapes, query_pos=query_pos)
    return {"output": _np(out)}


class _DecoderWithBranches(nn.Module):
    """The ADMap fixture's state_dict layout: ``decoder.*`` and the head's ``reg_branches.*``."""

    def __init__(self, kw: dict):
        super().__init__()
        self.decoder = MapTRDecoder(**kw)
        self.reg_branches = nn.ModuleList(
            [reg_branch(kw["embed_dims"]) for _ in range(kw["num_layers"])])


class _FlatDecoderWithBranches(MapTRDecoder):
    """The MapTRv2 fixture's layout: the decoder's own keys (``layers.*``) beside
    ``reg_branches.*``."""

    def __init__(self, kw: dict):
        super().__init__(**kw)
        self.reg_branches = nn.ModuleList(
            [reg_branch(kw["embed_dims"]) for _ in range(kw["num_layers"])])


@register("MapTRDecoder")
def run_decoder(fixture: Fixture) -> dict[str, np.ndarray]:
    """ADMap (``CustomDetrTransformerDecoderLayer``) or MapTRv2
    (``DecoupledDetrTransformerDecoderLayer``) stack, by ``transformerlayers.type``."""
    if not fixture.kwargs.get("return_intermediate", False):
        raise FixtureError("only return_intermediate=True is supported")
    kw = _translated(decoder_kwargs, fixture.kwargs)
    decoupled = kw["layer_type"] == DECOUPLED_LAYER
    module = _loaded((_FlatDecoderWithBranches if decoupled else _DecoderWithBranches)(kw),
                     fixture)
    query = fixture.input("query")
    if decoupled:
        # The layers build their mask from the configured one2one / one2many counts; the
        # fixture's mask must be that one.
        num_vec = query.shape[0] // kw["num_pts_per_vec"]
        mask = module.layers[0].instance_attn_mask(num_vec)
        given = _np(fixture.input("self_attn_mask"))
        want = np.zeros_like(given) if mask is None else _np(mask)
        if given.shape != want.shape or not np.array_equal(given, want):
            raise FixtureError("the fixture's self_attn_mask is not the one2one/one2many "
                               f"blocking mask for {kw['num_vec_one2one']} + "
                               f"{kw['num_vec_one2many']} instances")
    decoder = module if decoupled else module.decoder
    states, refs = decoder(
        query, fixture.input("query_pos"), fixture.input("value"),
        fixture.input("reference_points"), as_spatial_shapes(fixture.input("spatial_shapes")),
        reg_branches=module.reg_branches)
    return {"inter_states": _np(states), "inter_references": _np(refs)}


@register("FastPN")
def run_fastpn(fixture: Fixture) -> dict[str, np.ndarray]:
    module = _loaded(FastPN(**_translated(fastpn_kwargs, fixture.kwargs)), fixture)
    maps = module(fixture.input(fixture.meta["inputs"][0]))
    return {f"out{i}": _np(m) for i, m in enumerate(maps)}


@register("ConvFuser")
def run_fuser(fixture: Fixture) -> dict[str, np.ndarray]:
    kw = fixture.kwargs
    module = _loaded(ConvFuser(kw["in_channels"], kw["out_channels"]), fixture)
    out = module([fixture.input(name) for name in fixture.meta["inputs"]])
    return {fixture.meta["outputs"][0]: _np(out)}


@register("MapTRHead")
def run_head(fixture: Fixture) -> dict[str, np.ndarray]:
    head = MapTRHead(**_translated(head_kwargs, fixture.kwargs))
    ignore = tuple(fixture.meta.get("dropped_state_dict_prefixes", [])) + tuple(DEAD_HEAD_PREFIXES)
    head = _loaded(head, fixture, ignore)
    bev = fixture.input("bev")
    outs = head(bev)
    produced = {k: _np(outs[k]) for k in ("bev_embed", "all_cls_scores", "all_bbox_preds",
                                          "all_pts_preds")}
    decoded = head.decode(*head.forward_deploy(bev))
    produced.update(_per_sample(decoded, fixture.outputs, "final_"))
    return produced


@register("MapTRNMSFreeCoder")
def run_coder(fixture: Fixture) -> dict[str, np.ndarray]:
    kw = fixture.kwargs
    if kw.get("score_threshold") is not None:
        raise FixtureError("score_threshold is not supported")
    if (kw.get("z_cfg") or {}).get("gt_z_flag", False):
        raise FixtureError("3-d points are not supported")
    coder = MapTRNMSFreeCoder(kw["pc_range"], kw.get("post_center_range"),
                              kw.get("max_num", 100), kw.get("num_classes", 10))
    cls = fixture.input("all_cls_scores")[-1]
    pts = fixture.input("all_pts_preds")[-1]
    decoded = coder.decode(cls, pts)
    return _per_sample(decoded, fixture.outputs, "")
