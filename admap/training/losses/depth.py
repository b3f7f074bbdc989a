"""Depth supervision of the LSS DepthNet (MapTRv2 ``LSSTransform.get_depth_loss``).

The official loss one-hot encodes the GT bin (D + 1 columns, column 0 dropped), masks the
*elements* where the one-hot is 1 (``fg_mask = depth_labels > 0``) and applies
``F.binary_cross_entropy`` to the softmax probabilities there, summed and divided by
``max(1, number of those elements)``, in float32 (autocast off), times 3.0. The selected
elements are exactly one per cell with a valid depth, each with target 1, so the value is
the mean over valid cells of ``-log p(true bin)``, with BCE's clamp of the log at -100
(and its gradient guard). That is what :func:`depth_loss` computes, from bin indices
(:func:`admap.training.aux_targets.depth_targets`) instead of one-hot rows.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["DEPTH_LOSS_WEIGHT", "depth_loss"]

DEPTH_LOSS_WEIGHT = 3.0


def depth_loss(depth_probs: Tensor, target: Tensor, weight: float = DEPTH_LOSS_WEIGHT) -> Tensor:
    """``weight * mean over valid cells of -log p(true bin)`` (official BCE form).

    ``depth_probs`` (B, N, D, fh, fw): the DepthNet softmax (values in [0, 1]);
    ``target`` (B, N, fh, fw) integer bins in [0, D), -1 where there is no valid depth.
    Without any valid cell the loss is 0 and still attached to the graph (zero gradient).
    """
    if not isinstance(depth_probs, Tensor) or depth_probs.dim() != 5 or not torch.is_floating_point(depth_probs):
        raise ValueError(f"depth_loss: depth_probs must be a floating (B, N, D, fh, fw) tensor, got "
                         f"{tuple(getattr(depth_probs, 'shape', ()))}")
    b, n, d, fh, fw = depth_probs.shape
    if not isinstance(target, Tensor) or tuple(target.shape) != (b, n, fh, fw):
        raise ValueError(f"depth_loss: target must be (B, N, fh, fw) = {(b, n, fh, fw)}, got "
                         f"{tuple(getattr(target, 'shape', ()))}")
    if torch.is_floating_point(target) or target.dtype == torch.bool:
        raise ValueError(f"depth_loss: target must hold integer bins, got dtype {target.dtype}")
    target = target.to(device=depth_probs.device, dtype=torch.long)
    if target.numel() and (int(target.min()) < -1 or int(target.max()) >= d):
        raise ValueError(f"depth_loss: target bins must lie in [-1, {d}), got "
                         f"[{int(target.min())}, {int(target.max())}]")
    probs = depth_probs.float().permute(0, 1, 3, 4, 2).reshape(-1, d)
    flat = target.reshape(-1)
    valid = flat >= 0
    p_true = probs[valid].gather(1, flat[valid].unsqueeze(1)).squeeze(1)
    count = int(valid.sum())
    loss = F.binary_cross_entropy(p_true, torch.ones_like(p_true), reduction="sum") / max(1.0, float(count))
    return float(weight) * loss
