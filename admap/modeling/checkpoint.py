"""Official (mmdet3d) and admap checkpoint loading with a full key report.

Loading never executes code from the file: ``torch.load(weights_only=True)`` with an
explicit allow-list of the few non-tensor types mmdet3d checkpoints carry in ``meta``.
Every key of the file is either loaded or named as intentionally unused with the reason;
anything else (unknown key, shape mismatch, missing weight) is an error naming the key.
"""
from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

# Official key prefixes (relative to ``pts_bbox_head.``) that are built by the research
# code (ADMap's MapTRHead and MapTRv2Head alike) but never influence its outputs, with the
# reason. The model does not build them.
DEAD_HEAD_PREFIXES: dict[str, str] = {
    "positional_encoding.": "learned BEV positional encoding; the LSS path and decoder never read it",
    "code_weights": "bbox loss weights (training only; bbox loss weight is 0)",
    "transformer.level_embeds": "feeds format_feats, whose outputs the decoder ignores",
    "transformer.cams_embeds": "feeds format_feats, whose outputs the decoder ignores",
    "transformer.can_bus_mlp.": "CAN-bus MLP of the BEVFormer encoder; unused with the LSS encoder",
    "transformer.compress_layer.": "built but never called by the official forward",
    "backbone.": "head SECOND backbone; built but never called by the official forward",
    # SimpleLoss = BCEWithLogitsLoss(pos_weight): built whether or not aux_seg is on; its
    # pos_weight is a constant of the training loss (config seg_pos_weight / pv_seg_pos_weight)
    "loss_seg.": "BEV segmentation loss pos_weight buffer (training constant, config seg_pos_weight)",
    "loss_pv_seg.": "PV segmentation loss pos_weight buffer (training constant, config pv_seg_pos_weight)",
}
DEAD_PREFIXES: dict[str, str] = {f"pts_bbox_head.{k}": v for k, v in DEAD_HEAD_PREFIXES.items()}

ADMAP_FORMAT = "admap-checkpoint"


class CheckpointError(ValueError):
    """The file is not a usable checkpoint for this model."""


def _safe_globals() -> list:
    """Types mmdet3d/mmcv put in checkpoint ``meta`` (numpy scalars and dtypes)."""
    out = [np.dtype, np.ndarray]
    try:
        out.append(np._core.multiarray.scalar)
        out.append(np._core.multiarray._reconstruct)
    except AttributeError:  # numpy < 2
        out.append(np.core.multiarray.scalar)
        out.append(np.core.multiarray._reconstruct)
    out += [type(np.dtype(t)) for t in ("float32", "float64", "int64", "int32", "bool")]
    return out


def _refusal(exc: Exception) -> str:
    """Why torch refused the file, without its advice to retry with ``weights_only=False``
    (that would run whatever code the file carries)."""
    text = str(exc)
    found = re.search(r"GLOBAL ([\w.]+)", text)
    if found:
        return (f"it references {found.group(1)}: the file carries code or a type that is not plain data, "
                "and a weights-only load refuses it without running it")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and "weights_only" not in ln
             and "arbitrary code" not in ln]
    return f"{type(exc).__name__}: {lines[0][:300]}" if lines else type(exc).__name__


def read_checkpoint(path: str | Path) -> dict:
    """The raw checkpoint dict, read with ``weights_only=True``."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint not found: {path}")
    if path.is_file() and path.stat().st_size == 0:
        raise CheckpointError(f"{path}: the file is empty (0 bytes); not a checkpoint")
    try:
        with torch.serialization.safe_globals(_safe_globals()):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle errors, zip errors, refused globals
        raise CheckpointError(f"{path}: not a loadable weights-only checkpoint ({_refusal(exc)})") from None
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{path}: expected a dict checkpoint, got {type(obj).__name__}")
    return dict(obj)


def extract_state_dict(ckpt: Mapping) -> dict[str, torch.Tensor]:
    """The state_dict of an mmdet3d, admap or bare checkpoint, without ``module.`` prefixes."""
    sd = ckpt.get("state_dict", ckpt.get("model", ckpt)) if isinstance(ckpt, Mapping) else None
    if not isinstance(sd, Mapping):
        raise CheckpointError("checkpoint has no state_dict")
    out = {}
    for k, v in sd.items():
        if not isinstance(v, torch.Tensor):
            if isinstance(v, np.ndarray):
                v = torch.from_numpy(v)
            else:
                raise CheckpointError(f"state_dict entry {k!r} is a {type(v).__name__}, not a tensor")
        out[k[len("module."):] if k.startswith("module.") else k] = v
    if not out:
        raise CheckpointError("checkpoint state_dict is empty")
    return out


def checkpoint_config_text(ckpt: Mapping) -> str | dict | None:
    """The config embedded in a checkpoint: admap config dict or official config text."""
    if ckpt.get("format") == ADMAP_FORMAT:
        return ckpt.get("config")
    meta = ckpt.get("meta")
    if isinstance(meta, Mapping) and isinstance(meta.get("config"), str):
        return meta["config"]
    return None


@dataclass
class LoadReport:
    """Which keys were loaded, which were left out on purpose and why."""

    loaded: list[str] = field(default_factory=list)
    unused: dict[str, str] = field(default_factory=dict)
    unused_numel: dict[str, int] = field(default_factory=dict)

    def summary(self) -> dict:
        reasons: dict[str, int] = {}
        for r in self.unused.values():
            reasons[r] = reasons.get(r, 0) + 1
        return {"loaded": len(self.loaded), "unused": len(self.unused), "unused_by_reason": reasons}

    def __str__(self) -> str:
        lines = [f"loaded {len(self.loaded)} keys; {len(self.unused)} intentionally unused:"]
        lines += [f"  {n:5d} x {r}" for r, n in self.summary()["unused_by_reason"].items()]
        return "\n".join(lines)


def _dead_reason(key: str, extra: Mapping[str, str]) -> str | None:
    for table in (DEAD_PREFIXES, extra):
        for prefix, reason in table.items():
            if key.startswith(prefix):
                return reason
    return None


def load_checkpoint(model: torch.nn.Module, path_or_state_dict, unused_prefixes: Mapping[str, str] | None = None,
                    ) -> LoadReport:
    """Load official or admap weights into ``model`` and report on every key.

    ``path_or_state_dict``: a checkpoint path, a checkpoint dict, or a bare state_dict.
    ``unused_prefixes``: extra key prefixes the caller's model leaves out on purpose
    (e.g. training-only branches of a stripped deploy model), mapped to the reason.
    """
    if isinstance(path_or_state_dict, (str, Path)):
        ckpt = read_checkpoint(path_or_state_dict)
    else:
        ckpt = path_or_state_dict
    sd = extract_state_dict(ckpt)
    own = model.state_dict()
    extra = dict(unused_prefixes or {})
    report = LoadReport()
    to_load = {}
    for k, v in sd.items():
        if k in own:
            if tuple(own[k].shape) != tuple(v.shape):
                raise CheckpointError(f"shape mismatch for {k}: checkpoint {tuple(v.shape)}, "
                                      f"model {tuple(own[k].shape)}")
            to_load[k] = v.to(own[k].dtype)
            report.loaded.append(k)
            continue
        reason = _dead_reason(k, extra)
        if reason is None:
            raise CheckpointError(f"unexpected key {k!r} (shape {tuple(v.shape)}): not part of this model; "
                                  "wrong config for this checkpoint?")
        report.unused[k] = reason
        report.unused_numel[k] = v.numel()
    missing = [k for k in own if k not in to_load]
    if missing:
        raise CheckpointError(f"checkpoint lacks {len(missing)} model key(s), first: {missing[0]!r}; "
                              "wrong config for this checkpoint?")
    model.load_state_dict(to_load, strict=True)
    return report


def save_checkpoint(model: torch.nn.Module, path: str | Path, extra: Mapping | None = None) -> None:
    """Save in admap's format: config dict + state_dict (+ plain-data extras)."""
    cfg = getattr(model, "cfg", None)
    torch.save({"format": ADMAP_FORMAT, "version": 1,
                "config": cfg.to_dict() if cfg is not None else None,
                "state_dict": model.state_dict(), **dict(extra or {})}, Path(path))


def load_model(path: str | Path, config=None):
    """Build the model a checkpoint needs and load it: ``config`` (preset name, ADMapConfig,
    dict or official config path/text) or else the config embedded in the checkpoint."""
    from admap.config.resolve import resolve_config
    from admap.modeling.model import build_model

    ckpt = read_checkpoint(path)
    if config is None:
        config = checkpoint_config_text(ckpt)
        if config is None:
            raise CheckpointError(f"{path}: no embedded config; pass a config name or file")
    model = build_model(resolve_config(config))
    report = load_checkpoint(model, ckpt)
    return model, report


DEMO_CHECKPOINT = Path(__file__).resolve().parents[1] / "assets" / "demo_fusion.pth"


def demo_checkpoint() -> Path:
    """The trained demo model shipped with the package (``demo_fusion``, trained on synthetic
    frames by ``python -m admap.training``; its training record is in the checkpoint)."""
    if not DEMO_CHECKPOINT.is_file():
        raise CheckpointError(f"{DEMO_CHECKPOINT}: the demo checkpoint is not installed")
    return DEMO_CHECKPOINT

