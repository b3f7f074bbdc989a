"""Multi-scale deformable attention (Deformable DETR) in pure PyTorch.

Equivalent to the official ``CustomMSDeformableAttention``, whose forward always calls
mmcv's ``multi_scale_deformable_attn_pytorch``: bilinear ``grid_sample`` with zero padding,
``align_corners=False`` and grid = 2 * location - 1. Spatial shapes are Python ints, so the
graph is static and exports to ONNX (GridSample, opset >= 16).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

SpatialShapes = Sequence[tuple[int, int]]


def as_spatial_shapes(shapes: Tensor | SpatialShapes) -> list[tuple[int, int]]:
    """(num_levels, 2) tensor or sequence of (H, W) -> list of int pairs."""
    if isinstance(shapes, Tensor):
        shapes = shapes.tolist()
    return [(int(h), int(w)) for h, w in shapes]


def multi_scale_deformable_attn(value: Tensor, spatial_shapes: SpatialShapes,
                                sampling_locations: Tensor, attention_weights: Tensor) -> Tensor:
    """Weighted bilinear sampling of every level at the given locations.

    value: (B, sum(H*W), heads, D); sampling_locations: (B, Q, heads, levels, points, 2) in
    [0, 1] as (x, y); attention_weights: (B, Q, heads, levels, points).
    Returns (B, Q, heads * D).
    """
    bs, _, num_heads, head_dim = value.shape
    _, num_query, _, num_levels, num_points, _ = sampling_locations.shape
    grids = 2 * sampling_locations - 1
    sampled = []
    start = 0
    for level, (h, w) in enumerate(spatial_shapes):
        v = value[:, start:start + h * w]
        start += h * w
        v = v.flatten(2).transpose(1, 2).reshape(bs * num_heads, head_dim, h, w)
        g = grids[:, :, :, level].transpose(1, 2).flatten(0, 1)
        sampled.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros",
                                     align_corners=False))
    weights = attention_weights.transpose(1, 2).reshape(bs * num_heads, 1, num_query,
                                                        num_levels * num_points)
    out = (torch.stack(sampled, dim=-2).flatten(-2) * weights).sum(-1)
    return out.view(bs, num_heads * head_dim, num_query).transpose(1, 2)


class CustomMSDeformableAttention(nn.Module):
    """Decoder cross-attention from queries into the (single-level) BEV map.

    Sequence-first like the official module: query/query_pos (Q, B, C), value (sum HW, B, C),
    reference_points (B, Q, levels, 2) normalised (x ~ W, y ~ H), or (..., 4) boxes.
    Output = dropout(output_proj(attn)) + identity.
    """

    def __init__(self, embed_dims: int = 256, num_heads: int = 8, num_levels: int = 1,
                 num_points: int = 4, dropout: float = 0.1):
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims {embed_dims} not divisible by num_heads {num_heads}")
        self.embed_dims = embed_dims
        self.num_heads = num_heads
        self.num_levels = num_levels
        self.num_points = num_points
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Deformable-DETR init: offsets start on a ring of growing radius per head."""
        nn.init.zeros_(self.sampling_offsets.weight)
        angles = torch.arange(self.num_heads, dtype=torch.float32) * (2.0 * math.pi / self.num_heads)
        ring = torch.stack([angles.cos(), angles.sin()], -1)
        ring = ring / ring.abs().max(-1, keepdim=True)[0]
        ring = ring.view(self.num_heads, 1, 1, 2).repeat(1, self.num_levels, self.num_points, 1)
        ring = ring * torch.arange(1, self.num_points + 1, dtype=torch.float32).view(1, 1, -1, 1)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(ring.flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for lin in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, query: Tensor, value: Tensor, reference_points: Tensor,
                spatial_shapes: Tensor | SpatialShapes, query_pos: Tensor | None = None,
                identity: Tensor | None = None, key_padding_mask: Tensor | None = None) -> Tensor:
        shapes = as_spatial_shapes(spatial_shapes)
        identity = query if identity is None else identity
        if query_pos is not None:
            query = query + query_pos
        query = query.permute(1, 0, 2)
        value = value.permute(1, 0, 2)
        bs, num_query, _ = query.shape
        num_value = value.shape[1]
        if sum(h * w for h, w in shapes) != num_value:
            raise ValueError(f"spatial_shapes {shapes} do not cover {num_value} values")

        value = self.value_proj(value)
        if key_padding_mask is not None:
            value = value.masked_fill(key_padding_mask[..., None], 0.0)
        value = value.view(bs, num_value, self.num_heads, -1)
        heads, levels, points = self.num_heads, self.num_levels, self.num_points
        offsets = self.sampling_offsets(query).view(bs, num_query, heads, levels, points, 2)
        weights = self.attention_weights(query).view(bs, num_query, heads, levels * points)
        weights = weights.softmax(-1).view(bs, num_query, heads, levels, points)

        if reference_points.shape[-1] == 2:
            normalizer = torch.tensor([[w, h] for h, w in shapes], dtype=query.dtype,
                                      device=query.device)
            locations = reference_points[:, :, None, :, None, :] \
                + offsets / normalizer[None, None, None, :, None, :]
        elif reference_points.shape[-1] == 4:
            locations = reference_points[:, :, None, :, None, :2] \
                + offsets / points * reference_points[:, :, None, :, None, 2:] * 0.5
        else:
            raise ValueError(f"reference_points last dim must be 2 or 4, got "
                             f"{reference_points.shape[-1]}")

        out = multi_scale_deformable_attn(value, shapes, locations, weights)
        out = self.output_proj(out).permute(1, 0, 2)
        return self.dropout(out) + identity
