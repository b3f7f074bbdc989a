"""Polylines as the evaluation sees them: resampled by arc length, compared by chamfer distance."""
from __future__ import annotations

import numpy as np

NUM_SAMPLE = 100


def resample_polyline(points, n: int = NUM_SAMPLE) -> np.ndarray:
    """``n`` points evenly spaced by arc length from the first to the last vertex."""
    p = np.asarray(points, dtype=np.float64)
    seg = np.sqrt(((p[1:] - p[:-1]) ** 2).sum(-1))
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 0:
        return np.repeat(p[:1], n, axis=0)
    t = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(t, cum, p[:, k]) for k in range(p.shape[1])], -1)


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric chamfer distance of two point sets (mean of the directed mean distances)."""
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    return float((d.min(-1).mean() + d.min(-2).mean()) / 2)


def chamfer_pairs(preds: np.ndarray, gts: np.ndarray, pairs: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Chamfer distances of (pred index, gt index) ``pairs`` of (·, n, D) point sets."""
    out = np.empty(len(pairs))
    for s in range(0, len(pairs), chunk):
        a, b = preds[pairs[s:s + chunk, 0]], gts[pairs[s:s + chunk, 1]]
        d2 = (a[:, :, None, 0] - b[:, None, :, 0]) ** 2 + (a[:, :, None, 1] - b[:, None, :, 1]) ** 2
        for k in range(2, a.shape[-1]):
            d2 += (a[:, :, None, k] - b[:, None, :, k]) ** 2
        # sqrt is monotone and correctly rounded: sqrt(min d^2) == min sqrt(d^2) bit for bit
        out[s:s + chunk] = (np.sqrt(d2.min(-1)).mean(-1) + np.sqrt(d2.min(-2)).mean(-1)) / 2
    return out
