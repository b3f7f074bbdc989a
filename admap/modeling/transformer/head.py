"""ADMap ``pts_bbox_head`` (MapTRHead with the MPN neck), from the fused BEV map onwards.

Training/eval structure (``forward``): MPN -> S maps; map i feeds decoder stack i; every
layer of every stack gets classification and point predictions (cls/reg branches are shared
across stacks). Deploy structure (``forward_deploy``): only the map and stack that official
inference decodes, classification only on the last layer.

State-dict layout matches the official head under ``pts_bbox_head.``; modules the official
head builds but never uses (positional_encoding, code_weights, transformer.level_embeds /
cams_embeds / can_bus_mlp / compress_layer, the SECOND ``backbone``, loss buffers) are not
built (see ``admap.modeling.checkpoint.DEAD_HEAD_PREFIXES``).
"""
from __future__ import annotations

import copy
import math
from typing import Sequence

import torch
from torch import Tensor, nn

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


class PerceptionTransformer(nn.Module):
    """Container reproducing the official ``transformer.`` key paths.

    ``decoder`` is a ModuleList of stacks (one per MPN output) or, without the MPN, a single
    stack. ``encoder`` (camera LSS) and ``fuser`` are optional prebuilt modules that only sit
    here for the checkpoint layout; the head never calls them.
    """

    def __init__(self, decoder: nn.Module, embed_dims: int, encoder: nn.Module | None = None,
                 fuser: nn.Module | None = None):
        super().__init__()
        if encoder is not None:
            self.encoder = encoder
        if fuser is not None:
            self.fuser = fuser
        self.decoder = decoder
        self.reference_points = nn.Linear(embed_dims, 2)


class MapTRHead(nn.Module):
    """MapTR/ADMap map head.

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
                 fuser: nn.Module | None = None):
        super().__init__()
        self.embed_dims = embed_dims
        self.num_vec = num_vec
        self.num_pts = num_pts
        self.num_classes = num_classes
        self.num_layers = num_layers
        self.bev_h = bev_h
        self.bev_w = bev_w
        self.pc_range = list(pc_range)

        layer_kwargs = dict(embed_dims=embed_dims, num_heads=num_heads,
                            feedforward_channels=ffn_dims, num_vec=num_vec, num_pts=num_pts,
                            num_levels=1, num_points=msda_points, msda_heads=msda_heads,
                            dropout=dropout, msda_dropout=msda_dropout,
                            iia_dropout=iia_dropout, ffn_drop=ffn_dropout)
        if neck is not None:
            self.neck = FastPN(**neck)
            if num_decoders < self.neck.num_outputs:
                raise ValueError(f"{num_decoders} decoder stacks for {self.neck.num_outputs} "
                                 "MPN outputs")
            decoder = nn.ModuleList([MapTRDecoder(num_layers, **layer_kwargs)
                                     for _ in range(num_decoders)])
        else:
            self.neck = None
            decoder = MapTRDecoder(num_layers, **layer_kwargs)
        self.transformer = PerceptionTransformer(decoder, embed_dims, encoder, fuser)

        cls, reg = cls_branch(embed_dims, num_classes), reg_branch(embed_dims)
        self.cls_branches = nn.ModuleList([copy.deepcopy(cls) for _ in range(num_layers)])
        self.reg_branches = nn.ModuleList([copy.deepcopy(reg) for _ in range(num_layers)])
        self.instance_embedding = nn.Embedding(num_vec, 2 * embed_dims)
        self.pts_embedding = nn.Embedding(num_pts, 2 * embed_dims)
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
    def num_stacks(self) -> int:
        """Decoder stacks that ``forward`` runs (= MPN outputs, 1 without MPN)."""
        return 1 if self.neck is None else self.neck.num_outputs

    @property
    def final_stack(self) -> int:
        """Stack that official inference decodes: the one fed by the last MPN output."""
        return self.num_stacks - 1

    def _stack(self, index: int) -> MapTRDecoder:
        return self.transformer.decoder if self.neck is None else self.transformer.decoder[index]

    def _queries(self, bs: int) -> tuple[Tensor, Tensor, Tensor]:
        """query, query_pos (Q, B, C) and initial reference points (B, Q, 2)."""
        embeds = (self.pts_embedding.weight[None] + self.instance_embedding.weight[:, None])
        query_pos, query = embeds.flatten(0, 1).split(self.embed_dims, dim=1)
        reference = self.transformer.reference_points(query_pos).sigmoid()
        reference = reference[None].expand(bs, -1, -1)
        return query[:, None].expand(-1, bs, -1), query_pos[:, None].expand(-1, bs, -1), reference

    def _decode_stack(self, bev: Tensor, index: int) -> tuple[Tensor, Tensor]:
        """Per-layer states (L, B, Q, C) and points (L, B, num_vec, num_pts, 2) of one stack."""
        bs, _, h, w = bev.shape
        if (h, w) != (self.bev_h, self.bev_w):
            raise ValueError(f"BEV map is {h}x{w}, the head is configured for "
                             f"{self.bev_h}x{self.bev_w} (rows x cols)")
        query, query_pos, reference = self._queries(bs)
        value = bev.flatten(2).permute(2, 0, 1)
        states, _, points = self._stack(index)(query, query_pos, value, reference, [(h, w)],
                                               reg_branches=self.reg_branches, return_points=True)
        states = states.permute(0, 2, 1, 3)
        return states, points.view(self.num_layers, bs, self.num_vec, self.num_pts, 2)

    def _classify(self, states: Tensor, layer: int) -> Tensor:
        """(B, Q, C) states of one layer -> (B, num_vec, num_classes) logits."""
        bs = states.shape[0]
        pooled = states.view(bs, self.num_vec, self.num_pts, -1).mean(2)
        return self.cls_branches[layer](pooled)

    def bev_maps(self, bev: Tensor) -> list[Tensor]:
        """The maps the decoder stacks attend to (MPN outputs, or the BEV map itself)."""
        return [bev] if self.neck is None else self.neck(bev)

    def forward(self, bev: Tensor) -> dict[str, Tensor]:
        """bev (B, C, H, W) -> every stack's and layer's predictions.

        Returns ``all_cls_scores`` (S, L, B, Q, C) logits, ``all_pts_preds`` (S, L, B, Q, P, 2)
        normalised, ``all_bbox_preds`` (S, L, B, Q, 4) normalised cxcywh and ``bev_embed``
        (S, B, C, H, W); S = ``num_stacks``, Q = ``num_vec``.
        """
        maps = self.bev_maps(bev)
        all_cls, all_pts = [], []
        for index, bev_map in enumerate(maps):
            states, points = self._decode_stack(bev_map, index)
            all_cls.append(torch.stack([self._classify(states[l], l)
                                        for l in range(self.num_layers)]))
            all_pts.append(points)
        all_pts_preds = torch.stack(all_pts)
        return dict(all_cls_scores=torch.stack(all_cls), all_pts_preds=all_pts_preds,
                    all_bbox_preds=pts_to_cxcywh(all_pts_preds), bev_embed=torch.stack(maps))

    def forward_deploy(self, bev: Tensor) -> tuple[Tensor, Tensor]:
        """bev (B, C, H, W) -> final-branch ``(cls_logits (B, Q, C), pts_norm (B, Q, P, 2))``.

        Equals ``forward(bev)`` at ``[final_stack, -1]``; skips the MPN side maps, the other
        stacks and the classification of all but the last layer.
        """
        bev_map = bev if self.neck is None else self.neck.forward_deploy(bev)
        states, points = self._decode_stack(bev_map, self.final_stack)
        return self._classify(states[-1], self.num_layers - 1), points[-1]

    def decode(self, cls_logits: Tensor, pts_norm: Tensor) -> dict[str, Tensor]:
        """Static-shape top-k decode of the final branch (see ``MapTRNMSFreeCoder.decode``)."""
        return self.coder.decode(cls_logits, pts_norm)

    def predict(self, bev: Tensor) -> list[dict[str, Tensor]]:
        """Official ``get_bboxes`` results per sample: bboxes, scores, labels, pts (metres)."""
        return self.coder.to_list(self.decode(*self.forward_deploy(bev)))
