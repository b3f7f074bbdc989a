"""Point regression losses of MapTR: ordered point L1 and segment-direction cosine loss."""
from __future__ import annotations

from torch import Tensor


def points_l1_loss(pred: Tensor, target: Tensor, avg_factor: float = 1.0) -> Tensor:
    """``PtsL1Loss``: |pred - target| summed over matched instances, points and coordinates,
    divided by ``avg_factor`` (the number of matched instances). (M, P, 2) normalised."""
    if pred.numel() == 0:
        return pred.sum() * 0
    return (pred - target).abs().sum() / max(float(avg_factor), 1e-12)


def segment_vectors(points: Tensor, interval: int = 1) -> Tensor:
    """(..., P, 2) -> (..., P - interval, 2) vectors ``p[i + interval] - p[i]``."""
    return points[..., interval:, :] - points[..., :-interval, :]


def cosine(a: Tensor, b: Tensor, eps: float = 1e-12) -> Tensor:
    """Cosine of the angle between vectors along the last axis (PyTorch's CosineEmbedding form)."""
    dot = (a * b).sum(-1)
    return dot / ((a.pow(2).sum(-1) + eps) * (b.pow(2).sum(-1) + eps)).sqrt()


def direction_cosine_loss(pred: Tensor, target: Tensor, avg_factor: float = 1.0, interval: int = 1) -> Tensor:
    """``PtsDirCosLoss``: ``1 - cos`` between predicted and GT segment vectors, summed over
    segments and matched instances, divided by ``avg_factor``.

    Officially computed in metres (predictions denormalised, GT in metres): pass (M, P, 2)
    points in metres.
    """
    if pred.numel() == 0:
        return pred.sum() * 0
    c = cosine(segment_vectors(pred, interval), segment_vectors(target, interval))
    return (1 - c).sum() / max(float(avg_factor), 1e-12)
