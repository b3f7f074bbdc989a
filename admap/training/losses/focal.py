"""Sigmoid focal loss for the per-query class logits (mmdet ``FocalLoss(use_sigmoid=True)``)."""
from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor


def sigmoid_focal_loss(logits: Tensor, labels: Tensor, alpha: float = 0.25, gamma: float = 2.0,
                       avg_factor: float = 1.0) -> Tensor:
    """Focal loss summed over queries and classes, divided by ``avg_factor``.

    ``logits`` (N, C); ``labels`` (N,) int with ``C`` meaning background (all-zero target).
    Per element: ``BCE(x, t) * (alpha t + (1 - alpha)(1 - t)) * |t - sigmoid(x)|^gamma``.
    """
    num_classes = logits.shape[-1]
    target = F.one_hot(labels.clamp(max=num_classes), num_classes + 1)[..., :num_classes].to(logits)
    p = logits.sigmoid()
    modulator = (target - p).abs().pow(gamma)
    balance = alpha * target + (1 - alpha) * (1 - target)
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return (bce * balance * modulator).sum() / max(float(avg_factor), 1e-12)
