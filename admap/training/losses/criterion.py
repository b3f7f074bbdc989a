"""The full ADMap training loss over every decoder stack and layer (``MapTRHead.loss``).

For each stack s (one per MPN map), each decoder layer l and each frame, the layer's
predictions are matched to the GT on their own (:func:`admap.training.matching.hungarian_match`),
then

    L(s, l) = w_cls * focal + w_pts * point L1 + w_dir * direction cosine + w_vddl * VDDL

with the weights of the config (official 2, 5, 0.005, 1). Focal is normalised by the number
of matched queries over the batch (at least 1), as are the point losses. The total is
``sum_s stack_weight[s] * sum_l L(s, l)``; the official stack weights are 0.5 for the two
MPN side branches and 1.0 for the compressed map's stack (the one inference decodes).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from admap.training.losses.focal import sigmoid_focal_loss
from admap.training.losses.points import direction_cosine_loss, points_l1_loss
from admap.training.losses.vddl import VDDL_MODES, vddl_loss
from admap.training.matching import MatchResult, hungarian_match
from admap.training.targets import MapTargets, denormalize_points

COMPONENTS = ("cls", "pts", "dir", "vddl")


def official_stack_weights(num_stacks: int) -> list[float]:
    """0.5 for every MPN side stack, 1.0 for the last (compressed-map) stack."""
    return [0.5] * (num_stacks - 1) + [1.0]


@dataclass
class LayerTargets:
    """Targets of one decoder layer for a batch, after matching."""

    labels: Tensor        # (B * Q,) class index, C = background
    pred_pts: Tensor      # (M, P, 2) matched predictions (with gradient)
    gt_pts: Tensor        # (M, P, 2) their GT orderings, normalised
    closed: Tensor        # (M,) bool
    num_pos: int
    matches: list[MatchResult]


class MapCriterion(nn.Module):
    """ADMap loss; ``forward(outputs, targets)`` -> dict with ``loss`` and logged parts.

    Args:
        pc_range: the config's range (points are normalised over x, y).
        num_classes: C.
        weights: (cls, pts, dir, vddl) loss weights.
        vddl_mode: "paper" (with gradient), "official" (research-code value, no gradient) or
            "off".
        stack_weights: per decoder stack; default :func:`official_stack_weights`.
        match_weights: (class, points) cost weights of the assigner (official 2, 5).
    """

    def __init__(self, pc_range: Sequence[float], num_classes: int = 3,
                 weights: Sequence[float] = (2.0, 5.0, 0.005, 1.0), vddl_mode: str = "paper",
                 stack_weights: Sequence[float] | None = None,
                 match_weights: Sequence[float] = (2.0, 5.0), alpha: float = 0.25, gamma: float = 2.0):
        super().__init__()
        if vddl_mode not in VDDL_MODES:
            raise ValueError(f"vddl_mode must be one of {VDDL_MODES}, got {vddl_mode!r}")
        self.pc_range = [float(v) for v in pc_range]
        self.num_classes = num_classes
        self.weights = dict(zip(COMPONENTS, (float(w) for w in weights)))
        self.vddl_mode = vddl_mode
        self.stack_weights = None if stack_weights is None else [float(w) for w in stack_weights]
        self.match_weights = tuple(float(w) for w in match_weights)
        self.alpha, self.gamma = alpha, gamma

    @classmethod
    def from_config(cls, cfg, vddl_mode: str = "paper", **kwargs) -> MapCriterion:
        return cls(cfg.pc_range, cfg.num_classes,
                   (cfg.loss_cls_weight, cfg.loss_pts_weight, cfg.loss_dir_weight, cfg.loss_vddl_weight),
                   vddl_mode=vddl_mode, **kwargs)

    @property
    def metric_scale(self) -> tuple[float, float]:
        r = self.pc_range
        return (r[3] - r[0], r[4] - r[1])

    def layer_targets(self, cls_logits: Tensor, pts_pred: Tensor, targets: Sequence[MapTargets]) -> LayerTargets:
        """Match one layer's (B, Q, C) logits and (B, Q, P, 2) points to the batch's GT."""
        b, q = cls_logits.shape[:2]
        labels = torch.full((b, q), self.num_classes, dtype=torch.long, device=cls_logits.device)
        preds, gts, closed, matches = [], [], [], []
        for i, t in enumerate(targets):
            m = hungarian_match(cls_logits[i], pts_pred[i], t, *self.match_weights, self.alpha, self.gamma)
            matches.append(m)
            if m.num_matched:
                labels[i, m.pred_idx] = t.labels.to(labels.device)[m.gt_idx]
                preds.append(pts_pred[i, m.pred_idx])
                gts.append(t.perms.to(pts_pred)[m.gt_idx, m.order_idx])
                closed.append(t.closed.to(pts_pred.device)[m.gt_idx])
        p = pts_pred.shape[-2]
        if preds:
            pred_pts, gt_pts, closed_t = torch.cat(preds), torch.cat(gts), torch.cat(closed)
        else:
            pred_pts = pts_pred.reshape(-1, p, 2)[:0]
            gt_pts = pred_pts.detach().clone()
            closed_t = torch.zeros(0, dtype=torch.bool, device=pts_pred.device)
        return LayerTargets(labels.flatten(), pred_pts, gt_pts, closed_t,
                            sum(m.num_matched for m in matches), matches)

    def layer_loss(self, cls_logits: Tensor, pts_pred: Tensor, targets: Sequence[MapTargets]) -> dict[str, Tensor]:
        """Unweighted components of one decoder layer (dict over :data:`COMPONENTS`)."""
        lt = self.layer_targets(cls_logits, pts_pred, targets)
        avg = max(lt.num_pos, 1)
        out = {"cls": sigmoid_focal_loss(cls_logits.flatten(0, 1), lt.labels, self.alpha, self.gamma, avg),
               "pts": points_l1_loss(lt.pred_pts, lt.gt_pts, avg)}
        pred_m = denormalize_points(lt.pred_pts, self.pc_range)
        gt_m = denormalize_points(lt.gt_pts, self.pc_range)
        out["dir"] = direction_cosine_loss(pred_m, gt_m, avg)
        if self.vddl_mode == "official":
            out["vddl"] = vddl_loss(lt.pred_pts, lt.gt_pts, "official", avg_factor=avg)
        else:
            out["vddl"] = vddl_loss(pred_m, gt_m, self.vddl_mode, closed=lt.closed, avg_factor=avg)
        out = {k: torch.nan_to_num(v) for k, v in out.items()}
        out["num_pos"] = torch.tensor(float(lt.num_pos))
        return out

    def forward(self, outputs: dict, targets: Sequence[MapTargets]) -> dict[str, Tensor]:
        """``outputs``: ``all_cls_scores`` (S, L, B, Q, C) and ``all_pts_preds`` (S, L, B, Q, P, 2).

        Returns ``loss`` (weighted total, with gradient), ``loss_<part>`` (weighted parts summed
        over stacks and layers), ``final_<part>`` (unweighted parts of the last layer of the
        last stack), ``num_pos`` (matches of that layer).
        """
        cls_all, pts_all = outputs["all_cls_scores"], outputs["all_pts_preds"]
        s_count, l_count = cls_all.shape[:2]
        if cls_all.shape[2] != len(targets):
            raise ValueError(f"{cls_all.shape[2]} frames predicted, {len(targets)} targets given")
        sw = self.stack_weights or official_stack_weights(s_count)
        if len(sw) != s_count:
            raise ValueError(f"{len(sw)} stack weights for {s_count} decoder stacks")
        parts = {k: cls_all.new_zeros(()) for k in COMPONENTS}
        last = None
        for s in range(s_count):
            for layer in range(l_count):
                comp = self.layer_loss(cls_all[s, layer], pts_all[s, layer], targets)
                for k in COMPONENTS:
                    parts[k] = parts[k] + sw[s] * self.weights[k] * comp[k]
                last = comp
        out = {"loss": sum(parts.values())}
        out.update({f"loss_{k}": v for k, v in parts.items()})
        out.update({f"final_{k}": last[k].detach() for k in COMPONENTS})
        out["num_pos"] = last["num_pos"]
        return out
