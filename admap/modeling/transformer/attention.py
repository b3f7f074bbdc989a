"""Multi-head attention written with plain matmul/softmax, laid out like mmcv's.

The official code goes through ``nn.MultiheadAttention`` (and a copy of its functional
form that picks a projection path with ``torch.equal(query, key)``). Here q, k and v are
always projected separately from the stacked ``in_proj_weight``: the same numbers, no
data-dependent branch, and only ops that ONNX has.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def scaled_dot_product(q: Tensor, k: Tensor, v: Tensor, num_heads: int, dropout_p: float = 0.0,
                       training: bool = False, attn_mask: Tensor | None = None,
                       key_padding_mask: Tensor | None = None) -> Tensor:
    """Multi-head attention core on projected, sequence-first tensors.

    q: (L, N, E); k, v: (S, N, E). ``attn_mask`` is (L, S) bool (True = blocked) or additive
    float; ``key_padding_mask`` is (N, S) bool. Dropout acts on the attention weights, as in
    ``F.multi_head_attention_forward``. Returns (L, N, E) before the output projection.
    """
    tgt_len, bsz, embed_dims = q.shape
    src_len = k.shape[0]
    head_dim = embed_dims // num_heads
    q = q.reshape(tgt_len, bsz * num_heads, head_dim).transpose(0, 1) * head_dim ** -0.5
    k = k.reshape(src_len, bsz * num_heads, head_dim).transpose(0, 1)
    v = v.reshape(src_len, bsz * num_heads, head_dim).transpose(0, 1)
    weights = torch.bmm(q, k.transpose(1, 2))
    if attn_mask is not None:
        if attn_mask.dtype == torch.bool:
            weights = weights.masked_fill(attn_mask[None], float("-inf"))
        else:
            weights = weights + attn_mask[None]
    if key_padding_mask is not None:
        weights = weights.view(bsz, num_heads, tgt_len, src_len)
        weights = weights.masked_fill(key_padding_mask[:, None, None, :], float("-inf"))
        weights = weights.view(bsz * num_heads, tgt_len, src_len)
    weights = F.dropout(weights.softmax(dim=-1), p=dropout_p, training=training)
    out = torch.bmm(weights, v)
    return out.transpose(0, 1).reshape(tgt_len, bsz, embed_dims)


def in_projection(query: Tensor, key: Tensor, value: Tensor, weight: Tensor,
                  bias: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """Project q, k, v with the three (E, E) blocks of a stacked (3E, E) weight."""
    w_q, w_k, w_v = weight.chunk(3, dim=0)
    b_q, b_k, b_v = bias.chunk(3, dim=0) if bias is not None else (None, None, None)
    return F.linear(query, w_q, b_q), F.linear(key, w_k, b_k), F.linear(value, w_v, b_v)


class MultiheadAttentionCore(nn.Module):
    """Drop-in for ``nn.MultiheadAttention`` (same parameter names), sequence-first only."""

    def __init__(self, embed_dims: int, num_heads: int, dropout: float = 0.0, bias: bool = True):
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims {embed_dims} not divisible by num_heads {num_heads}")
        self.embed_dims = embed_dims
        self.num_heads = num_heads
        self.dropout = dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dims, embed_dims))
        self.in_proj_bias = nn.Parameter(torch.empty(3 * embed_dims)) if bias else None
        self.out_proj = nn.Linear(embed_dims, embed_dims, bias=bias)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.xavier_uniform_(self.in_proj_weight)
        if self.in_proj_bias is not None:
            nn.init.zeros_(self.in_proj_bias)
            nn.init.zeros_(self.out_proj.bias)

    def forward(self, query: Tensor, key: Tensor, value: Tensor, attn_mask: Tensor | None = None,
                key_padding_mask: Tensor | None = None) -> Tensor:
        q, k, v = in_projection(query, key, value, self.in_proj_weight, self.in_proj_bias)
        out = scaled_dot_product(q, k, v, self.num_heads, self.dropout, self.training,
                                 attn_mask, key_padding_mask)
        return self.out_proj(out)


class MultiheadAttention(nn.Module):
    """mmcv ``MultiheadAttention``: positional embeddings, attention, dropout, residual.

    ``query_pos`` is added to the query and ``key_pos`` (defaulting to ``query_pos`` when the
    shapes agree) to the key, never to the value. ``dropout`` follows mmcv's deprecated
    argument: it sets both the attention-weight dropout and the dropout on the output
    before the residual. Inputs are sequence-first: (L, N, E).
    """

    def __init__(self, embed_dims: int, num_heads: int, dropout: float = 0.0,
                 attn_drop: float | None = None, proj_drop: float = 0.0):
        super().__init__()
        self.embed_dims = embed_dims
        self.num_heads = num_heads
        self.attn = MultiheadAttentionCore(embed_dims, num_heads,
                                           dropout if attn_drop is None else attn_drop)
        self.proj_drop = nn.Dropout(proj_drop)
        self.dropout_layer = nn.Dropout(dropout)

    def forward(self, query: Tensor, key: Tensor | None = None, value: Tensor | None = None,
                identity: Tensor | None = None, query_pos: Tensor | None = None,
                key_pos: Tensor | None = None, attn_mask: Tensor | None = None,
                key_padding_mask: Tensor | None = None) -> Tensor:
        key = query if key is None else key
        value = key if value is None else value
        identity = query if identity is None else identity
        if key_pos is None and query_pos is not None and query_pos.shape == key.shape:
            key_pos = query_pos
        if query_pos is not None:
            query = query + query_pos
        if key_pos is not None:
            key = key + key_pos
        out = self.attn(query, key, value, attn_mask=attn_mask, key_padding_mask=key_padding_mask)
        return identity + self.dropout_layer(self.proj_drop(out))
