"""Ground truth -> training targets: resampled, normalised, with their equivalent orderings.

A map element is a point *set* with an order ambiguity: an open polyline reads the same in
both directions, a closed polygon the same from any start vertex in either direction. MapTR's
"permutation-equivalent" modelling therefore matches a prediction against every ordering
and supervises it with the closest one. Here each GT element is

1. resampled to ``num_pts`` points evenly spaced by arc length (first and last vertex kept;
   a closed ring keeps ``first == last``),
2. normalised to [0, 1] over ``pc_range`` (x, y) like the head's predictions and clamped
   to the range,
3. expanded to its orderings: an open polyline gives 2 (forward, reversed); a closed one
   gives ``2 * (num_pts - 1)``: ordering k < P - 1 starts at distinct resampled point k and
   runs forward, ordering P - 1 + k starts at the same point and runs backward. Rows beyond an
   element's count are padding (``perm_valid`` False).

Differences from the research code (ADMap ``gt_shift_pts_pattern='v2'``): v2 starts a
polygon at each of its *original* vertices, in the original direction only, resamples each
rotation, and keeps a random subset of at most ``num_pts - 1``; polygons here use the
resampled points in both directions (MapTR's definition, deterministic), which is the set
the brief asks for.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from admap.eval.polylines import resample_polyline

CLOSED_TOL = 1e-6


def is_closed(points, tol: float = CLOSED_TOL) -> bool:
    """Whether a polyline ends where it starts (a polygon ring), with more than 3 vertices."""
    p = np.asarray(points, dtype=np.float64)
    return len(p) > 3 and bool(np.abs(p[0] - p[-1]).max() <= tol)


def orderings(sampled: np.ndarray, closed: bool) -> np.ndarray:
    """The equivalent orderings (K, P, 2) of one resampled element (see module docstring)."""
    p = np.asarray(sampled, dtype=np.float64)
    if not closed:
        return np.stack([p, p[::-1]])
    ring = p[:-1]
    n = len(ring)
    steps = np.arange(n)
    index = [(start + steps) % n for start in range(n)] + [(start - steps) % n for start in range(n)]
    return np.stack([np.concatenate([ring[i], ring[i[:1]]]) for i in index])


def normalize_points(points, pc_range: Sequence[float]):
    """Metres -> [0, 1] over pc_range (x0, y0, _, x1, y1, _); numpy or torch."""
    x0, y0, _, x1, y1, _ = pc_range
    lo = points.new_tensor([x0, y0]) if isinstance(points, Tensor) else np.array([x0, y0])
    size = points.new_tensor([x1 - x0, y1 - y0]) if isinstance(points, Tensor) else np.array([x1 - x0, y1 - y0])
    return (points - lo) / size


def denormalize_points(points, pc_range: Sequence[float]):
    """[0, 1] over pc_range -> metres; numpy or torch (differentiable)."""
    x0, y0, _, x1, y1, _ = pc_range
    lo = points.new_tensor([x0, y0]) if isinstance(points, Tensor) else np.array([x0, y0])
    size = points.new_tensor([x1 - x0, y1 - y0]) if isinstance(points, Tensor) else np.array([x1 - x0, y1 - y0])
    return points * size + lo


@dataclass
class MapTargets:
    """The GT of one frame as tensors; G elements, K orderings, P points.

    ``labels`` (G,) int64 class indices; ``points`` (G, P, 2) normalised, in the element's
    own order; ``perms`` (G, K, P, 2) normalised orderings (row 0 = ``points``);
    ``perm_valid`` (G, K) bool; ``closed`` (G,) bool.
    """

    labels: Tensor
    points: Tensor
    perms: Tensor
    perm_valid: Tensor
    closed: Tensor

    @property
    def num_gt(self) -> int:
        return int(self.labels.shape[0])

    def to(self, device) -> MapTargets:
        return MapTargets(*(t.to(device) for t in (self.labels, self.points, self.perms,
                                                   self.perm_valid, self.closed)))


def build_targets(elements, class_names: Sequence[str], pc_range: Sequence[float],
                  num_pts: int = 20) -> MapTargets:
    """``MapElement`` list (metres, lidar frame) -> :class:`MapTargets`.

    Elements of classes outside ``class_names`` are ignored.
    """
    index = {c: i for i, c in enumerate(class_names)}
    kept = [e for e in elements if e.cls in index]
    max_k = 2 * (num_pts - 1) if any(is_closed(e.points) for e in kept) else 2
    n = len(kept)
    perms = np.zeros((n, max_k, num_pts, 2))
    valid = np.zeros((n, max_k), dtype=bool)
    closed = np.zeros(n, dtype=bool)
    for g, e in enumerate(kept):
        closed[g] = is_closed(e.points)
        sampled = resample_polyline(e.points, num_pts)
        if closed[g]:
            sampled[-1] = sampled[0]
        o = np.clip(normalize_points(orderings(sampled, closed[g]), pc_range), 0.0, 1.0)
        perms[g, :len(o)] = o
        valid[g, :len(o)] = True
    labels = torch.tensor([index[e.cls] for e in kept], dtype=torch.long)
    perms_t = torch.from_numpy(perms).float()
    return MapTargets(labels=labels, points=perms_t[:, 0].clone(), perms=perms_t,
                      perm_valid=torch.from_numpy(valid), closed=torch.from_numpy(closed))
