"""Loss of MapTRv2's auxiliary segmentation heads (BEV and perspective view).

Official ``SimpleLoss`` (``maptr/losses/simple_loss.py``): ``BCEWithLogitsLoss`` with a
one-element ``pos_weight`` and the default mean over every element (batch, cameras,
channels, pixels), times the loss weight. MapTRv2 configs: BEV ``pos_weight`` 4.0, weight
1.0; PV ``pos_weight`` 1.0, weight 2.0. The targets are
:func:`admap.training.aux_targets.bev_seg_mask` (B, S, H, W) and
:func:`admap.training.aux_targets.pv_seg_mask` (B, N, S, fh, fw) stacked over the batch.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "BEV_SEG_POS_WEIGHT",
    "BEV_SEG_WEIGHT",
    "PV_SEG_POS_WEIGHT",
    "PV_SEG_WEIGHT",
    "bev_seg_loss",
    "pv_seg_loss",
    "seg_loss",
]

BEV_SEG_POS_WEIGHT = 4.0
BEV_SEG_WEIGHT = 1.0
PV_SEG_POS_WEIGHT = 1.0
PV_SEG_WEIGHT = 2.0


def seg_loss(logits: Tensor, target: Tensor, pos_weight: float, weight: float) -> Tensor:
    """``weight * mean(BCE-with-logits(logits, target, pos_weight))`` over all elements.

    ``logits`` a floating tensor, ``target`` of the same shape with values in [0, 1]
    (bool / integer masks are converted). Raises ``ValueError`` on a shape mismatch.
    """
    if not isinstance(logits, Tensor) or not torch.is_floating_point(logits):
        raise ValueError(f"seg_loss: logits must be a floating-point tensor, got "
                         f"{getattr(logits, 'dtype', type(logits).__name__)}")
    if not isinstance(target, Tensor):
        raise ValueError(f"seg_loss: target must be a tensor, got {type(target).__name__}")
    if tuple(target.shape) != tuple(logits.shape):
        raise ValueError(f"seg_loss: logits {tuple(logits.shape)} and target {tuple(target.shape)} "
                         f"must have the same shape")
    if logits.numel() == 0:
        raise ValueError(f"seg_loss: empty logits {tuple(logits.shape)}")
    target = target.to(device=logits.device, dtype=logits.dtype)
    pw = torch.tensor([float(pos_weight)], device=logits.device, dtype=logits.dtype)
    return float(weight) * F.binary_cross_entropy_with_logits(logits, target, pos_weight=pw)


def bev_seg_loss(logits: Tensor, target: Tensor) -> Tensor:
    """:func:`seg_loss` with the official BEV settings (pos_weight 4.0, weight 1.0)."""
    return seg_loss(logits, target, BEV_SEG_POS_WEIGHT, BEV_SEG_WEIGHT)


def pv_seg_loss(logits: Tensor, target: Tensor) -> Tensor:
    """:func:`seg_loss` with the official PV settings (pos_weight 1.0, weight 2.0)."""
    return seg_loss(logits, target, PV_SEG_POS_WEIGHT, PV_SEG_WEIGHT)
