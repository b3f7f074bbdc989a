"""Per-calibration memo of the LSS geometry (frustum points and their ``CellPlan``).

The frustum's lidar points, their cells and the sorted pooling plan depend only on the rig's
calibration and image augmentation (and the image / feature sizes), which stay fixed across
a drive. The eager LSS keeps the last few here, keyed by the exact bytes of every calibration
tensor, so a changed calibration (one bit of one matrix) always computes afresh. Entries made
under ``torch.inference_mode`` are kept apart: inference tensors cannot enter autograd later.
"""
from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable

import torch

__all__ = ["GeometryCache", "calibration_key"]


def calibration_key(*values) -> tuple:
    """Exact key of tensors and plain values: dtype, shape, device and bytes of each tensor."""
    key: list[Hashable] = [torch.is_inference_mode_enabled()]
    for v in values:
        if isinstance(v, torch.Tensor):
            t = v.detach()
            key.append((str(t.dtype), tuple(t.shape), str(t.device),
                        t.contiguous().cpu().numpy().tobytes()))
        else:
            key.append(v)
    return tuple(key)


class GeometryCache:
    """Least-recently-used memo of at most ``size`` geometries."""

    def __init__(self, size: int = 4):
        if size < 1:
            raise ValueError(f"GeometryCache size must be >= 1, got {size}")
        self.size = size
        self._entries: OrderedDict[tuple, object] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, key: tuple, make: Callable[[], object]):
        """The entry for ``key``, made by ``make()`` (and kept) when absent."""
        if key in self._entries:
            self._entries.move_to_end(key)
            self.hits += 1
            return self._entries[key]
        self.misses += 1
        value = make()
        self._entries[key] = value
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)
        return value

    def clear(self) -> None:
        self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)
