"""Stripping a trained model down to what inference of the final branch needs.

The official inference runs all three decoder stacks and classifies every layer, then
decodes only the last layer of the stack fed by the compressed MPN map. Stripping removes
the other stacks and the other layers' classification branches (the regression branches
stay: they move the reference points), the auxiliary BEV / PV segmentation heads (run at
test time too, but ``get_bboxes`` ignores them) and, for MapTRv2, the one-to-many rows of
``instance_embedding`` (its decoupled layers mask the groups from each other and its test
code runs only the one-to-one queries, so dropping them is exact). ADMap / ADMapv2 keep
their one-to-many rows: their layers never mask the groups and the official test code runs
every query, so the rows change the one-to-one outputs (:func:`one2many_drop_effect`
measures by how much). The depth-supervision path has no parameters and nothing to remove
from the graph (the LSS needs the DepthNet's depth distribution); it is listed when
``use_depth_loss`` is on. Modules the official code builds but never uses (head SECOND
backbone, compress layer, CAN-bus MLP, level/camera embeddings, GridMask, auxiliary heads
of configs without them) are never built here (:func:`not_built`); they appear in the
summary with the parameter count the checkpoint carried for them.
"""
from __future__ import annotations

import copy
from collections import OrderedDict

import torch
from torch import nn

from admap.modeling.checkpoint import DEAD_PREFIXES, LoadReport
from admap.modeling.model import ADMap
from admap.modeling.stages import stage_flops
from admap.structures.cell_plan import GEOMETRY_INPUTS, GEOMETRY_OUTPUT, PLAN_INPUTS
from admap.structures.specs import input_specs, output_specs

GRID_MASK = "GridMask image augmentation (training only; has no parameters)"


def not_built(cfg) -> dict[str, str]:
    """Training-only parts that this model never builds for ``cfg`` (group -> reason)."""
    out = {"grid_mask": GRID_MASK}
    if not cfg.use_depth_loss:
        out["depth_loss"] = "depth supervision path (use_depth_loss=False: no depth loss in this config)"
    if not cfg.aux_bev_seg:
        out["pts_bbox_head.seg_head"] = "auxiliary BEV segmentation head (aux_bev_seg=False)"
    if not cfg.aux_pv_seg:
        out["pts_bbox_head.pv_seg_head"] = "auxiliary PV segmentation head (aux_pv_seg=False)"
    return out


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


def drop_one2many(model: ADMap) -> ADMap:
    """Slice ``instance_embedding`` of ``model`` to its one-to-one rows, in place, and
    configure the head and its decoder layers for the one-to-one queries alone; returns
    ``model``. Exact for MapTRv2 (its inference runs only those rows); a different model for
    ADMap (its inference runs every query, see :func:`one2many_drop_effect`)."""
    from admap.modeling.transformer.decoupled_layer import one2many_attn_mask
    from admap.modeling.transformer.instance_attention import CustomInstanceSelfAttention

    head = model.pts_bbox_head
    q = head.num_vec
    if not head.num_vec_one2many:
        return model
    old = head.instance_embedding
    new = nn.Embedding(q, old.embedding_dim).to(old.weight.device, old.weight.dtype)
    with torch.no_grad():
        new.weight.copy_(old.weight[:q])
    new.weight.requires_grad_(old.weight.requires_grad)
    head.instance_embedding = new
    head.num_vec_one2many = 0
    for module in head.modules():
        if isinstance(module, CustomInstanceSelfAttention):
            module.num_instance = q  # the IIA is built for every instance query
        elif hasattr(module, "num_vec_one2one") and hasattr(module, "one2many_mask"):
            module.num_vec_one2many = 0  # decoupled layer: nothing left to block
            module.one2many_mask = one2many_attn_mask(q, 0, device=module.one2many_mask.device)
    return model


def strip_for_deploy(model: ADMap, report: LoadReport | None = None,
                     exportable: bool = True) -> tuple[ADMap, list[dict]]:
    """A copy of ``model`` (eval mode) holding only the final branch, and what was removed.

    Removed sub-modules are replaced by parameter-free ``nn.Identity`` placeholders so that
    the remaining keys keep their official names. The copy is switched to the export
    formulation (``exportable``, see :func:`set_exportable`), what tracing and export need;
    ``model`` itself is left as it is.

    Each entry of the list has ``group``, ``reason`` and ``params`` (elements removed);
    ``from_checkpoint`` marks groups the checkpoint carried but the model never builds,
    ``not_built`` parts never built for this config (0 params), and ``kept`` a training
    part that inference needs and stays (ADMap's one-to-many queries; ``params`` is then
    what it keeps, not what was removed).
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
    for name, what in (("seg_head", "BEV segmentation head (on every decoder input map)"),
                       ("pv_seg_head", "PV segmentation head (on the camera FPN features)")):
        if isinstance(getattr(head, name, None), nn.Sequential):
            removed.append({"group": f"pts_bbox_head.{name}",
                            "reason": f"auxiliary {what}: training loss only; the official "
                                      "get_bboxes ignores its output",
                            "params": _params(getattr(head, name))})
            setattr(head, name, nn.Identity())
    if model.cfg.use_depth_loss:
        removed.append({"group": "depth_loss",
                        "reason": "depth supervision (DepthNet softmax vs lidar depth bins, a training "
                                  "loss with no parameters; the DepthNet itself stays: the LSS needs it)",
                        "params": 0})
    q, many = head.num_vec, head.num_vec_one2many
    if many:
        rows = f"pts_bbox_head.instance_embedding.weight[{q}:{q + many}]"
        numel = many * head.instance_embedding.embedding_dim
        if head.deploy_num_vec == q:
            removed.append({"group": rows, "params": numel,
                            "reason": f"{many} one-to-many instance queries (training only): the "
                                      "MapTRv2 decoupled layers mask them from the one-to-one ones "
                                      "and the official test code runs only the one-to-one queries"})
            drop_one2many(stripped)
        else:
            removed.append({"group": rows, "params": numel, "kept": True,
                            "reason": f"{many} one-to-many instance queries kept: the ADMap layers "
                                      "(IIA) never mask them and the official test code runs every "
                                      "query, so they change the one-to-one outputs"})
    groups: OrderedDict[str, dict] = OrderedDict()
    for key, reason in (report.unused.items() if report else ()):
        prefix = next((p for p in DEAD_PREFIXES if key.startswith(p)), key)
        g = groups.setdefault(prefix.rstrip("."), {"group": prefix.rstrip("."), "reason": reason,
                                                   "params": 0, "from_checkpoint": True})
        g["params"] += report.unused_numel.get(key, 0)
    removed.extend(groups.values())
    removed.extend({"group": k, "reason": v, "params": 0, "not_built": True}
                   for k, v in not_built(model.cfg).items())
    return stripped, removed


def removed_params(removed: list[dict]) -> int:
    """Parameters ``strip_for_deploy`` removed from the built model (= params(model) -
    params(stripped)): the entries neither kept nor only in the checkpoint."""
    return sum(r["params"] for r in removed if not r.get("kept") and not r.get("from_checkpoint"))


def _as_tensors(inputs) -> dict[str, torch.Tensor]:
    return {k: (v if isinstance(v, torch.Tensor) else torch.from_numpy(v)) for k, v in inputs.items()}


def one2many_drop_effect(model: ADMap, inputs) -> dict | None:
    """What dropping the one-to-many rows of ``instance_embedding`` changes in the official
    inference (``forward_deploy``) of ``model`` on ``inputs`` (a dict of deploy inputs, or a
    list of them: the figures are the maxima): ``cls_logits.max_abs_change``,
    ``pts_norm.max_abs_change``, ``scores.max_abs_change``, ``labels_changed`` (any top-k
    label differs) and ``labels_changed_count``. None for a model without one-to-many queries.
    0 up to float rounding for MapTRv2 (``exact_by_construction``: its inference runs the
    one-to-one queries alone); ADMap's unmasked layers make it > 0."""
    head = model.pts_bbox_head
    if not head.num_vec_one2many:
        return None
    dropped = drop_one2many(copy.deepcopy(model).eval())
    frames = [inputs] if isinstance(inputs, dict) else list(inputs)
    out = {"num_vec_one2many": head.num_vec_one2many,
           "exact_by_construction": head.deploy_num_vec == head.num_vec,
           "cls_logits.max_abs_change": 0.0, "pts_norm.max_abs_change": 0.0,
           "scores.max_abs_change": 0.0, "labels_changed": False, "labels_changed_count": 0}
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for frame in frames:
                frame = _as_tensors(frame)
                a, b = model.forward_deploy(**frame), dropped.forward_deploy(**frame)
                for k in ("cls_logits", "pts_norm", "scores"):
                    err = float((a[k].double() - b[k].double()).abs().max())
                    out[f"{k}.max_abs_change"] = max(out[f"{k}.max_abs_change"], err)
                diff = int((a["labels"] != b["labels"]).sum())
                out["labels_changed_count"] += diff
                out["labels_changed"] = out["labels_changed"] or diff > 0
    finally:
        model.train(was_training)
    return out


class OfficialInference(nn.Module):
    """The unstripped model as the official test code runs it: the training structure
    (:meth:`ADMap.forward_full`: every MPN map and stack, all queries, the auxiliary heads)
    in eval mode, decoding its final one-to-one predictions; outputs in the export order,
    like :class:`DeployModule` (the reference that stripping must not change)."""

    def __init__(self, model: ADMap):
        super().__init__()
        self.model = model.eval()
        self.input_names = [s.name for s in input_specs(model.cfg)]
        self.output_names = [s.name for s in output_specs(model.cfg)]

    def forward(self, img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, points=None):
        full = self.model.forward_full(img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, points)
        cls_logits, pts_norm = full["final_cls_logits"], full["final_pts_norm"]
        dec = self.model.pts_bbox_head.coder.decode(cls_logits, pts_norm)
        out = dict(scores=dec["scores"], labels=dec["labels"], pts=dec["pts"],
                   cls_logits=cls_logits, pts_norm=pts_norm)
        return tuple(out[k] for k in self.output_names)


class DeployModule(nn.Module):
    """Positional inputs and a tuple of outputs in the export order of :mod:`admap.structures.specs`.

    ``planned``: the deploy graphs' form, whose LSS takes its cell plan as inputs after the
    sensor inputs (:data:`admap.structures.cell_plan.PLAN_INPUTS`, made per calibration from
    :meth:`cell_index`, the geometry graph); otherwise the sensor inputs alone.

    The wrapped model's parameters are frozen (``requires_grad=False``, in place: the deploy
    module owns the model it is given). A module traced from it then holds no leaf that
    requires grad, so the TorchScript artifact behaves the same when called plainly, under
    ``no_grad`` or under ``inference_mode``, in any order: no autograd graph is recorded
    (outputs never require grad) and the in-place ops of the model (``ReLU(inplace=True)``)
    never meet a tensor autograd must track.
    """

    def __init__(self, model: ADMap, planned: bool = False):
        super().__init__()
        model.requires_grad_(False)
        self.model = model
        self.planned = bool(planned)
        self.sensor_names = [s.name for s in input_specs(model.cfg)]
        self.input_names = self.sensor_names + (list(PLAN_INPUTS) if planned else [])
        self.output_names = [s.name for s in output_specs(model.cfg)]

    def forward(self, *args):
        if len(args) != len(self.input_names):
            raise TypeError(f"DeployModule takes {self.input_names}, got {len(args)} inputs")
        n = len(self.sensor_names)
        sensors, plan = args[:n], (args[n:] if self.planned else None)
        out = self.model.forward_deploy(*sensors, plan_inputs=plan)
        return tuple(out[k] for k in self.output_names)

    def cell_index(self, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego):
        """The geometry graph: the flat cell of every frustum entry (``lss_cell_index``)."""
        cfg = self.model.cfg
        feat_hw = tuple(s // cfg.feat_down_sample for s in cfg.image_size)
        return self.model.pts_bbox_head.transformer.encoder.cell_index(
            camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, tuple(cfg.image_size), feat_hw)


class GeometryModule(nn.Module):
    """:meth:`DeployModule.cell_index` as a module of its own: what the geometry graph exports."""

    def __init__(self, deploy: DeployModule):
        super().__init__()
        self.deploy = deploy
        self.input_names = list(GEOMETRY_INPUTS)
        self.output_names = [GEOMETRY_OUTPUT]

    def forward(self, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego):
        return self.deploy.cell_index(camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego)


def count_flops(model: ADMap, inputs: dict[str, torch.Tensor]) -> float:
    """Floating-point operations (multiply-add = 2) of one deploy forward, counted by torch
    (the sum of :func:`admap.modeling.stages.stage_flops`)."""
    return float(sum(stage_flops(model, inputs).values()))
