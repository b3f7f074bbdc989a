"""Sparse 3-D convolution in plain PyTorch with the active-site rules of spconv 1.x.

A sparse tensor is a set of active sites ``coords`` (M, 4) int64 ``[b, x, y, z]`` with
``features`` (M, C). For a kernel tap ``k`` (row-major over (k0, k1, k2)) an output site
``p_out`` reads the input site ``p_in = p_out * stride - padding + k * dilation`` when that
site is active:

* ``SubMConv3d``: output sites are exactly the input sites (stride 1);
* ``SparseConv3d``: output sites are all positions reached by some active input
  (``p_out = (p_in + padding - k * dilation) / stride``, integral and inside the output
  grid), output grid ``(size + 2 * padding - dilation * (kernel - 1) - 1) // stride + 1``.

Both run as *gather -> matmul*: a dense lookup grid of site indices (with an empty
border, so taps need no bounds test) gives, for every output site, the (M_out, K) table of
input rows (absent taps point to an appended zero row); the gathered (M_out, K * Cin) block
is multiplied by the weight reshaped to (K * Cin, Cout). Taps are listed plane by plane
along the last kernel axis (z for this encoder). Strided output sites are the lookup's
occupancy OR-reduced over each kernel window. There is no scatter-add: the only scatters
write unique indices (lookup grids, inverse permutations), so results are exact and
deterministic in PyTorch and after ONNX export, and site counts stay data dependent
(``NonZero``) without any branch on tensor values.

Output sites are grouped by the span of kernel planes that hold an active input: a site on
top of a surface has nothing above it, so its group gathers and multiplies only the planes
at and below it, which skips the padded work of the absent planes.

Each conv has two formulations, chosen when it is built (``exportable``; a built model
switches with ``admap.deploy.strip.set_exportable``), never from the tracing state:

* eager (``exportable=False``): strided output sites by OR-ing strided slices, plane-span
  groups from a ``TapPlan`` run by ``admap.modeling.kernels.planned_matmul`` (blocks
  gathered into one reused buffer, fused epilogue, int32 rule tables);
* export (``exportable=True``): strided output sites by a 3-D max pool, the unmerged
  plane-span groups of ``span_groups`` (``NonZero`` rows, one GEMM each), int64 rules.
  Plain torch ops, so it also runs in eager mode (that is how both are tested).

Training (a gradient needed) with the eager formulation keeps the single padded block of
``gather_matmul``, which has autograd.

Weights keep the layout of the spconv copy vendored by mmdet3d: (k0, k1, k2, Cin, Cout).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from admap.modeling import kernels

Int3 = tuple[int, int, int]


def _triple(v: int | Sequence[int]) -> Int3:
    if isinstance(v, int):
        return (v, v, v)
    v = tuple(int(a) for a in v)
    if len(v) != 3:
        raise ValueError(f"expected an int or 3 ints, got {v}")
    return v


def conv_output_shape(shape: Sequence[int], kernel: Int3, stride: Int3, padding: Int3,
                      dilation: Int3) -> Int3:
    """Output grid of a (non-submanifold) sparse conv, spconv's formula."""
    return tuple((s + 2 * p - d * (k - 1) - 1) // st + 1
                 for s, k, st, p, d in zip(shape, kernel, stride, padding, dilation))


class SparseTensor:
    """Active sites of a batch of 3-D grids plus the lookup tables derived from them.

    ``cache`` holds site lookup grids and rule tables; tensors that share coordinates
    (outputs of submanifold convs, norms, activations) share it, as spconv's
    ``indice_key`` does.
    """

    def __init__(self, features: Tensor, coords: Tensor, spatial_shape: Sequence[int],
                 batch_size: int, cache: dict | None = None):
        self.features = features
        self.coords = coords
        self.spatial_shape = tuple(int(s) for s in spatial_shape)
        self.batch_size = int(batch_size)
        self.cache = {} if cache is None else cache

    def replace_feature(self, features: Tensor) -> SparseTensor:
        return SparseTensor(features, self.coords, self.spatial_shape, self.batch_size,
                            self.cache)

    def padded_shape(self, border: Int3) -> Int3:
        return tuple(s + 2 * b for s, b in zip(self.spatial_shape, border))

    def lookup(self, border: Int3 = (0, 0, 0)) -> Tensor:
        """Flat grid over (B, S0 + 2 b0, S1 + 2 b1, S2 + 2 b2): the row of the active site at
        each cell, M (an appended zero row) elsewhere, with ``b`` empty border cells on each
        side of each axis so that kernel taps need no bounds test. int32 when it fits."""
        key = ("lookup", border)
        if key not in self.cache:
            shape = self.padded_shape(border)
            volume = self.batch_size * math.prod(shape)
            dtype = torch.int32 if volume < 2**31 - 1 else torch.long
            m = self.coords.shape[0]
            grid = torch.full((volume,), m, dtype=dtype, device=self.coords.device)
            rows = torch.ones_like(self.coords[:, 0], dtype=dtype).cumsum(0, dtype=dtype) - 1
            shifted = self.coords + torch.tensor((0, *border), device=self.coords.device)
            self.cache[key] = grid.scatter_(0, linear_index(shifted, shape), rows)
        return self.cache[key]

    def dense(self) -> Tensor:
        """(B, C, D0, D1, D2) dense tensor, zeros at inactive cells."""
        c = self.features.shape[1]
        rows = torch.cat([self.features, self.features.new_zeros(1, c)])
        out = rows.index_select(0, self.lookup().long()).reshape(self.batch_size, *self.spatial_shape, c)
        return out.permute(0, 4, 1, 2, 3)


def linear_index(coords: Tensor, spatial_shape: Sequence[int]) -> Tensor:
    """Row-major cell index of [b, x, y, z] coordinates."""
    d0, d1, d2 = spatial_shape
    return ((coords[:, 0] * d0 + coords[:, 1]) * d1 + coords[:, 2]) * d2 + coords[:, 3]


def tap_rules(out_coords: Tensor, source: SparseTensor, kernel: Int3, stride: Int3,
              padding: Int3, dilation: Int3, dtype: torch.dtype = torch.long) -> Tensor:
    """(M_out, K) input row read by every output site and kernel tap; M_in where absent.

    Taps are plane-major (k2 outermost, then k0, k1), matching ``plane_major_weight``;
    ``p_in = p_out * stride - padding + k * dilation``. ``dtype`` int32 halves the table
    for eager inference.
    """
    border = _border(kernel, padding, dilation)
    shape = source.padded_shape(border)
    base = out_coords * torch.tensor((1, *stride), device=out_coords.device) \
        + torch.tensor((0, *(b - p for b, p in zip(border, padding))), device=out_coords.device)
    step = (shape[1] * shape[2], shape[2], 1)
    taps = torch.zeros((), dtype=torch.long)
    for axis in (2, 0, 1):
        t = torch.arange(kernel[axis]) * (dilation[axis] * step[axis])
        taps = (taps[..., None] + t).reshape(-1)
    taps = taps.to(out_coords.device)
    lookup = source.lookup(border)
    index = linear_index(base, shape)
    if dtype == torch.int32 and lookup.dtype == torch.int32:
        index = (index.to(torch.int32)[:, None] + taps.to(torch.int32)[None, :]).reshape(-1)
        return lookup.index_select(0, index).reshape(-1, taps.numel())
    index = (index[:, None] + taps[None, :]).reshape(-1)
    return lookup.index_select(0, index).reshape(-1, taps.numel()).to(dtype)


def plane_major_weight(weight: Tensor) -> Tensor:
    """(k0, k1, k2, Cin, Cout) weight as (K, Cin, Cout) in the tap order of ``tap_rules``."""
    return weight.permute(2, 0, 1, 3, 4).reshape(-1, weight.shape[3], weight.shape[4])


PLAN_MIN_ROWS = 256


def plane_span_group(rules: Tensor, num_inputs: int, planes: int) -> Tensor:
    """(M,) group ``first * planes + last`` of each row of a plane-major rule table: the
    first and last kernel plane (along k2) holding an active input; (planes - 1, planes - 1)
    for a row with none."""
    m, k = rules.shape
    present = rules.reshape(m, planes, k // planes).amin(2) < num_inputs
    first = torch.full_like(present[:, 0], planes - 1, dtype=torch.long)
    last = torch.zeros_like(first)
    for p in range(planes):
        first = torch.where(present[:, planes - 1 - p], planes - 1 - p, first)
        last = torch.where(present[:, p], p, last)
    return first * planes + torch.maximum(first, last)


class TapPlan:
    """A rule table split for the eager formulation: output rows grouped by the span of kernel
    planes (along k2) that hold an active input; each group gathers and multiplies only
    the taps of its span, a contiguous range of the plane-major taps.

    ``groups`` are ``(row0, row1, tap0, tap1, rules)`` over the rows sorted by group, with
    the group's (rows, tap1 - tap0) table; ``order`` lists the original row of each sorted
    row and ``inverse`` puts the sorted rows back in order (both None when no reordering was
    needed). Groups under ``min_rows`` rows join the full span,
    so GEMMs stay large.
    """

    def __init__(self, rules: Tensor, num_inputs: int, planes: int, min_rows: int | None = None):
        m, k = rules.shape
        min_rows = PLAN_MIN_ROWS if min_rows is None else min_rows
        per_plane = k // planes
        group = plane_span_group(rules, num_inputs, planes)
        counts = torch.bincount(group, minlength=planes * planes)
        small = (counts < min_rows) & (counts > 0)
        if bool(small.any()):
            group = torch.where(small, planes - 1, torch.arange(len(counts)))[group]
            counts = torch.bincount(group, minlength=planes * planes)
        counts = counts.tolist()
        self.rows = m
        if max(counts, default=0) == m:
            self.order, self.inverse = None, None
        else:
            self.order = torch.sort(group.to(torch.uint8), stable=True).indices if planes <= 16 \
                else torch.argsort(group, stable=True)
            self.inverse = torch.empty_like(self.order).index_copy_(0, self.order, torch.arange(m))
        self.groups, row = [], 0
        for g, n in enumerate(counts):
            if n:
                lo, hi = (g // planes) * per_plane, (g % planes + 1) * per_plane
                taps = rules.narrow(1, lo, hi - lo)
                sub = taps.contiguous() if self.order is None \
                    else taps.index_select(0, self.order[row:row + n])
                self.groups.append((row, row + n, lo, hi, sub))
                row += n


def _border(kernel: Int3, padding: Int3, dilation: Int3) -> Int3:
    """Empty cells on each side of the lookup grid so that every tap stays inside it."""
    return tuple(max(p, (k - 1) * d - p, 0) for k, p, d in zip(kernel, padding, dilation))


def strided_output_coords(source: SparseTensor, kernel: Int3, stride: Int3, padding: Int3,
                          dilation: Int3, *, exportable: bool = False) -> tuple[Tensor, Int3]:
    """Active output sites of a sparse conv, (M_out, 4) in row-major order, and their grid.

    Every cell ``p_out`` whose window ``p_out * stride - padding + k * dilation`` holds an
    active input: the occupancy of the bordered lookup grid OR-reduced over the taps. The
    eager formulation reduces one axis at a time with strided slices, the export
    formulation (``exportable``) with one 3-D max pool (``_pooled_output_coords``); both
    list the same sites in the same order.
    """
    out_shape = conv_output_shape(source.spatial_shape, kernel, stride, padding, dilation)
    border = _border(kernel, padding, dilation)
    occ = source.lookup(border).reshape(source.batch_size, *source.padded_shape(border)) \
        < source.coords.shape[0]
    if exportable and min(out_shape) > 0:
        return _pooled_output_coords(occ, border, out_shape, kernel, stride, padding, dilation), out_shape
    for axis in (2, 1, 0):
        start = border[axis] - padding[axis]
        hit = None
        for k in range(kernel[axis]):
            first = start + k * dilation[axis]
            taps = occ.narrow(axis + 1, first, (out_shape[axis] - 1) * stride[axis] + 1) \
                if out_shape[axis] > 0 else occ.narrow(axis + 1, 0, 0)
            taps = taps[(slice(None),) * (axis + 1) + (slice(None, None, stride[axis]),)]
            hit = taps if hit is None else hit | taps
        occ = hit
    return torch.nonzero(occ), out_shape


def _pooled_output_coords(occ: Tensor, border: Int3, out_shape: Int3, kernel: Int3, stride: Int3,
                          padding: Int3, dilation: Int3) -> Tensor:
    """``strided_output_coords`` of the export formulation: the OR over each window is a 3-D
    max pool of the float occupancy, which ONNX Runtime runs (cast included) faster than the
    strided ``Slice`` s of the eager formulation, while eager PyTorch runs it slower than the
    slices (measurements in the README)."""
    window = tuple(b - p for b, p in zip(border, padding))
    extent = tuple((o - 1) * s + (k - 1) * d + 1 for o, s, k, d in zip(out_shape, stride, kernel, dilation))
    occ = occ[(slice(None), *(slice(w, w + e) for w, e in zip(window, extent)))]
    hit = F.max_pool3d(occ.to(torch.float32)[:, None], kernel, stride, dilation=dilation)
    return torch.nonzero(hit[:, 0] > 0)


def gather_matmul(features: Tensor, rules: Tensor, weight: Tensor, *,
                  exportable: bool = False) -> Tensor:
    """sum_k features[rules[:, k]] @ weight[k] with absent taps (index M) reading zeros.

    ``weight`` is (K, Cin, Cout). The gathered (rows, K * Cin) block feeds one GEMM. The
    eager formulation processes the output rows in cache-sized chunks
    (``admap.modeling.kernels.block_rows``); the export formulation (``exportable``) uses
    one block, since the row count of a traced graph is symbolic.
    """
    k, cin, cout = weight.shape
    rows = torch.cat([features, features.new_zeros(1, cin)])
    w = weight.reshape(k * cin, cout)
    m = rules.shape[0]
    step = kernels.block_rows(k * cin)
    if exportable or m <= step:
        return rows.index_select(0, rules.reshape(-1)).reshape(m, k * cin) @ w
    parts = [rows.index_select(0, rules[i:i + step].reshape(-1)).reshape(-1, k * cin) @ w
             for i in range(0, m, step)]
    return torch.cat(parts)


def span_groups(rules: Tensor, num_inputs: int, planes: int) -> tuple[list, Tensor | None]:
    """The ``TapPlan`` grouping of the export formulation: every (first, last) plane span is
    a group (possibly empty, no merging), as ``(rows, tap0, tap1, rules)`` with the rows
    from ``NonZero``; returns the groups and the inverse of their concatenated row order.
    One plane gives a single full group and no inverse."""
    _m, k = rules.shape
    if planes == 1:
        return [(None, 0, k, rules)], None
    per_plane = k // planes
    group = plane_span_group(rules, num_inputs, planes)
    groups, order = [], []
    for f in range(planes):
        for last_plane in range(f, planes):
            rows = torch.nonzero(group == f * planes + last_plane)[:, 0]
            lo, hi = f * per_plane, (last_plane + 1) * per_plane
            groups.append((rows, lo, hi, rules.index_select(0, rows)[:, lo:hi]))
            order.append(rows)
    order = torch.cat(order)
    inverse = torch.zeros_like(order).scatter(0, order, torch.ones_like(order).cumsum(0) - 1)
    return groups, inverse


def grouped_matmul(features: Tensor, groups: list, inverse: Tensor | None, weight: Tensor,
                   bias: Tensor | None = None, residual: Tensor | None = None,
                   relu: bool = False) -> Tensor:
    """``relu(gather_matmul(...) + bias + residual)`` over ``span_groups``: one gather + GEMM
    per plane span, with bias (and ReLU when there is no residual) applied per group, where
    ONNX Runtime fuses them into the GEMM."""
    _k, cin, cout = weight.shape
    table = torch.cat([features, features.new_zeros(1, cin)])
    outs = []
    for _, lo, hi, rules in groups:
        kc = (hi - lo) * cin
        block = table.index_select(0, rules.reshape(-1)).reshape(rules.shape[0], kc)
        y = block @ weight[lo:hi].reshape(kc, cout)
        if bias is not None:
            y = y + bias
        outs.append(torch.relu(y) if relu and residual is None else y)
    out = torch.cat(outs) if len(outs) > 1 else outs[0]
    if inverse is not None:
        out = out.index_select(0, inverse)
    if residual is not None:
        out = out + residual
        if relu:
            out = torch.relu(out)
    return out


class SparseModule(nn.Module):
    """Marker for modules that take and return a ``SparseTensor``."""


class SparseConvNd(SparseModule):
    """Base of the sparse convs: spconv's constructor arguments and weight layout.

    ``exportable`` picks the formulation (see the module docstring): False for eager
    inference and training, True for a model that is traced or exported. ``indice_key`` is
    accepted for config compatibility; rule tables are shared through ``SparseTensor.cache``.
    """

    subm = False

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | Sequence[int] = 3,
                 stride: int | Sequence[int] = 1, padding: int | Sequence[int] = 0,
                 dilation: int | Sequence[int] = 1, bias: bool = False,
                 indice_key: str | None = None, exportable: bool = False):
        super().__init__()
        self.exportable = bool(exportable)
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = _triple(kernel_size)
        self.stride = _triple(stride)
        self.padding = _triple(padding)
        self.dilation = _triple(dilation)
        self.indice_key = indice_key
        if self.subm and self.stride != (1, 1, 1):
            raise ValueError("submanifold convolution requires stride 1")
        self.weight = nn.Parameter(torch.empty(*self.kernel_size, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        fan_in = self.in_channels * math.prod(self.kernel_size)
        bound = 1.0 / math.sqrt(fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def geometry(self) -> tuple:
        """``(kernel_size, stride, padding, dilation)``, as triples."""
        return (self.kernel_size, self.stride, self.padding, self.dilation)

    def forward(self, x: SparseTensor, scale: Tensor | None = None, shift: Tensor | None = None,
                residual: Tensor | None = None, relu: bool = False) -> SparseTensor:
        """``relu(conv(x) * scale + shift + residual)``: the conv, optionally followed by a
        per-channel affine (an eval-mode BatchNorm folded into the weight columns), a
        residual add of output-site features and a ReLU."""
        geom = self.geometry()
        w = plane_major_weight(self.weight)
        bias = self.bias
        if scale is not None:
            w = w * scale
            bias = shift if bias is None else bias * scale + shift
        elif shift is not None:
            bias = shift if bias is None else bias + shift
        needs_grad = torch.is_grad_enabled() and (w.requires_grad or x.features.requires_grad)
        planned = not self.exportable and not needs_grad
        dtype = torch.int32 if planned else torch.long
        if self.subm:
            out_coords, out_shape, cache = x.coords, x.spatial_shape, x.cache
            key = ("subm", dtype, *geom)
            if key not in cache:
                cache[key] = tap_rules(x.coords, x, *geom, dtype=dtype)
            rules = cache[key]
        else:
            out_coords, out_shape = strided_output_coords(x, *geom, exportable=self.exportable)
            rules, cache = tap_rules(out_coords, x, *geom, dtype=dtype), None
        if planned:
            plan = self._plan(x, ("plan", *geom), TapPlan, rules)
            feats = kernels.planned_matmul(x.features, plan, w, bias, residual, relu,
                                           kernels.packed_weights(self, self.weight, scale))
        elif self.exportable:
            plan = self._plan(x, ("span_groups", *geom), span_groups, rules)
            feats = grouped_matmul(x.features, *plan, w, bias, residual, relu)
        else:
            feats = gather_matmul(x.features, rules, w)
            if bias is not None:
                feats = feats + bias
            if residual is not None:
                feats = feats + residual
            if relu:
                feats = torch.relu(feats)
        return SparseTensor(feats, out_coords, out_shape, x.batch_size, cache)

    def _plan(self, x: SparseTensor, key: tuple, build, rules: Tensor):
        """``build(rules, M_in, planes)``, shared through the cache by the submanifold convs
        of one set of sites."""
        plan = x.cache.get(key) if self.subm else None
        if plan is None:
            plan = build(rules, x.features.shape[0], self.kernel_size[2])
            if self.subm:
                x.cache[key] = plan
        return plan

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, padding={self.padding}, dilation={self.dilation}, "
                f"bias={self.bias is not None}, exportable={self.exportable}")


class SubMConv3d(SparseConvNd):
    """Submanifold sparse conv: outputs only at the active input sites."""

    subm = True


class SparseConv3d(SparseConvNd):
    """Regular (strided) sparse conv: outputs at every site reached by an active input."""
