"""Stripping a trained model down to what inference of the final branch needs.

The official inference runs all three decoder stacks and classifies every layer, then
decodes only the last layer of the stack fed by the compressed MPN map. Stripping removes
the other stacks and the other layers' classification branches (the regression branches
stay: they move the reference points). Modules the official code builds but never uses
(head SECOND backbone, compress layer, CAN-bus MLP, level/camera embeddings, GridMask,
auxiliary heads, depth-loss path) are never built here; they appear in the summary with
the parameter count the checkpoint carried for them.
"""
from __future__ import annotations

import copy
from collections import OrderedDict

import torch
from torch import nn

from admap.deploy.specs import input_specs, output_specs
from admap.modeling.checkpoint import DEAD_PREFIXES, LoadReport
from admap.modeling.model import ADMap

NOT_BUILT = {
    "grid_mask": "GridMask image augmentation (training only; has no parameters)",
    "depth_loss": "depth supervision path (use_depth_loss=False in every published config)",
    "aux_seg_heads": "auxiliary BEV/PV segmentation heads (aux_seg.use_aux_seg=False)",
}


def _params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def set_exportable(model: nn.Module, exportable: bool) -> nn.Module:
    """Switch every layer of ``model`` that has an eager and an export formulation (those
    with an ``exportable`` attribute: LSS pooling, voxelizer, sparse encoder and convs) to
    the export one (True) or the eager one (False), in place; returns ``model``.

    Layers take their formulation when they are built (``exportable=`` of their
    constructors and of ``build_model``) and read only that attribute when they run. This
    is the single place a built model switches: for converting a model built or loaded in
    one formulation to run in the other (a deploy copy for tracing and export, an eager
    backend over a stripped model). Both formulations give the same outputs.
    """
    for module in model.modules():
        if isinstance(getattr(module, "exportable", None), bool):
            module.exportable = bool(exportable)
    return model


def strip_for_deploy(model: ADMap, report: LoadReport | None = None,
                     exportable: bool = True) -> tuple[ADMap, list[dict]]:
    """A copy of ``model`` (eval mode) holding only the final branch, and what was removed.

    Removed sub-modules are replaced by parameter-free ``nn.Identity`` placeholders so that
    the remaining keys keep their official names. The copy is switched to the export
    formulation (``exportable``, see :func:`set_exportable`), what tracing and export need;
    ``model`` itself is left as it is.
    """
    stripped = set_exportable(copy.deepcopy(model).eval(), exportable)
    head = stripped.pts_bbox_head
    removed: list[dict] = []
    final = head.final_stack
    if head.neck is not None:
        stacks = head.transformer.decoder
        for i in range(len(stacks)):
            if i != final:
                removed.append({"group": f"pts_bbox_head.transformer.decoder.{i}",
                                "reason": ("decoder stack of an MPN side branch (training only)"
                                           if i < head.num_stacks else "decoder stack never run"),
                                "params": _params(stacks[i])})
                stacks[i] = nn.Identity()
    for j in range(len(head.cls_branches) - 1):
        removed.append({"group": f"pts_bbox_head.cls_branches.{j}",
                        "reason": "classification of an intermediate layer (training only)",
                        "params": _params(head.cls_branches[j])})
        head.cls_branches[j] = nn.Identity()
    groups: OrderedDict[str, dict] = OrderedDict()
    for key, reason in (report.unused.items() if report else ()):
        prefix = next((p for p in DEAD_PREFIXES if key.startswith(p)), key)
        g = groups.setdefault(prefix.rstrip("."), {"group": prefix.rstrip("."), "reason": reason,
                                                   "params": 0, "from_checkpoint": True})
        g["params"] += report.unused_numel.get(key, 0)
    removed.extend(groups.values())
    removed.extend({"group": k, "reason": v, "params": 0, "not_built": True} for k, v in NOT_BUILT.items())
    return stripped, removed


class DeployModule(nn.Module):
    """Positional inputs and a tuple of outputs in the export order of :mod:`admap.deploy.specs`.

    The wrapped model's parameters are frozen (``requires_grad=False``, in place: the deploy
    module owns the model it is given). A module traced from it then holds no leaf that
    requires grad, so the TorchScript artifact behaves the same when called plainly, under
    ``no_grad`` or under ``inference_mode``, in any order: no autograd graph is recorded
    (outputs never require grad) and the in-place ops of the model (``ReLU(inplace=True)``)
    never meet a tensor autograd must track.
    """

    def __init__(self, model: ADMap):
        super().__init__()
        model.requires_grad_(False)
        self.model = model
        self.input_names = [s.name for s in input_specs(model.cfg)]
        self.output_names = [s.name for s in output_specs(model.cfg)]

    def forward(self, img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, points=None):
        out = self.model.forward_deploy(img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, points)
        return tuple(out[k] for k in self.output_names)


def count_flops(model: ADMap, inputs: dict[str, torch.Tensor]) -> float:
    """Floating-point operations (multiply-add = 2) of one deploy forward, counted by torch."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model.forward_deploy(**inputs)
    return float(counter.get_total_flops())
