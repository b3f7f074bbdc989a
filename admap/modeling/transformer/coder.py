"""NMS-free map decoding (MapTR's ``MapTRNMSFreeCoder``) with static output shapes.

Per sample: sigmoid of the (Q, C) logits, top-``max_num`` over the flattened Q * C scores,
label = index % C, query = index // C, points denormalised to metres over ``pc_range``
((x, y), or (x, y, z) for 3-D points: z over ``pc_range[2]..pc_range[5]``, as the official
``denormalize_3d_pts``), boxes = min/max of the points' (x, y) (xyxy, metres). The
official code then drops rows whose box leaves ``post_center_range``; here every row is kept
and ``valid`` says which ones the official code would return (``to_list`` applies it).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


def pts_to_cxcywh(pts: Tensor) -> Tensor:
    """(..., P, D) points -> (..., 4) cxcywh of the min/max box of their (x, y) (the head's
    ``transform_box``; a z coordinate does not enter the box)."""
    xy = pts[..., :2]
    lo = xy.amin(dim=-2)
    hi = xy.amax(dim=-2)
    return torch.cat([(lo + hi) / 2, hi - lo], dim=-1)


def cxcywh_to_xyxy(box: Tensor) -> Tensor:
    center, size = box[..., :2], box[..., 2:]
    return torch.cat([center - 0.5 * size, center + 0.5 * size], dim=-1)


class MapTRNMSFreeCoder(nn.Module):
    """Top-k decoder; no parameters, so it adds nothing to a state_dict."""

    def __init__(self, pc_range: Sequence[float], post_center_range: Sequence[float] | None = None,
                 max_num: int = 50, num_classes: int = 3):
        super().__init__()
        self.pc_range = [float(v) for v in pc_range]
        self.post_center_range = (None if post_center_range is None
                                  else [float(v) for v in post_center_range])
        self.max_num = max_num
        self.num_classes = num_classes

    def denormalize_pts(self, pts: Tensor) -> Tensor:
        """Normalised (..., 2) or (..., 3) points -> metres (z over pc_range[2]..pc_range[5])."""
        x0, y0, z0, x1, y1, z1 = self.pc_range
        coords = [pts[..., 0] * (x1 - x0) + x0, pts[..., 1] * (y1 - y0) + y0]
        if pts.shape[-1] == 3:
            coords.append(pts[..., 2] * (z1 - z0) + z0)
        return torch.stack(coords, dim=-1)

    def denormalize_bbox(self, cxcywh: Tensor) -> Tensor:
        """Normalised cxcywh -> xyxy metres (the official ``denormalize_2d_bbox``)."""
        return self.denormalize_pts(cxcywh_to_xyxy(cxcywh).unflatten(-1, (2, 2))).flatten(-2)

    def decode(self, cls_logits: Tensor, pts_norm: Tensor) -> dict[str, Tensor]:
        """cls_logits (B, Q, C), pts_norm (B, Q, P, D) in [0, 1] -> dict of (B, K, ...) tensors.

        Keys: ``scores`` (B, K), ``labels`` (B, K) int64, ``pts`` (B, K, P, D) metres,
        ``bboxes`` (B, K, 4) xyxy metres, ``valid`` (B, K) bool; K = ``max_num``.
        """
        scores, index = cls_logits.sigmoid().flatten(1).topk(self.max_num, dim=1)
        labels = index % self.num_classes
        query = torch.div(index, self.num_classes, rounding_mode="floor")
        gather = query[:, :, None, None].expand(-1, -1, pts_norm.shape[2], pts_norm.shape[3])
        pts = torch.gather(pts_norm, 1, gather)
        bboxes = self.denormalize_bbox(pts_to_cxcywh(pts))
        if self.post_center_range is None:
            valid = torch.ones_like(scores, dtype=torch.bool)
        else:
            lo = bboxes.new_tensor(self.post_center_range[:4])
            hi = bboxes.new_tensor(self.post_center_range[4:])
            valid = ((bboxes >= lo) & (bboxes <= hi)).all(dim=-1)
        return dict(scores=scores, labels=labels, pts=self.denormalize_pts(pts), bboxes=bboxes,
                    valid=valid)

    forward = decode

    @staticmethod
    def to_list(decoded: dict[str, Tensor]) -> list[dict[str, Tensor]]:
        """Per-sample official results: the rows where ``valid`` is true, in top-k order."""
        out = []
        for i in range(decoded["valid"].shape[0]):
            keep = decoded["valid"][i]
            out.append({k: v[i][keep] for k, v in decoded.items() if k != "valid"})
        return out
