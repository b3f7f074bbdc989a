"""One-to-one Hungarian assignment of predictions to GT elements (MapTR's ``MapTRAssigner``).

Cost of (query q, GT g) = ``cls_weight`` * focal class cost + ``pts_weight`` * ordered-points
L1 cost, with the official weights 2 and 5 (box-L1 and IoU costs have weight 0 in the ADMap
configs and are left out). The points cost is the L1 distance between the query's P
normalised points and the GT ordering that fits it best (min over the equivalent orderings
of :mod:`admap.training.targets`), summed over points and coordinates as ``torch.cdist(p=1)`` does;
that best ordering is also the one the regression losses then supervise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from admap.training.targets import MapTargets

INVALID_COST = 1e6


def focal_class_cost(cls_logits: Tensor, gt_labels: Tensor, alpha: float = 0.25, gamma: float = 2.0,
                     eps: float = 1e-12) -> Tensor:
    """mmdet ``FocalLossCost``: (Q, C) logits, (G,) labels -> (Q, G) unweighted cost."""
    p = cls_logits.sigmoid()
    neg = -(1 - p + eps).log() * (1 - alpha) * p.pow(gamma)
    pos = -(p + eps).log() * alpha * (1 - p).pow(gamma)
    return pos[:, gt_labels] - neg[:, gt_labels]


def ordered_points_cost(pts_pred: Tensor, perms: Tensor, perm_valid: Tensor) -> tuple[Tensor, Tensor]:
    """(Q, P, 2) predictions vs (G, K, P, 2) orderings -> (Q, G) min L1 cost and its ordering index."""
    q = pts_pred.shape[0]
    g, k = perms.shape[:2]
    if g == 0:
        return pts_pred.new_zeros((q, 0)), torch.zeros((q, 0), dtype=torch.long, device=pts_pred.device)
    d = torch.cdist(pts_pred.reshape(q, -1), perms.reshape(g * k, -1).to(pts_pred), p=1).view(q, g, k)
    d = d.masked_fill(~perm_valid[None].to(d.device), INVALID_COST)
    return d.min(dim=2)


def resample_pred(pts_pred: Tensor, num_pts: int) -> Tensor:
    """Linear interpolation of (Q, P', 2) predictions to ``num_pts`` points (official, when P' != P)."""
    if pts_pred.shape[1] == num_pts:
        return pts_pred
    return F.interpolate(pts_pred.transpose(1, 2), size=num_pts, mode="linear",
                         align_corners=True).transpose(1, 2)


@dataclass
class MatchResult:
    """Matched pairs: ``pred_idx[i]`` <-> GT ``gt_idx[i]`` read in ordering ``order_idx[i]``."""

    pred_idx: Tensor
    gt_idx: Tensor
    order_idx: Tensor
    cost: Tensor | None = None

    @property
    def num_matched(self) -> int:
        return int(self.pred_idx.numel())


@torch.no_grad()
def match_cost(cls_logits: Tensor, pts_pred: Tensor, targets: MapTargets, cls_weight: float = 2.0,
               pts_weight: float = 5.0, alpha: float = 0.25, gamma: float = 2.0) -> tuple[Tensor, Tensor]:
    """Total (Q, G) cost matrix and the (Q, G) best ordering index."""
    pts_pred = resample_pred(pts_pred.float(), targets.perms.shape[2])
    cls = focal_class_cost(cls_logits.float(), targets.labels.to(cls_logits.device), alpha, gamma)
    pts, order = ordered_points_cost(pts_pred, targets.perms, targets.perm_valid)
    return cls_weight * cls + pts_weight * pts, order


@torch.no_grad()
def hungarian_match(cls_logits: Tensor, pts_pred: Tensor, targets: MapTargets, cls_weight: float = 2.0,
                    pts_weight: float = 5.0, alpha: float = 0.25, gamma: float = 2.0) -> MatchResult:
    """Optimal one-to-one assignment of Q queries to the G GT elements of one frame.

    ``cls_logits`` (Q, C), ``pts_pred`` (Q, P, 2) normalised. min(Q, G) pairs are returned,
    sorted by query index.
    """
    device = pts_pred.device
    if targets.num_gt == 0 or pts_pred.shape[0] == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return MatchResult(empty, empty.clone(), empty.clone())
    cost, order = match_cost(cls_logits, pts_pred, targets, cls_weight, pts_weight, alpha, gamma)
    c = cost.detach().cpu().double().numpy()
    if not np.isfinite(c).all():
        raise ValueError("matching cost has NaN or inf entries (diverged predictions?)")
    rows, cols = linear_sum_assignment(c)
    rows_t = torch.as_tensor(rows, dtype=torch.long, device=device)
    cols_t = torch.as_tensor(cols, dtype=torch.long, device=device)
    return MatchResult(rows_t, cols_t, order[rows_t, cols_t], cost)
