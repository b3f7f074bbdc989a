"""Vector Direction Difference Loss (VDDL, ADMap eqs. 1-4) and the research code's variant.

Paper form (``mode="paper"``), per matched instance of P points with segments
``s_k = p[k+1] - p[k]`` (k = 0 .. P-2) of the prediction and ``g_k`` of the GT:

* segment difference ``d_k = (1 - cos(s_k, g_k)) / 2`` in [0, 1];
* point term: the mean of ``d`` over the point's neighbouring segments (one at an end point);
* point weight ``w_i = exp((1 - cos(g_{i-1}, g_i)) / 2)`` from the GT turning angle at point
  i (1 on a straight stretch, up to e at a U-turn); end points of open elements get 1;
* loss = sum over points of ``w_i`` * point term, summed over instances, divided by
  ``avg_factor`` (the number of matched instances, as for the other point losses).

Closed GT elements (polygons, first point == last) have no end points: their P - 1 distinct
vertices each take the cyclic neighbours and the cyclic turning angle, so the loss does not
depend on which vertex the ring starts at. The prediction carries gradient; directions are
compared in the coordinates given, so pass metres (or a ``scale``) to make angles geometric
rather than distorted by the 30 m x 60 m normalisation.

``mode="official"`` reproduces ``DiffPtsL1Loss`` of the ADMap research code: it works on a
*detached* copy of the prediction, so it only reports a value and sends no gradient (the
quirk the paper's formula does not have); only interior points 1..P-2 contribute, each with
the segment that ends at it (``p[i-1] - p[i]``) and the GT turning weight; it runs on the
normalised coordinates the head predicts, with 1e-9 added to every vector, and the research
code's (N, P, 1) x (N, P, 2) weight broadcast counts every point twice, which is kept.
"""
from __future__ import annotations

import torch
from torch import Tensor

from admap.training.losses.points import cosine, segment_vectors

VDDL_MODES = ("paper", "official", "off")


def turning_weights(gt_segments: Tensor) -> Tensor:
    """``exp((1 - cos(g_{k}, g_{k+1})) / 2)`` for consecutive GT segments: (..., K) -> (..., K - 1)."""
    return torch.exp((1 - cosine(gt_segments[..., :-1, :], gt_segments[..., 1:, :])) / 2)


def vddl_point_terms(pred: Tensor, target: Tensor, closed: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Weighted paper-VDDL terms per point and a mask of the points that count.

    Returns ``terms`` (M, P) and ``mask`` (M, P) bool: open instances use all P points, closed
    ones the first P - 1 (the last repeats the first).
    """
    m, p = pred.shape[:2]
    if closed is None:
        closed = (target[:, 0] - target[:, -1]).abs().amax(-1) <= 1e-6
    closed = closed.to(device=pred.device, dtype=torch.bool)
    s_p, s_g = segment_vectors(pred), segment_vectors(target)
    seg = (1 - cosine(s_p, s_g)) / 2
    open_terms = torch.cat([seg[:, :1], (seg[:, :-1] + seg[:, 1:]) / 2 * turning_weights(s_g), seg[:, -1:]], 1)
    prev_g = torch.roll(s_g, 1, dims=1)
    ring_w = torch.exp((1 - cosine(prev_g, s_g)) / 2)
    ring_terms = (torch.roll(seg, 1, dims=1) + seg) / 2 * ring_w
    ring_terms = torch.cat([ring_terms, ring_terms.new_zeros((m, 1))], 1)
    terms = torch.where(closed[:, None], ring_terms, open_terms)
    mask = torch.ones((m, p), dtype=torch.bool, device=pred.device)
    mask[:, -1] = ~closed
    return terms * mask, mask


def vddl_official(pred: Tensor, target: Tensor, avg_factor: float = 1.0) -> Tensor:
    """The research code's ``DiffPtsL1Loss`` value (no gradient; see module docstring)."""
    if pred.numel() == 0:
        return pred.detach().sum() * 0
    pred = pred.detach()

    def plain_cos(a, b):
        return (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1))

    v_p = (pred[:, :-1] - pred[:, 1:]) + 1e-9
    v_g = (target[:, :-1] - target[:, 1:]) + 1e-9
    w = torch.exp((1.0 - plain_cos(v_g[:, 1:], v_g[:, :-1])) / 2)
    seg = (1.0 - plain_cos(v_p, v_g)) / 2
    per_point = seg[:, :-1] * w
    return torch.nan_to_num(2.0 * per_point.sum() / max(float(avg_factor), 1e-12))


def vddl_loss(pred: Tensor, target: Tensor, mode: str = "paper", closed: Tensor | None = None,
              scale: tuple[float, float] | None = None, avg_factor: float = 1.0) -> Tensor:
    """VDDL of matched (M, P, 2) predictions against their GT orderings.

    ``mode``: "paper" (with gradient, see module docstring), "official" (research-code value,
    detached, normalised coordinates: ``scale`` is ignored) or "off" (zero). ``scale``
    multiplies x and y before directions are taken (e.g. (30, 60) to compare normalised
    points in metres). ``closed`` (M,) marks polygons; detected from the GT when None.
    """
    if mode not in VDDL_MODES:
        raise ValueError(f"vddl mode must be one of {VDDL_MODES}, got {mode!r}")
    if mode == "off" or pred.numel() == 0:
        return pred.sum() * 0
    if mode == "official":
        return vddl_official(pred, target, avg_factor)
    if scale is not None:
        s = pred.new_tensor(scale)
        pred, target = pred * s, target * s
    terms, _ = vddl_point_terms(pred, target, closed)
    return terms.sum() / max(float(avg_factor), 1e-12)
