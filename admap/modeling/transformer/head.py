"""The map head ``pts_bbox_head``: ADMap's ``MapTRHead`` and ``MapTRv2Head``, from the fused
BEV map onwards.

ADMap (``layer_type`` = ``CustomDetrTransformerDecoderLayer``): MPN -> S maps; map i feeds
decoder stack i (``transformer.decoder.{i}.layers.*``); without the MPN (``neck=None``) one
stack (``transformer.decoder.layers.*``) on the BEV map. MapTRv2 (``layer_type`` =
``DecoupledDetrTransformerDecoderLayer``): no neck, one stack of decoupled layers.

Queries: ``instance_embedding`` holds ``num_vec`` one-to-one rows followed by
``num_vec_one2many`` one-to-many rows. The training structure (``forward``) runs all of them
(MapTRv2: the decoupled layers block attention between the two groups; ADMap: nothing is
masked, as in the official ADMap layer) and returns the two groups' predictions separately.
Inference (``forward_deploy``) is what the official test code runs: MapTRv2 decodes the
one-to-one queries alone (exact: the groups never see each other), ADMap runs every query
and keeps the one-to-one outputs. Every layer of every stack gets classification and point
predictions (cls/reg branches are shared across stacks); ``forward_deploy`` computes only
the map and stack that official inference decodes, classification only on the last layer,
and none of the auxiliary heads (the official ``get_bboxes`` ignores them).

Auxiliary segmentation heads (``seg_head`` on every decoder input map, ``pv_seg_head`` on
the camera features) run in ``forward`` only. Points have ``code_size`` coordinates:
(x, y) or (x, y, z) normalised over ``pc_range``.

State-dict layout matches the official head under ``pts_bbox_head.``; modules the official
head builds but never uses (positional_encoding, code_weights, transformer.level_embeds /
cams_embeds / can_bus_mlp / compress_layer, the SECOND ``backbone``, loss buffers) are not
built (see ``admap.modeling.checkpoint.DEAD_HEAD_PREFIXES``).
"""
from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from admap.config.translate import ADMAP_LAYER, DECOUPLED_LAYER
from admap.modeling.transformer.coder import MapTRNMSFreeCoder, pts_to_cxcywh
from admap.modeling.transformer.decoder import MapTRDecoder
from admap.modeling.transformer.deformable_attention import CustomMSDeformableAttention
from admap.modeling.transformer.neck import FastPN

PC_RANGE = (-15.0, -30.0, -10.0, 15.0, 30.0, 10.0)
POST_CENTER_RANGE = (-20.0, -35.0, -20.0, -35.0, 20.0, 35.0, 20.0, 35.0)


def cls_branch(embed_dims: int, num_classes: int, num_fcs: int = 2) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(num_fcs):
        layers += [nn.Linear(embed_dims, embed_dims), nn.LayerNorm(embed_dims), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers, nn.Linear(embed_dims, num_classes))


def reg_branch(embed_dims: int, code_size: int = 2, num_fcs: int = 2) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(num_fcs):
        layers += [nn.Linear(embed_dims, embed_dims), nn.ReLU()]
    return nn.Sequential(*layers, nn.Linear(embed_dims, code_size))


def seg_head(embed_dims: int, seg_classes: int) -> nn.Sequential:
    """Official auxiliary segmentation head: conv3x3 (no bias) -> ReLU -> conv1x1 to logits."""
    return nn.Sequential(nn.Conv2d(embed_dims, embed_dims, 3, padding=1, bias=False),
                         nn.ReLU(inplace=True), nn.Conv2d(embed_dims, seg_classes, 1))


class PerceptionTransformer(nn.Module):
    """Container reproducing the official ``transformer.`` key paths.

    ``decoder`` is a ModuleList of stacks (one per MPN output) or, without the MPN, a single
    stack. ``encoder`` (camera LSS) and ``fuser`` are optional prebuilt modules that only sit
    here for the checkpoint layout; the head never calls them. ``reference_points`` maps the
    positional query to ``code_size`` initial coordinates.
    """

    def __init__(self, decoder: nn.Module, embed_dims: int, encoder: nn.Module | None = None,
                 fuser: nn.Module | None = None, code_size: int = 2):
        super().__init__()
        if encoder is not None:
            self.encoder = encoder
        if fuser is not None:
            self.fuser = fuser
        self.decoder = decoder
        self.reference_points = nn.Linear(embed_dims, code_size)


class MapTRHead(nn.Module):
    """ADMap / MapTRv2 map head.

    Args:
        embed_dims, num_heads, ffn_dims: decoder width, heads and FFN hidden size.
        num_layers: layers per decoder stack. num_decoders: stacks built (official default 3;
            must cover the neck's outputs).
        num_vec, num_pts, num_classes: instance queries, points per instance, classes.
        bev_h, bev_w: BEV grid (rows, cols) the decoder attends to; inputs must match.
        neck: FastPN kwargs (``in_channels``, ``out_channels``, ``layer_nums``,
            ``layer_strides``, optional ``test_mode``, ``norm_eps``...); ``None`` = no MPN and
            a single decoder stack on the BEV map (``use_fast_perception_neck=False``).
        msda_points, msda_heads: deformable-attention sampling points / heads (heads default
            to ``num_heads``).
        dropout: self-attention dropout (mmcv ``dropout``: weights and output);
            ffn_dropout, msda_dropout and iia_dropout default to it.
        pc_range, post_center_range, max_num: coder settings.
        encoder, fuser: optional prebuilt modules placed at ``transformer.encoder`` /
            ``transformer.fuser`` (checkpoint layout only).
        layer_type: decoder layer, ``"CustomDetrTransformerDecoderLayer"`` (ADMap, IIA) or
            ``"DecoupledDetrTransformerDecoderLayer"`` (MapTRv2; needs ``neck=None``).
        num_vec_one2many: one-to-many instance queries after the ``num_vec`` one-to-one ones.
        code_size: point coordinates, 2 (x, y) or 3 (x, y, z).
        aux_bev_seg, aux_pv_seg, seg_classes: build ``seg_head`` / ``pv_seg_head`` with
            ``seg_classes`` output channels.
    """

    def __init__(self, embed_dims: int = 256, num_heads: int = 8, ffn_dims: int = 512,
                 num_layers: int = 6, num_decoders: int = 3, num_vec: int = 50, num_pts: int = 20,
                 num_classes: int = 3, bev_h: int = 200, bev_w: int = 100,
                 neck: dict | None = None, msda_points: int = 4, msda_heads: int | None = None,
                 dropout: float = 0.1, ffn_dropout: float | None = None,
                 msda_dropout: float | None = None, iia_dropout: float | None = None,
                 pc_range: Sequence[float] = PC_RANGE,
                 post_center_range: Sequence[float] | None = POST_CENTER_RANGE,
                 max_num: int = 50, encoder: nn.Module | None = None,
                 fuser: nn.Module | None = None, layer_type: str = ADMAP_LAYER,
                 num_vec_one2many: int = 0, code_size: int = 2, aux_bev_seg: bool = False,
                 aux_pv_seg: bool = False, seg_classes: int = 1):
        super().__init__()
        if layer_type not in (ADMAP_LAYER, DECOUPLED_LAYER):
            raise ValueError(f"unsupported decoder layer type {layer_type!r}")
        if layer_type == DECOUPLED_LAYER and neck is not None:
            raise ValueError("MapTRv2 decoupled decoder layers take no MPN neck (neck=None)")
        if num_vec_one2many < 0 or code_size not in (2, 3):
            raise ValueError(f"bad head layout: num_vec_one2many={num_vec_one2many}, "
                             f"code_size={code_size}")
        self.embed_dims = embed_dims
        self.layer_type = layer_type
        self.num_vec = num_vec
        self.num_vec_one2many = num_vec_one2many
        self.code_size = code_size
        self.num_pts = num_pts
        self.num_classes = num_classes
        self.num_layers = num_layers
        self.bev_h = bev_h
        self.bev_w = bev_w
        self.pc_range = list(pc_range)

        layer_kwargs = dict(embed_dims=embed_dims, num_heads=num_heads,
                            feedforward_channels=ffn_dims, num_levels=1, num_points=msda_points,
                            msda_heads=msda_heads, dropout=dropout, msda_dropout=msda_dropout,
                            ffn_drop=ffn_dropout)
        if layer_type == ADMAP_LAYER:
            # the official IIA is built for all instances (num_vec_one2one + num_vec_one2many)
            layer_kwargs.update(num_vec=self.num_vec_total, num_pts=num_pts, iia_dropout=iia_dropout)
        else:
            layer_kwargs.update(num_vec_one2one=num_vec, num_vec_one2many=num_vec_one2many,
                                num_pts_per_vec=num_pts)
        if neck is not None:
            self.neck = FastPN(**neck)
            if num_decoders < self.neck.num_outputs:
                raise ValueError(f"{num_decoders} decoder stacks for {self.neck.num_outputs} "
                                 "MPN outputs")
            decoder = nn.ModuleList([MapTRDecoder(num_layers, layer_type, **layer_kwargs)
                                     for _ in range(num_decoders)])
        else:
            self.neck = None
            decoder = MapTRDecoder(num_layers, layer_type, **layer_kwargs)
        self.transformer = PerceptionTransformer(decoder, embed_dims, encoder, fuser, code_size)

        cls, reg = cls_branch(embed_dims, num_classes), reg_branch(embed_dims, code_size)
        self.cls_branches = nn.ModuleList([copy.deepcopy(cls) for _ in range(num_layers)])
        self.reg_branches = nn.ModuleList([copy.deepcopy(reg) for _ in range(num_layers)])
        self.instance_embedding = nn.Embedding(self.num_vec_total, 2 * embed_dims)
        self.pts_embedding = nn.Embedding(num_pts, 2 * embed_dims)
        # built after the embeddings so that heads without them draw the same random weights
        if aux_bev_seg:
            self.seg_head = seg_head(embed_dims, seg_classes)
        if aux_pv_seg:
            self.pv_seg_head = seg_head(embed_dims, seg_classes)
        self.coder = MapTRNMSFreeCoder(pc_range, post_center_range, max_num, num_classes)
        self.init_weights()

    def init_weights(self) -> None:
        """Official initialisation of the decoder side (``MapTRHead.init_weights``).

        Xavier-uniform for every >1-d decoder / reference-point parameter, then the
        deformable-attention init, zero reference-point bias, and a prior of 0.01 on the
        classification bias. The lead's ``encoder`` / ``fuser`` are left as they are.
        """
        decoder, reference = self.transformer.decoder, self.transformer.reference_points
        for p in [*decoder.parameters(), reference.weight]:
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        for m in decoder.modules():
            if isinstance(m, CustomMSDeformableAttention):
                m.reset_parameters()
        nn.init.zeros_(reference.bias)
        for branch in self.cls_branches:
            nn.init.constant_(branch[-1].bias, -math.log((1 - 0.01) / 0.01))

    @property
    def num_vec_total(self) -> int:
        """Instance queries of the training structure: one-to-one + one-to-many."""
        return self.num_vec + self.num_vec_one2many

    @property
    def deploy_num_vec(self) -> int:
        """Instance queries official inference runs: MapTRv2 only the one-to-one ones, ADMap
        all (its layers never mask the one-to-many group)."""
        return self.num_vec if self.layer_type == DECOUPLED_LAYER else self.num_vec_total

    @property
    def num_stacks(self) -> int:
        """Decoder stacks that ``forward`` runs (= MPN outputs, 1 without MPN)."""
        return 1 if self.neck is None else self.neck.num_outputs

    @property
    def final_stack(self) -> int:
        """Stack that official inference decodes: the one fed by the last MPN output."""
        return self.num_stacks - 1

    def _stack(self, index: int) -> MapTRDecoder:
        return self.transformer.decoder if self.neck is None else self.transformer.decoder[index]

    def _queries(self, bs: int, num_vec: int) -> tuple[Tensor, Tensor, Tensor]:
        """query, query_pos (Q, B, C) and initial reference points (B, Q, code_size) of the
        first ``num_vec`` instance queries, Q = num_vec * num_pts."""
        embeds = (self.pts_embedding.weight[None] + self.instance_embedding.weight[:num_vec, None])
        query_pos, query = embeds.flatten(0, 1).split(self.embed_dims, dim=1)
        reference = self.transformer.reference_points(query_pos).sigmoid()
        reference = reference[None].expand(bs, -1, -1)
        return query[:, None].expand(-1, bs, -1), query_pos[:, None].expand(-1, bs, -1), reference

    def _decode_stack(self, bev: Tensor, index: int, num_vec: int) -> tuple[Tensor, Tensor]:
        """Per-layer states (L, B, Q, C) and points (L, B, num_vec, num_pts, code_size) of one
        stack run on the first ``num_vec`` instance queries."""
        bs, _, h, w = bev.shape
        if (h, w) != (self.bev_h, self.bev_w):
            raise ValueError(f"BEV map is {h}x{w}, the head is configured for "
                             f"{self.bev_h}x{self.bev_w} (rows x cols)")
        query, query_pos, reference = self._queries(bs, num_vec)
        value = bev.flatten(2).permute(2, 0, 1)
        # MapTRv2's decoupled layers apply the one2one / one2many blocking mask themselves
        # when they see all num_vec_total instances (and none for the one2one ones alone).
        states, _, points = self._stack(index)(query, query_pos, value, reference, [(h, w)],
                                               reg_branches=self.reg_branches, return_points=True)
        states = states.permute(0, 2, 1, 3)
        return states, points.view(self.num_layers, bs, num_vec, self.num_pts, self.code_size)

    def _classify(self, states: Tensor, layer: int) -> Tensor:
        """(B, num_vec * num_pts, C) states of one layer -> (B, num_vec, num_classes) logits."""
        bs = states.shape[0]
        pooled = states.view(bs, -1, self.num_pts, states.shape[-1]).mean(2)
        return self.cls_branches[layer](pooled)

    def bev_maps(self, bev: Tensor) -> list[Tensor]:
        """The maps the decoder stacks attend to (MPN outputs, or the BEV map itself)."""
        return [bev] if self.neck is None else self.neck(bev)

    def forward(self, bev: Tensor, img_feats: Tensor | None = None) -> dict[str, Tensor]:
        """bev (B, C, H, W) -> every stack's and layer's predictions (training structure).

        All ``num_vec_total`` instance queries run. Returns the one-to-one group's
        ``all_cls_scores`` (S, L, B, Q, K) logits, ``all_pts_preds`` (S, L, B, Q, P, D)
        normalised, ``all_bbox_preds`` (S, L, B, Q, 4) normalised cxcywh of (x, y), and
        ``bev_embed`` (S, B, C, H, W) (the maps the stacks attend to); S = ``num_stacks``,
        Q = ``num_vec``, K classes, D = ``code_size``. With one-to-many queries also
        ``one2many_outs``: the same three keys over the ``num_vec_one2many`` group. With the
        aux heads: ``seg`` (S, B, seg_classes, H, W) = ``seg_head`` of every ``bev_embed``
        map, and, when ``img_feats`` (B, N, C, fh, fw) (the FPN level, before any embedding)
        is given, ``pv_seg`` (B, N, seg_classes, fh, fw).
        """
        maps = self.bev_maps(bev)
        n, q = self.num_vec_total, self.num_vec
        all_cls, all_pts = [], []
        for index, bev_map in enumerate(maps):
            states, points = self._decode_stack(bev_map, index, n)
            all_cls.append(torch.stack([self._classify(states[layer], layer)
                                        for layer in range(self.num_layers)]))
            all_pts.append(points)
        all_cls_scores, all_pts_preds = torch.stack(all_cls), torch.stack(all_pts)
        one2one_pts = all_pts_preds[:, :, :, :q]
        out = dict(all_cls_scores=all_cls_scores[:, :, :, :q], all_pts_preds=one2one_pts,
                   all_bbox_preds=pts_to_cxcywh(one2one_pts), bev_embed=torch.stack(maps))
        if self.num_vec_one2many:
            many_pts = all_pts_preds[:, :, :, q:]
            out["one2many_outs"] = dict(all_cls_scores=all_cls_scores[:, :, :, q:],
                                        all_pts_preds=many_pts,
                                        all_bbox_preds=pts_to_cxcywh(many_pts))
        out.update(self.aux_seg(maps, img_feats))
        return out

    def aux_seg(self, maps: Sequence[Tensor], img_feats: Tensor | None = None) -> dict[str, Tensor]:
        """The auxiliary heads' logits: ``seg`` over each BEV map, ``pv_seg`` over the cameras'
        features (cameras flattened into the batch, as the official head); empty without heads."""
        out: dict[str, Tensor] = {}
        if hasattr(self, "seg_head"):
            out["seg"] = torch.stack([self.seg_head(m) for m in maps])
        if hasattr(self, "pv_seg_head") and img_feats is not None:
            b, n = img_feats.shape[:2]
            pv = self.pv_seg_head(img_feats.flatten(0, 1))
            out["pv_seg"] = pv.view(b, n, *pv.shape[1:])
        return out

    def forward_deploy(self, bev: Tensor) -> tuple[Tensor, Tensor]:
        """bev (B, C, H, W) -> final-branch ``(cls_logits (B, Q, K), pts_norm (B, Q, P, D))``.

        Official inference of the final branch: equals ``forward(bev)`` at
        ``[final_stack, -1]`` (MapTRv2: up to float rounding, it runs the one-to-one queries
        alone); skips the MPN side maps, the other stacks, the classification of all but the
        last layer and the auxiliary heads.
        """
        bev_map = bev if self.neck is None else self.neck.forward_deploy(bev)
        n, q = self.deploy_num_vec, self.num_vec
        states, points = self._decode_stack(bev_map, self.final_stack, n)
        cls_logits, pts_norm = self._classify(states[-1], self.num_layers - 1), points[-1]
        if n != q:
            cls_logits, pts_norm = cls_logits[:, :q], pts_norm[:, :q]
        return cls_logits, pts_norm

    def decode(self, cls_logits: Tensor, pts_norm: Tensor) -> dict[str, Tensor]:
        """Static-shape top-k decode of the final branch (see ``MapTRNMSFreeCoder.decode``)."""
        return self.coder.decode(cls_logits, pts_norm)

    def predict(self, bev: Tensor) -> list[dict[str, Tensor]]:
        """Official ``get_bboxes`` results per sample: bboxes, scores, labels, pts (metres)."""
        return self.coder.to_list(self.decode(*self.forward_deploy(bev)))
