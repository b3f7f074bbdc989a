"""The full ADMap training loss over every decoder stack and layer (``MapTRHead.loss``).

For each stack s (one per MPN map), each decoder layer l and each frame, the layer's
predictions are matched to the GT on their own (:func:`admap.training.matching.hungarian_match`),
then

    L(s, l) = w_cls * focal + w_pts * point L1 + w_dir * direction cosine + w_vddl * VDDL

with the weights of the config (official 2, 5, 0.005, 1). Focal is normalised by the number
of matched queries over the batch (at least 1), as are the point losses. The total is
``sum_s stack_weight[s] * sum_l L(s, l)``; the official stack weights are 0.5 for the two
MPN side branches and 1.0 for the compressed map's stack (the one inference decodes).

MapTRv2's auxiliary losses (``/work/shared/spec/MAPTRV2.md``), each on when the config asks
for it (:meth:`MapCriterion.from_config`) and fed by ``aux_targets`` (batched, see
:meth:`MapCriterion.forward`; built by :mod:`admap.training.aux_targets`):

* ``loss_seg``: BEV segmentation, :func:`~admap.training.losses.segmentation.seg_loss`
  (BCE, pos_weight ``seg_pos_weight``, times ``loss_seg_weight``) on every decoder input map
  (``outputs["seg"]``, one per stack), summed over the stacks *without* the stack weights
  (ADMap with MPN: once per branch; MapTRv2: one map);
* ``loss_pv_seg``: PV segmentation on ``outputs["pv_seg"]`` (``pv_seg_pos_weight``,
  ``loss_pv_seg_weight``);
* ``loss_depth``: :func:`~admap.training.losses.depth.depth_loss` on the DepthNet softmax
  ``outputs["depth"]`` (times ``loss_depth_weight``);
* one-to-many: the GT repeated ``k_one2many`` times
  (:func:`~admap.training.aux_targets.repeat_targets`), the same set loss (stacks, layers,
  stack weights) on ``outputs["one2many_outs"]``, times ``lambda_one2many``, logged as
  ``loss_<part>_one2many``. (The ADMap research code runs it only with the depth loss on;
  here it runs whenever the config has one-to-many queries.)
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from admap.training.aux_targets import repeat_targets
from admap.training.losses.depth import depth_loss
from admap.training.losses.focal import sigmoid_focal_loss
from admap.training.losses.points import direction_cosine_loss, points_l1_loss
from admap.training.losses.segmentation import seg_loss
from admap.training.losses.vddl import VDDL_MODES, vddl_loss
from admap.training.matching import MatchResult, hungarian_match
from admap.training.targets import MapTargets, denormalize_points

COMPONENTS = ("cls", "pts", "dir", "vddl")
AUX_COMPONENTS = ("seg", "pv_seg", "depth")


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
        bev_seg: ``(pos_weight, weight)`` of the BEV segmentation loss, or None (off).
        pv_seg: ``(pos_weight, weight)`` of the PV segmentation loss, or None (off).
        depth_weight: weight of the depth loss, or None (off).
        k_one2many: GT repetitions of the one-to-many loss (0: off).
        lambda_one2many: weight of the one-to-many set loss.
    """

    def __init__(self, pc_range: Sequence[float], num_classes: int = 3,
                 weights: Sequence[float] = (2.0, 5.0, 0.005, 1.0), vddl_mode: str = "paper",
                 stack_weights: Sequence[float] | None = None,
                 match_weights: Sequence[float] = (2.0, 5.0), alpha: float = 0.25, gamma: float = 2.0,
                 bev_seg: Sequence[float] | None = None, pv_seg: Sequence[float] | None = None,
                 depth_weight: float | None = None, k_one2many: int = 0, lambda_one2many: float = 1.0):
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
        self.bev_seg = None if bev_seg is None else tuple(float(v) for v in bev_seg)
        self.pv_seg = None if pv_seg is None else tuple(float(v) for v in pv_seg)
        self.depth_weight = None if depth_weight is None else float(depth_weight)
        if isinstance(k_one2many, bool) or int(k_one2many) != k_one2many or k_one2many < 0:
            raise ValueError(f"k_one2many must be a non-negative integer, got {k_one2many!r}")
        self.k_one2many = int(k_one2many)
        self.lambda_one2many = float(lambda_one2many)

    @classmethod
    def from_config(cls, cfg, vddl_mode: str = "paper", **kwargs) -> MapCriterion:
        """Weights and switches of ``cfg``: the set loss, and the auxiliary losses the config
        turns on (``aux_bev_seg``, ``aux_pv_seg``, ``use_depth_loss``, one-to-many queries)."""
        aux = dict(bev_seg=(cfg.seg_pos_weight, cfg.loss_seg_weight) if cfg.aux_bev_seg else None,
                   pv_seg=(cfg.pv_seg_pos_weight, cfg.loss_pv_seg_weight) if cfg.aux_pv_seg else None,
                   depth_weight=cfg.loss_depth_weight if cfg.use_depth_loss else None,
                   k_one2many=cfg.k_one2many if cfg.num_vec_one2many else 0,
                   lambda_one2many=cfg.lambda_one2many)
        aux.update(kwargs)
        return cls(cfg.pc_range, cfg.num_classes,
                   (cfg.loss_cls_weight, cfg.loss_pts_weight, cfg.loss_dir_weight, cfg.loss_vddl_weight),
                   vddl_mode=vddl_mode, **aux)

    @property
    def aux_targets_needed(self) -> tuple[str, ...]:
        """The ``aux_targets`` keys :meth:`forward` needs: ``bev_seg``, ``pv_seg``, ``depth``."""
        return tuple(k for k, on in (("bev_seg", self.bev_seg is not None), ("pv_seg", self.pv_seg is not None),
                                     ("depth", self.depth_weight is not None)) if on)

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

    def set_loss(self, cls_all: Tensor, pts_all: Tensor, targets: Sequence[MapTargets]):
        """Weighted set-loss parts over every stack and layer, and the last layer's components."""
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
        return parts, last

    def aux_losses(self, outputs: dict, aux_targets: dict | None) -> dict[str, Tensor]:
        """``seg`` / ``pv_seg`` / ``depth`` (weighted) of the losses that are on."""
        needed = self.aux_targets_needed
        missing = [k for k in needed if not aux_targets or aux_targets.get(k) is None]
        if missing:
            raise ValueError(f"the criterion needs aux_targets {list(missing)} (the config turns those losses on)")
        out: dict[str, Tensor] = {}
        if self.bev_seg is not None:
            if "seg" not in outputs:
                raise ValueError("BEV segmentation loss on, but the outputs have no 'seg' (model without seg_head)")
            seg = outputs["seg"]                               # (S, B, C, H, W): one map per stack
            target = aux_targets["bev_seg"].to(seg.device)
            out["seg"] = sum(seg_loss(seg[s], target, *self.bev_seg) for s in range(seg.shape[0]))
        if self.pv_seg is not None:
            if "pv_seg" not in outputs:
                raise ValueError("PV segmentation loss on, but the outputs have no 'pv_seg'")
            out["pv_seg"] = seg_loss(outputs["pv_seg"], aux_targets["pv_seg"].to(outputs["pv_seg"].device),
                                     *self.pv_seg)
        if self.depth_weight is not None:
            if outputs.get("depth") is None:
                raise ValueError("depth loss on, but the outputs have no 'depth' (DepthNet softmax)")
            out["depth"] = depth_loss(outputs["depth"], aux_targets["depth"], self.depth_weight)
        return out

    def forward(self, outputs: dict, targets: Sequence[MapTargets],
                aux_targets: dict[str, Tensor] | None = None) -> dict[str, Tensor]:
        """``outputs``: ``all_cls_scores`` (S, L, B, Q, C) and ``all_pts_preds`` (S, L, B, Q, P, 2);
        with the auxiliary losses on also ``one2many_outs``, ``seg`` (S, B, C, H, W), ``pv_seg``
        (B, N, C, fh, fw), ``depth`` (B, N, D, fh, fw) (:meth:`ADMap.forward_full`).
        ``aux_targets``: ``bev_seg`` (B, C, H, W), ``pv_seg`` (B, N, C, fh, fw) masks and
        ``depth`` (B, N, fh, fw) bins (-1: no depth), the ones :attr:`aux_targets_needed`.

        Returns ``loss`` (weighted total, with gradient), ``loss_<part>`` (weighted parts summed
        over stacks and layers), ``final_<part>`` (unweighted parts of the last layer of the
        last stack), ``num_pos`` (matches of that layer); with the auxiliary losses
        ``loss_seg`` / ``loss_pv_seg`` / ``loss_depth`` and ``loss_<part>_one2many`` (times
        ``lambda_one2many``).
        """
        parts, last = self.set_loss(outputs["all_cls_scores"], outputs["all_pts_preds"], targets)
        total = sum(parts.values())
        out = {f"loss_{k}": v for k, v in parts.items()}
        if self.k_one2many:
            many = outputs.get("one2many_outs")
            if many is None:
                raise ValueError("one-to-many loss on (k_one2many > 0), but the outputs have no 'one2many_outs'")
            many_parts, _ = self.set_loss(many["all_cls_scores"], many["all_pts_preds"],
                                          repeat_targets(list(targets), self.k_one2many))
            for k, v in many_parts.items():
                out[f"loss_{k}_one2many"] = self.lambda_one2many * v
                total = total + out[f"loss_{k}_one2many"]
        for k, v in self.aux_losses(outputs, aux_targets).items():
            out[f"loss_{k}"] = v
            total = total + v
        out = {"loss": total, **out}
        out.update({f"final_{k}": last[k].detach() for k in COMPONENTS})
        out["num_pos"] = last["num_pos"]
        return out
