"""Bicubic resize as two small matrix products (torch's ``mode="bicubic"``,
``align_corners=False``).

For fixed input and output sizes, bicubic interpolation is a fixed linear map per axis: row
``i`` of the (out, in) matrix holds the four cubic-convolution weights (A = -0.75) of output
pixel ``i`` at source ``(i + 0.5) * in / out - 0.5``, taps clamped to the border as torch's
kernel clamps them (weights of a clamped tap add up on the border pixel). ``resize`` is then
``rows @ x @ cols^T``, which every runtime runs at its GEMM rate, instead of a Resize node.
The matrices are made once per (in, out) size pair, in float64, and cast to the input's dtype;
they are made in numpy, so an export holds them as constants instead of tracing their making.
"""
from __future__ import annotations

import functools

import numpy as np
import torch
from torch import Tensor

__all__ = ["bicubic_matrix", "bicubic_resize"]

_A = -0.75
# cast before the tensor is made, so that an export holds the matrix in the input's dtype
_NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64, torch.float16: np.float16}


def _cubic_weights(t: np.ndarray) -> np.ndarray:
    """(n,) fractions -> (n, 4) weights of the taps at floor - 1 .. floor + 2."""
    def near(x):
        return ((_A + 2.0) * x - (_A + 3.0)) * x * x + 1.0

    def far(x):
        return ((_A * x - 5.0 * _A) * x + 8.0 * _A) * x - 4.0 * _A

    return np.stack((far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)), axis=-1)


@functools.lru_cache(maxsize=32)
def _matrix64(in_size: int, out_size: int) -> np.ndarray:
    src = (np.arange(out_size, dtype=np.float64) + 0.5) * (in_size / out_size) - 0.5
    first = np.floor(src)
    weights = _cubic_weights(src - first)
    taps = np.clip(first.astype(np.int64)[:, None] + np.arange(-1, 3), 0, in_size - 1)
    m = np.zeros((out_size, in_size), dtype=np.float64)
    np.add.at(m, (np.repeat(np.arange(out_size), 4), taps.reshape(-1)), weights.reshape(-1))
    m.flags.writeable = False
    return m


def bicubic_matrix(in_size: int, out_size: int, dtype: torch.dtype = torch.float32,
                   device: torch.device | str | None = None) -> Tensor:
    """(out_size, in_size) matrix of torch's bicubic interpolation along one axis."""
    if int(in_size) < 1 or int(out_size) < 1:
        raise ValueError(f"bicubic sizes must be >= 1, got in_size={in_size}, out_size={out_size}")
    m = _matrix64(int(in_size), int(out_size))
    as_numpy = _NUMPY_DTYPES.get(dtype)
    if as_numpy is None:
        return torch.tensor(m, device=device).to(dtype)
    return torch.tensor(m.astype(as_numpy), device=device)


def bicubic_resize(x: Tensor, size: tuple[int, int]) -> Tensor:
    """``F.interpolate(x, size, mode="bicubic", align_corners=False)`` for (..., H, W) as
    ``rows @ x @ cols^T``; the height pass runs first, on the smaller input."""
    h, w = x.shape[-2:]
    rows = bicubic_matrix(h, size[0], x.dtype, x.device)
    cols = bicubic_matrix(w, size[1], x.dtype, x.device)
    return torch.matmul(torch.matmul(rows, x), cols.t())
