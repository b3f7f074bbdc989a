"""MapTRv2 decoder layer with decoupled self-attention (``DecoupledDetrTransformerDecoderLayer``).

Queries are sequence-first, (num_vec * num_pts, B, C) with row = vec * num_pts + pt. One
layer runs, post-norm:

1. inter-instance attention: the queries regrouped as (num_vec, num_pts * B, C), i.e. a
   sequence over the instances for every (point, sample) pair, with the one-to-one /
   one-to-many blocking mask;
2. intra-instance attention: (num_pts, num_vec * B, C), a sequence over each instance's
   points, no mask;
3. deformable cross-attention into the BEV map; 4. FFN. A LayerNorm follows each step.

Both self-attentions are mmcv ``MultiheadAttention`` (residual = the regrouped input,
``query_pos`` regrouped alike and added to query and key). State-dict keys are the official
ones: ``attentions.{0,1}.attn.*`` (the two MHAs), ``attentions.2.*`` (deformable),
``norms.{0..3}``, ``ffns.0.layers.{0.0,1}``.

The blocking mask comes from the configured ``num_vec_one2one`` / ``num_vec_one2many``; the
number of instances in a call is read from the query's (static) shape. With all
``num_vec_one2one + num_vec_one2many`` instances the mask applies; with only the
``num_vec_one2one`` first ones (MapTRv2 inference) there is nothing to block.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from admap.modeling.transformer.attention import MultiheadAttention
from admap.modeling.transformer.deformable_attention import CustomMSDeformableAttention, SpatialShapes
from admap.modeling.transformer.ffn import FFN, default_rate


def one2many_attn_mask(num_vec_one2one: int, num_vec_one2many: int,
                       device: torch.device | None = None) -> Tensor:
    """(N, N) bool, N = one2one + one2many, True = blocked: each group sees only itself."""
    num_vec = num_vec_one2one + num_vec_one2many
    is_many = torch.arange(num_vec, device=device) >= num_vec_one2one
    return is_many[:, None] != is_many[None, :]


class DecoupledDetrTransformerDecoderLayer(nn.Module):
    """One MapTRv2 decoder layer (see the module docstring).

    ``dropout`` is both self-attentions' (mmcv ``dropout``: attention weights and output);
    ``msda_dropout`` and ``ffn_drop`` default to it. ``msda_heads`` defaults to ``num_heads``.
    """

    def __init__(self, embed_dims: int = 256, num_heads: int = 8, feedforward_channels: int = 512,
                 num_vec_one2one: int = 50, num_vec_one2many: int = 0, num_pts_per_vec: int = 20,
                 num_levels: int = 1, num_points: int = 4, msda_heads: int | None = None,
                 dropout: float = 0.1, msda_dropout: float | None = None,
                 ffn_drop: float | None = None):
        super().__init__()
        if num_vec_one2one <= 0 or num_vec_one2many < 0 or num_pts_per_vec <= 0:
            raise ValueError(f"bad query layout: {num_vec_one2one} one2one + {num_vec_one2many} "
                             f"one2many instances of {num_pts_per_vec} points")
        self.embed_dims = embed_dims
        self.num_vec_one2one = num_vec_one2one
        self.num_vec_one2many = num_vec_one2many
        self.num_pts_per_vec = num_pts_per_vec
        self.attentions = nn.ModuleList([
            MultiheadAttention(embed_dims, num_heads, dropout=dropout),
            MultiheadAttention(embed_dims, num_heads, dropout=dropout),
            CustomMSDeformableAttention(embed_dims, msda_heads or num_heads, num_levels,
                                        num_points, dropout=default_rate(msda_dropout, dropout)),
        ])
        self.ffns = nn.ModuleList([
            FFN(embed_dims, feedforward_channels, default_rate(ffn_drop, dropout))])
        self.norms = nn.ModuleList([nn.LayerNorm(embed_dims) for _ in range(4)])
        # A constant of the configuration, not a checkpoint entry.
        self.register_buffer("one2many_mask", one2many_attn_mask(num_vec_one2one, num_vec_one2many),
                             persistent=False)

    def instance_attn_mask(self, num_vec: int) -> Tensor | None:
        """The inter-instance mask for ``num_vec`` instances (None: nothing is blocked)."""
        if num_vec == self.num_vec_one2one + self.num_vec_one2many:
            return self.one2many_mask if self.num_vec_one2many else None
        if num_vec == self.num_vec_one2one:
            return None
        raise ValueError(f"{num_vec} instances; the layer is configured for "
                         f"{self.num_vec_one2one} one2one (+ {self.num_vec_one2many} one2many)")

    def forward(self, query: Tensor, query_pos: Tensor, value: Tensor, reference_points: Tensor,
                spatial_shapes: SpatialShapes, self_attn_mask: Tensor | None = None) -> Tensor:
        """query/query_pos (N * P, B, C); value (sum HW, B, C); reference_points
        (B, N * P, num_levels, 2) normalised. ``self_attn_mask`` (N, N) overrides the
        configured inter-instance mask (bool, True = blocked, or additive float)."""
        num_query, bs, dims = query.shape
        pts = self.num_pts_per_vec
        if num_query % pts:
            raise ValueError(f"{num_query} queries are not instances of {pts} points")
        num_vec = num_query // pts
        mask = self.instance_attn_mask(num_vec) if self_attn_mask is None else self_attn_mask
        inter_attn, intra_attn, cross_attn = self.attentions

        # (N*P, B, C) -> (N, P*B, C): attention across instances, per point and sample.
        by_vec_pos = _instances_first(query_pos, num_vec, pts)
        out = inter_attn(_instances_first(query, num_vec, pts), query_pos=by_vec_pos,
                         key_pos=by_vec_pos, attn_mask=mask)
        query = self.norms[0](out.reshape(num_query, bs, dims))

        # (N*P, B, C) -> (P, N*B, C): attention across the points of each instance.
        by_pt_pos = _points_first(query_pos, num_vec, pts)
        out = intra_attn(_points_first(query, num_vec, pts), query_pos=by_pt_pos,
                         key_pos=by_pt_pos)
        query = self.norms[1](out.reshape(pts, num_vec, bs, dims).transpose(0, 1)
                              .reshape(num_query, bs, dims))

        query = self.norms[2](cross_attn(query, value, reference_points, spatial_shapes,
                                         query_pos=query_pos))
        return self.norms[3](self.ffns[0](query))


def _instances_first(x: Tensor, num_vec: int, pts: int) -> Tensor:
    """(N*P, B, C) -> (N, P*B, C), row-major over (pt, sample)."""
    return x.reshape(num_vec, pts * x.shape[1], x.shape[2])


def _points_first(x: Tensor, num_vec: int, pts: int) -> Tensor:
    """(N*P, B, C) -> (P, N*B, C), row-major over (vec, sample)."""
    bs, dims = x.shape[1], x.shape[2]
    return x.reshape(num_vec, pts, bs, dims).transpose(0, 1).reshape(pts, num_vec * bs, dims)
