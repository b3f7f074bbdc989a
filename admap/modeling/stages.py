"""The stages of the model by module path: the one table behind every per-stage figure.

The eager timings and FLOP counts (module hooks, :class:`StageMeter`), the ONNX Runtime
per-node profile and the int8 report (the exporter's name scopes, which are these paths under
the export wrapper's ``model.``) all map a module to its stage by :func:`stage_of`: the stage
with the longest path that is the module's path or a prefix of it. A stage's own figure is
exclusive (a DepthNet inside the LSS transform counts as DepthNet only); what runs outside
every stage module is :data:`REST`.
"""
from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

STAGES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("image backbone+FPN", ("img_backbone", "img_neck")),
    ("DepthNet", ("pts_bbox_head.transformer.encoder.depth_net",)),
    ("LSS convs", ("pts_bbox_head.transformer.encoder.downsample",)),
    ("LSS geometry+pooling", ("pts_bbox_head.transformer.encoder",)),
    ("voxelization", ("lidar_modal_extractor.voxelize",)),
    ("sparse encoder", ("lidar_modal_extractor",)),
    ("fuser", ("pts_bbox_head.transformer.fuser",)),
    ("MPN", ("pts_bbox_head.neck",)),
    ("decoder", ("pts_bbox_head.transformer.decoder", "pts_bbox_head.transformer.reference_points",
                 "pts_bbox_head.cls_branches", "pts_bbox_head.reg_branches")),
)
REST = "head+decode (rest)"
STAGE_NAMES = tuple(name for name, _ in STAGES)
_BY_LENGTH = sorted(((p, name) for name, paths in STAGES for p in paths), key=lambda x: -len(x[0]))


def stage_of(path: str) -> str:
    """The stage of the module at ``path`` (``named_modules`` form), :data:`REST` for none."""
    for prefix, name in _BY_LENGTH:
        if path == prefix or path.startswith(prefix + "."):
            return name
    return REST


def ordered(names) -> list[str]:
    """``names`` (stage names, :data:`REST` included or not) in table order, :data:`REST` last."""
    present = set(names)
    return [s for s in STAGE_NAMES if s in present] + ([REST] if REST in present else [])


def model_stages(model: nn.Module) -> list[str]:
    """The stages ``model`` has (a stage whose modules are all ``nn.Identity`` does no work)."""
    return ordered(stage_of(p) for p, m in model.named_modules()
                   if stage_of(p) != REST and not isinstance(m, nn.Identity))


class StageMeter:
    """Attributes a running quantity (a clock, a FLOP counter) to the stage of the innermost
    stage module running, by forward hooks on the model's stage modules.

    Use as a context manager (the hooks live inside it); :meth:`measure` runs a callable and
    returns stage -> the quantity's growth during it, every stage of :func:`model_stages` and
    :data:`REST` listed.
    """

    def __init__(self, model: nn.Module, read: Callable[[], float]):
        self.model, self.read = model, read
        self.stages = [*model_stages(model), REST]
        self._handles: list = []
        self._stack: list[str] = [REST]
        self._totals: dict[str, float] = {}
        self._last = 0.0
        self._measuring = False

    def _hooked(self) -> list[tuple[str, nn.Module]]:
        """Modules whose stage differs from their parent's, and the members of containers
        (a ``ModuleList`` is never called itself, its members are)."""
        modules = dict(self.model.named_modules())
        out = []
        for path, mod in modules.items():
            stage = stage_of(path)
            if stage == REST or not path or isinstance(mod, nn.Identity):
                continue
            parent = modules[path.rpartition(".")[0]]
            if stage_of(path.rpartition(".")[0]) != stage or isinstance(parent, (nn.ModuleList, nn.ModuleDict)):
                out.append((stage, mod))
        return out

    def _switch(self, push: str | None) -> None:
        if not self._measuring:  # a call outside measure() (a warm-up) is not attributed
            return
        now = self.read()
        self._totals[self._stack[-1]] += now - self._last
        self._last = now
        if push is None:
            self._stack.pop()
        else:
            self._stack.append(push)

    def __enter__(self) -> StageMeter:
        for stage, mod in self._hooked():
            self._handles.append(mod.register_forward_pre_hook(lambda _m, _a, s=stage: self._switch(s)))
            self._handles.append(mod.register_forward_hook(lambda _m, _a, _o: self._switch(None)))
        return self

    def __exit__(self, *exc) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()

    def measure(self, fn: Callable[[], object]) -> dict[str, float]:
        """Run ``fn`` once; stage -> growth of the quantity while that stage ran."""
        self._totals = dict.fromkeys(self.stages, 0.0)
        self._stack = [REST]
        self._last = self.read()
        self._measuring = True
        try:
            fn()
        finally:
            self._measuring = False
        self._totals[REST] += self.read() - self._last
        return dict(self._totals)


def stage_flops(model: nn.Module, inputs: dict[str, torch.Tensor]) -> dict[str, float]:
    """Stage -> floating-point operations (multiply-add = 2, torch's FLOP counter) of one
    ``forward_deploy`` of ``model``; the values add up to the whole forward."""
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter, StageMeter(model, counter.get_total_flops) as m:
        return m.measure(lambda: model.forward_deploy(**inputs))
