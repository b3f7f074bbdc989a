"""The eager model's input check: the checks of :func:`admap.structures.specs.validate_arrays`
on torch tensors. It lives here, beside the model, so that the specs module (and the ONNX
Runtime service that uses it) never imports torch."""
from __future__ import annotations

import numpy as np
import torch

from admap.config.constants import INPUT_NAMES
from admap.config.presets import ADMapConfig
from admap.structures.specs import InputError, validate_values


def validate_inputs(cfg: ADMapConfig, img, camera2ego, camera_intrinsics, img_aug_matrix,
                    lidar2ego, points=None) -> None:
    """Raise :class:`InputError` unless the torch inputs of the eager model match
    :func:`input_specs` (the checks of :func:`validate_arrays`, on a host copy)."""
    def to_array(name: str, t) -> np.ndarray:
        if not isinstance(t, torch.Tensor):
            raise InputError(name, f"expected a torch.Tensor, got {type(t).__name__}")
        if t.dtype != torch.float32:
            raise InputError(name, f"expected dtype float32, got {str(t.dtype).replace('torch.', '')}")
        return t.detach().cpu().numpy()

    values = dict(zip(INPUT_NAMES, (img, camera2ego, camera_intrinsics, img_aug_matrix, lidar2ego, points)))
    validate_values(cfg, values, torch.Tensor, to_array)
