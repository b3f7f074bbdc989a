"""ADMap instance interaction attention (IIA), the official ``CustomInstanceSelfAttention``.

Two attentions that share one input projection:

1. instance level: each instance's ``num_pts`` point queries (and, with separate weights,
   their positional embeddings) are concatenated and compressed by Conv1d(k=1) + BN + ReLU
   into one instance token; multi-head attention among the instances (positional embedding
   added to q, k *and* v) with ``out_proj_instance``; the result is added to every point of
   the instance;
2. point level: multi-head attention among the points inside each instance (positional
   embedding again added to q, k and v) with ``out_proj``, then the residual.

Dropout acts on the attention weights only, and only in training.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from admap.modeling.transformer.attention import in_projection, scaled_dot_product


def _compressor(num_pts: int, embed_dims: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(num_pts * embed_dims, embed_dims, kernel_size=1),
                         nn.BatchNorm1d(embed_dims), nn.ReLU())


class CustomInstanceSelfAttention(nn.Module):
    """IIA over sequence-first queries (num_instance * num_pts, B, C), row = vec * num_pts + pt."""

    def __init__(self, embed_dims: int, num_heads: int, num_instance: int = 50,
                 num_pts: int = 20, dropout: float = 0.0):
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims {embed_dims} not divisible by num_heads {num_heads}")
        self.embed_dims = embed_dims
        self.num_heads = num_heads
        self.num_instance = num_instance
        self.num_pts = num_pts
        self.dropout = dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dims, embed_dims))
        self.in_proj_bias = nn.Parameter(torch.empty(3 * embed_dims))
        self.out_proj = nn.Linear(embed_dims, embed_dims)
        self.out_proj_instance = nn.Linear(embed_dims, embed_dims)
        self.instance_compress = _compressor(num_pts, embed_dims)
        self.instance_compress_pos = _compressor(num_pts, embed_dims)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.in_proj_bias)
        nn.init.zeros_(self.out_proj.bias)
        nn.init.zeros_(self.out_proj_instance.bias)

    def _attend(self, x: Tensor, out_proj: nn.Linear) -> Tensor:
        q, k, v = in_projection(x, x, x, self.in_proj_weight, self.in_proj_bias)
        out = scaled_dot_product(q, k, v, self.num_heads, self.dropout, self.training)
        return out_proj(out)

    def _compress(self, x: Tensor, compressor: nn.Sequential) -> Tensor:
        """(I*P, B, C) -> one token per instance, (I, B, C)."""
        inst, pts, c = self.num_instance, self.num_pts, self.embed_dims
        x = x.reshape(inst, pts, -1, c).permute(2, 1, 3, 0).reshape(-1, pts * c, inst)
        return compressor(x).permute(2, 0, 1)

    def forward(self, query: Tensor, query_pos: Tensor, identity: Tensor | None = None) -> Tensor:
        inst, pts, c = self.num_instance, self.num_pts, self.embed_dims
        identity = query if identity is None else identity
        instance = self._compress(query, self.instance_compress)
        instance_pos = self._compress(query_pos, self.instance_compress_pos)
        out_instance = self._attend(instance + instance_pos, self.out_proj_instance)

        points = query.reshape(inst, pts, -1, c) + out_instance[:, None]
        points = points.transpose(0, 1).reshape(pts, -1, c)
        points_pos = query_pos.reshape(inst, pts, -1, c).transpose(0, 1).reshape(pts, -1, c)
        out = self._attend(points + points_pos, self.out_proj)
        out = out.reshape(pts, inst, -1, c).transpose(0, 1).reshape(inst * pts, -1, c)
        return identity + out


IIA = CustomInstanceSelfAttention
