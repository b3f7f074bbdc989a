"""MapTR/ADMap decoder: one stack of post-norm layers with iterative reference refinement.

ADMap layer order (official ``CustomDetrTransformerDecoderLayer`` on mmcv's
BaseTransformerLayer): self-attention over all queries -> LN -> deformable cross-attention
into the BEV map -> LN -> instance interaction attention -> LN -> FFN -> LN. State-dict keys
follow mmcv: ``attentions.{0,1,2}``, ``ffns.0.layers.{0.0,1}``, ``norms.{0..3}``.
The stack can instead hold MapTRv2's ``DecoupledDetrTransformerDecoderLayer``
(``admap.modeling.transformer.decoupled_layer``): same key names, different modules.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from admap.config.translate import ADMAP_LAYER, DECOUPLED_LAYER
from admap.modeling.transformer.attention import MultiheadAttention
from admap.modeling.transformer.decoupled_layer import DecoupledDetrTransformerDecoderLayer
from admap.modeling.transformer.deformable_attention import CustomMSDeformableAttention, SpatialShapes
from admap.modeling.transformer.ffn import FFN, default_rate
from admap.modeling.transformer.instance_attention import CustomInstanceSelfAttention


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    """mmdet's clamped logit."""
    x = x.clamp(min=0, max=1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


class DecoderLayer(nn.Module):
    """One ADMap decoder layer; sequence-first queries (num_vec * num_pts, B, C).

    ``dropout`` is the self-attention's (mmcv ``dropout``: attention weights and output);
    ``msda_dropout``, ``iia_dropout`` and ``ffn_drop`` default to it.
    """

    def __init__(self, embed_dims: int = 256, num_heads: int = 8, feedforward_channels: int = 512,
                 num_vec: int = 50, num_pts: int = 20, num_levels: int = 1, num_points: int = 4,
                 msda_heads: int | None = None, dropout: float = 0.1,
                 msda_dropout: float | None = None, iia_dropout: float | None = None,
                 ffn_drop: float | None = None):
        super().__init__()
        self.embed_dims = embed_dims
        self.attentions = nn.ModuleList([
            MultiheadAttention(embed_dims, num_heads, dropout=dropout),
            CustomMSDeformableAttention(embed_dims, msda_heads or num_heads, num_levels,
                                        num_points, dropout=default_rate(msda_dropout, dropout)),
            CustomInstanceSelfAttention(embed_dims, num_heads, num_instance=num_vec,
                                        num_pts=num_pts, dropout=default_rate(iia_dropout, dropout)),
        ])
        self.ffns = nn.ModuleList([
            FFN(embed_dims, feedforward_channels, default_rate(ffn_drop, dropout))])
        self.norms = nn.ModuleList([nn.LayerNorm(embed_dims) for _ in range(4)])

    def forward(self, query: Tensor, query_pos: Tensor, value: Tensor, reference_points: Tensor,
                spatial_shapes: SpatialShapes) -> Tensor:
        """reference_points: (B, Q, num_levels, 2) normalised; value: (sum HW, B, C)."""
        self_attn, cross_attn, instance_attn = self.attentions
        query = self.norms[0](self_attn(query, query_pos=query_pos))
        query = self.norms[1](cross_attn(query, value, reference_points, spatial_shapes,
                                         query_pos=query_pos))
        query = self.norms[2](instance_attn(query, query_pos))
        return self.norms[3](self.ffns[0](query))


def decoder_layer_class(layer_type: str) -> type[nn.Module]:
    """Official layer type name -> our layer class; ValueError if unknown."""
    classes = {ADMAP_LAYER: DecoderLayer, DECOUPLED_LAYER: DecoupledDetrTransformerDecoderLayer}
    if layer_type not in classes:
        raise ValueError(f"unsupported decoder layer type {layer_type!r} (known: {sorted(classes)})")
    return classes[layer_type]


class MapTRDecoder(nn.Module):
    """A stack of decoder layers returning every layer's states and reference points.

    ``layer_type`` picks the layer: ``"CustomDetrTransformerDecoderLayer"`` (ADMap,
    ``DecoderLayer``) or ``"DecoupledDetrTransformerDecoderLayer"`` (MapTRv2); the other
    kwargs go to the layer. After layer ``l`` the reference points become
    ``sigmoid(reg_branches[l](out) + inverse_sigmoid(ref))``; the next layer gets them detached.
    """

    def __init__(self, num_layers: int = 6, layer_type: str = ADMAP_LAYER, **layer_kwargs):
        super().__init__()
        self.num_layers = num_layers
        self.layer_type = layer_type
        layer_cls = decoder_layer_class(layer_type)
        self.layers = nn.ModuleList([layer_cls(**layer_kwargs) for _ in range(num_layers)])

    def forward(self, query: Tensor, query_pos: Tensor, value: Tensor, reference_points: Tensor,
                spatial_shapes: SpatialShapes, reg_branches: Sequence[nn.Module] | None = None,
                return_points: bool = False, self_attn_mask: Tensor | None = None):
        """Run the stack.

        query/query_pos: (Q, B, C); value: (sum HW, B, C); reference_points: (B, Q, 2) in
        sigmoid space. Returns ``inter_states`` (L, Q, B, C) and ``inter_references``
        (L, B, Q, 2, detached). With ``return_points`` also the same refined points before the
        detach, (L, B, Q, 2): they carry the gradient the head's point predictions need.

        ``self_attn_mask`` (num_vec, num_vec) overrides the decoupled layers' inter-instance
        mask, which they otherwise build from their one2one / one2many counts. ADMap layers
        ignore it, as the official ADMap layer does.
        """
        extra = {"self_attn_mask": self_attn_mask} if self.layer_type == DECOUPLED_LAYER else {}
        states, references, points = [], [], []
        output = query
        for lid, layer in enumerate(self.layers):
            output = layer(output, query_pos, value, reference_points[..., None, :2],
                           spatial_shapes, **extra)
            if reg_branches is not None:
                delta = reg_branches[lid](output.permute(1, 0, 2))
                refined = (delta + inverse_sigmoid(reference_points)).sigmoid()
                points.append(refined)
                reference_points = refined.detach()
            states.append(output)
            references.append(reference_points)
        inter_states, inter_references = torch.stack(states), torch.stack(references)
        if not return_points:
            return inter_states, inter_references
        if reg_branches is None:
            raise ValueError("return_points needs reg_branches")
        return inter_states, inter_references, torch.stack(points)
