"""CPU speed machinery of the eager formulation: fused gather-GEMM, GEMM backend choice,
reused scratch memory and cached packed weights.

The layers keep the rules (which rows to gather, which taps to multiply); this module only
runs them fast in eager PyTorch. Nothing here is traced or exported: exported graphs use the
plain formulations of the layers (``exportable=True``), which ONNX Runtime schedules itself.

* ``planned_matmul``: ``relu(gather(features, rules) @ weight + bias + residual)`` over the
  plane-span groups of a ``TapPlan`` (see ``admap.modeling.lidar.sparse_conv``), written
  through ``out=`` into preallocated storage;
* ``ONEDNN_LINEAR`` / ``ONEDNN_MIN_CHANNELS`` / ``ONEDNN_MIN_ROWS``: whether and from which
  GEMM shape oneDNN's fused linear replaces MKL's GEMM;
* ``workspace``: the per-thread gather buffer, ``block_rows``: rows per gathered block;
* ``packed_weights``: oneDNN-packed weights kept per module across calls;
* ``csr_cell_sums``: the LSS cell sums of the eager formulation as one sparse (cells x
  pixels) times dense (pixels x C) product (MKL's CSR kernel where torch has it).
"""
from __future__ import annotations

import threading
import warnings
import weakref
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

if TYPE_CHECKING:
    from admap.modeling.lidar.sparse_conv import TapPlan

__all__ = [
    "GATHER_BLOCK_ELEMENTS",
    "ONEDNN_LINEAR",
    "ONEDNN_MIN_CHANNELS",
    "ONEDNN_MIN_ROWS",
    "block_rows",
    "csr_cell_sums",
    "packed_weights",
    "planned_matmul",
    "workspace",
]


GATHER_BLOCK_ELEMENTS = 1 << 21


def block_rows(width: int) -> int:
    """Rows per gathered block of ``width`` elements a row: the block stays in cache, which
    is faster than gathering all rows into one huge block."""
    return max(128, GATHER_BLOCK_ELEMENTS // width)


def _onednn_linear():
    """oneDNN's fp32 linear with a fused ReLU (``torch.ops.mkldnn._linear_pointwise``) and
    its weight pre-packing, or None where this PyTorch build lacks them or they do not
    reproduce a small matmul (then MKL's GEMM is used everywhere)."""
    try:
        if not torch.backends.mkldnn.is_available():
            return None
        linear = torch.ops.mkldnn._linear_pointwise.default
        pack = torch.ops.mkldnn._reorder_linear_weight.default
        a, w = torch.linspace(-1, 1, 24).reshape(3, 8), torch.linspace(1, -1, 16).reshape(2, 8)
        got = linear(a, pack(w, 3), torch.zeros(2), "relu", [None], "")
        if not torch.allclose(got, torch.relu(a @ w.t()), rtol=1e-5, atol=1e-6):
            return None
        return linear, pack
    except (AttributeError, RuntimeError, TypeError):
        return None


def _onednn_min_channels() -> int:
    """Output width from which eager GEMMs use oneDNN: 64 on AVX-512 CPUs, where oneDNN's
    GEMM scales better than MKL's over two threads at 64+ channels; none elsewhere, since on
    AVX2 CPUs MKL was faster throughout (measurements in the README)."""
    try:
        wide = torch.backends.cpu.get_cpu_capability().startswith("AVX512")
    except (AttributeError, RuntimeError):
        wide = False
    return 64 if wide else 1 << 30


ONEDNN_LINEAR = _onednn_linear()
ONEDNN_MIN_CHANNELS = _onednn_min_channels()
ONEDNN_MIN_ROWS = 1024


def _zero_padded(features: Tensor) -> Tensor:
    """``features`` with an appended zero row (the target of absent taps): the storage of a
    ``planned_matmul`` output already has it, anything else is copied."""
    base = features._base
    if base is not None and base.dim() == 2 and base.shape[0] == features.shape[0] + 1 \
            and base.shape[1] == features.shape[1] and base.data_ptr() == features.data_ptr() \
            and base.is_contiguous() and not bool(base[-1].any()):
        return base
    return torch.cat([features, features.new_zeros(1, features.shape[1])])


def _padded_empty(like: Tensor, rows: int, cols: int) -> Tensor:
    """Uninitialised (rows + 1, cols) storage whose last row is zero."""
    out = like.new_empty(rows + 1, cols)
    out[rows].zero_()
    return out


_WORKSPACE = threading.local()


def workspace(like: Tensor, numel: int) -> Tensor:
    """A per-thread scratch buffer of at least ``numel`` elements, reused by every conv: the
    gather blocks are the largest allocations of an encoder pass, and allocating them afresh
    makes the allocator map and fault in new pages for each conv. Threads never share it,
    so concurrent requests are safe. A buffer made under ``torch.inference_mode`` is an
    inference tensor, which may not be written outside that mode, so each mode has its own."""
    buffers = _WORKSPACE.__dict__.setdefault("buffers", {})
    key = (like.dtype, like.device, torch.is_inference_mode_enabled())
    buf = buffers.get(key)
    if buf is None or buf.numel() < numel:
        buf = buffers[key] = like.new_empty(max(numel, 1))
    return buf[:numel]


_PACKED: weakref.WeakKeyDictionary[nn.Module, tuple] = weakref.WeakKeyDictionary()


def packed_weights(owner: nn.Module, weight: Tensor, scale: Tensor | None) -> dict:
    """The cache of oneDNN-packed weights of ``owner`` (a conv module) for ``planned_matmul``,
    valid while its ``weight`` and the folded BatchNorm ``scale`` are unchanged (in-place
    updates bump ``_version``); a new, empty cache otherwise. Held weakly, so it goes with
    the module."""
    key = (weight.data_ptr(), weight._version, None if scale is None else tuple(scale.tolist()))
    cache = _PACKED.get(owner)
    if cache is None or cache[0] != key:
        cache = _PACKED[owner] = (key, {})
    return cache[1]


def planned_matmul(features: Tensor, plan: TapPlan, weight: Tensor, bias: Tensor | None = None,
                   residual: Tensor | None = None, relu: bool = False,
                   packed: dict | None = None) -> Tensor:
    """``relu(gather_matmul(...) + bias + residual)`` over a ``TapPlan``, for eager inference
    (it writes through ``out=``, so it has no autograd).

    ``weight`` is (K, Cin, Cout) in the plan's tap order. Every block is gathered into one
    reused buffer (``workspace``) and multiplied straight into its rows of the output, each
    group with only the weight taps of its span; bias, residual and ReLU are applied to the
    block while it is in cache. Wide outputs use oneDNN's GEMM where ``ONEDNN_MIN_CHANNELS``
    allows it. The result is a view of storage with a zero row after it, which the next conv
    gathers from without a copy. ``packed`` keeps oneDNN's packed weights per tap span across
    calls (see ``packed_weights``).
    """
    _k, cin, cout = weight.shape
    table = _zero_padded(features)
    store = _padded_empty(features, plan.rows, cout)
    out = store[:plan.rows]
    sizes = [min(b - a, block_rows((hi - lo) * cin)) * (hi - lo) for a, b, lo, hi, _ in plan.groups]
    buf = workspace(features, max(sizes, default=0) * cin).view(-1, cin)
    zero = features.new_zeros(cout) if bias is None else bias
    for a, b, lo, hi, rules in plan.groups:
        kc = (hi - lo) * cin
        w = weight[lo:hi].reshape(kc, cout)
        onednn = ONEDNN_LINEAR is not None and cout >= ONEDNN_MIN_CHANNELS and b - a >= ONEDNN_MIN_ROWS
        step = block_rows(kc)
        if onednn:
            linear, pack = ONEDNN_LINEAR
            wp = None if packed is None else packed.get((lo, hi))
            if wp is None:
                wp = pack(w.t().contiguous(), step)
                if packed is not None:
                    packed[(lo, hi)] = wp
            w = wp
        for i in range(0, b - a, step):
            idx = rules[i:i + step].reshape(-1)
            block = torch.index_select(table, 0, idx, out=buf[:idx.numel()]).view(-1, kc)
            dst = out[a + i:a + i + block.shape[0]]
            if onednn:
                fuse = "relu" if relu and residual is None else "none"
                dst.copy_(linear(block, w, zero, fuse, [None] if fuse == "relu" else [], ""))
            else:
                torch.addmm(zero, block, w, out=dst)
            if residual is not None:
                dst.add_(residual[a + i:a + i + block.shape[0]] if plan.order is None
                         else residual.index_select(0, plan.order[a + i:a + i + block.shape[0]]))
            if relu and (residual is not None or not onednn):
                dst.relu_()
    if plan.inverse is None:
        return out
    final = _padded_empty(features, plan.rows, cout)
    torch.index_select(out, 0, plan.inverse, out=final[:plan.rows])
    return final[:plan.rows]


def csr_cell_sums(values: Tensor, columns: Tensor, crow: Tensor, table: Tensor) -> Tensor:
    """``W @ table`` for the CSR matrix W (len(crow) - 1 rows, one per cell, sorted
    entries ``values`` at table rows ``columns``): each cell the sum of its own entries,
    without the (entries, C) features. Inference only: torch's backward through it drops
    duplicate (cell, column) entries."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
        w = torch.sparse_csr_tensor(crow, columns, values, size=(crow.numel() - 1, table.shape[0]),
                                    check_invariants=False)
    return w @ table
