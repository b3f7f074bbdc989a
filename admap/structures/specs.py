"""The deploy inputs and outputs: names, shapes, dtypes, meaning, and their validation.

One source of truth for the eager model, the exporter's manifest and the service.
Validation runs in Python before the graph (never inside it) and raises
:class:`InputError` naming the input and the expected form. Besides shapes, dtypes and
geometry it bounds every value (:data:`MAX_ABS`): finite float32 inputs that large make the
model's own arithmetic overflow (a voxel mean of intensities near 3e38 is inf, then NaN), so
an output that is not finite would be the client's input, not a fault of the model.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from admap.config.constants import OUTPUT_NAMES, deploy_input_names
from admap.config.presets import ADMapConfig


class InputError(ValueError):
    """A deploy input has the wrong shape, dtype or values."""

    def __init__(self, name: str, message: str):
        super().__init__(f"{name}: {message}")
        self.field = name


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple  # ints, or strings for dynamic / alternative dimensions
    dtype: str
    meaning: str

    def to_dict(self) -> dict:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype, "meaning": self.meaning}


def input_specs(cfg: ADMapConfig) -> list[TensorSpec]:
    n, (h, w) = cfg.num_cams, cfg.image_size
    forms = {
        "img": ((1, n, 3, h, w), "camera images resized and padded to the network size, RGB, normalised "
                                 "with (x - mean) / std; cameras in config.camera_names order"),
        "camera2ego": ((1, n, 4, 4), "camera-to-ego rigid transform per camera"),
        "camera_intrinsics": ((1, n, 4, 4), "pinhole intrinsics K in the top-left 3x3 "
                                            "(a (1, N, 3, 3) tensor is accepted in eager mode)"),
        "img_aug_matrix": ((1, n, 4, 4), "image augmentation applied to the raw image: resize then crop; "
                                         "[:3,:3] = post-rotation/scale, [:3,3] = post-translation"),
        "lidar2ego": ((1, 4, 4), "lidar-to-ego rigid transform"),
        "points": (("num_points", cfg.lidar_in_channels),
                   "raw lidar points in the lidar frame: x, y, z, intensity, time lag"
                   if cfg.lidar_in_channels == 5 else "raw lidar points in the lidar frame"),
    }
    return [TensorSpec(name, forms[name][0], "float32", forms[name][1]) for name in deploy_input_names(cfg.fusion)]


def output_specs(cfg: ADMapConfig) -> list[TensorSpec]:
    k, q, p, c, d = cfg.max_num, cfg.num_vec, cfg.num_pts, cfg.num_classes, cfg.code_size
    xyz = "(x, y)" if d == 2 else "(x, y, z)"
    forms = {
        "scores": ((1, k), "float32", "sigmoid score of each decoded element, descending"),
        "labels": ((1, k), "int64", "class index into config.class_names"),
        "pts": ((1, k, p, d), "float32", f"element polylines {xyz} in metres, lidar frame"),
        "cls_logits": ((1, q, c), "float32", "raw classification logits of the final branch"),
        "pts_norm": ((1, q, p, d), "float32", f"final-branch points {xyz} normalised to [0, 1] over pc_range"),
    }
    return [TensorSpec(name, *forms[name]) for name in OUTPUT_NAMES]


_RIGID_TOL = 1e-3

# Largest magnitude accepted per input: generous for any real sensor (normalised pixels are
# within a few units, lidar returns within a few hundred metres, intensities within 65535,
# focal lengths within some 1e4 pixels) and far below where float32 sums in the model overflow.
MAX_ABS = {"img": 1e4, "points": 1e5, "translation": 1e5, "camera_intrinsics": 1e6, "img_aug_matrix": 1e4}
_POINT_COLUMNS = ("x", "y", "z", "intensity", "time lag")


def _check_bounded(name: str, a: np.ndarray, bound: float, what: str, cfg: ADMapConfig | None = None) -> None:
    """``a`` (finite) within ``[-bound, bound]``; the message names the camera or point column
    of the largest value."""
    if not a.size or max(-float(a.min()), float(a.max())) <= bound:
        return
    worst = np.abs(a)
    where = ""
    if name == "points":
        col = int(np.argmax(worst.max(axis=0)))
        where = f" in column {col}" + (f" ({_POINT_COLUMNS[col]})" if col < len(_POINT_COLUMNS) else "")
    elif cfg is not None and a.ndim >= 3 and a.shape[1] == cfg.num_cams:
        cam = int(np.argmax(worst.reshape(a.shape[0], a.shape[1], -1).max(axis=(0, 2))))
        where = f" for camera {cam} ({cfg.camera_names[cam]})"
    raise InputError(name, f"{what} must lie within +-{bound:g}, got {float(worst.max()):g}{where}")


def _numpy_array(name: str, a) -> np.ndarray:
    if not isinstance(a, np.ndarray):
        raise InputError(name, f"expected a numpy array, got {type(a).__name__}")
    if a.dtype != np.float32:
        raise InputError(name, f"expected dtype float32, got {a.dtype}")
    return a


def _check(name: str, a: np.ndarray, shape: tuple, allow_3x3: bool = False) -> np.ndarray:
    want = [tuple(shape)]
    if allow_3x3:
        want.append((*shape[:-2], 3, 3))
    if tuple(a.shape) not in want:
        raise InputError(name, f"expected shape {' or '.join(str(w) for w in want)}, got {tuple(a.shape)}")
    if not np.isfinite(a).all():
        raise InputError(name, "contains NaN or inf")
    return a


def _check_rigid(name: str, m: np.ndarray) -> None:
    r = m[..., :3, :3].astype(np.float64)
    if float(np.abs(r @ np.swapaxes(r, -1, -2) - np.eye(3)).max()) > _RIGID_TOL or \
            float(np.abs(np.linalg.det(r) - 1).max()) > _RIGID_TOL:
        raise InputError(name, "expected a rigid transform: [:3,:3] must be a rotation (R R^T = I, det = 1)")
    if float(np.abs(m[..., 3, :].astype(np.float64) - [0, 0, 0, 1.0]).max()) > 1e-6:
        raise InputError(name, "expected the last row of a 4x4 transform to be [0, 0, 0, 1]")


def _singular(m: np.ndarray) -> bool:
    return bool((np.abs(np.linalg.det(m[..., :3, :3].astype(np.float64))) < 1e-9).any())


def validate_values(cfg: ADMapConfig, values: Mapping[str, object], kind: type,
              to_array: Callable[[str, object], np.ndarray]) -> None:
    """The checks of :func:`validate_arrays`; ``to_array`` checks the type and dtype of an input
    of array type ``kind`` and gives it as a numpy array."""
    n, (h, w) = cfg.num_cams, cfg.image_size
    img = values.get("img")
    if isinstance(img, kind) and len(img.shape) == 5:
        if img.shape[0] == 1 and img.shape[1] != n:
            raise InputError("img", f"expected {n} cameras ({', '.join(cfg.camera_names)}), got {img.shape[1]}")
        if tuple(img.shape[-2:]) != (h, w):
            raise InputError("img", f"expected images of {h}x{w} (config {cfg.name!r}), got "
                                    f"{img.shape[-2]}x{img.shape[-1]}; resize and pad them first")
    _check_bounded("img", _check("img", to_array("img", img), (1, n, 3, h, w)), MAX_ABS["img"],
                   "normalised pixel values", cfg)
    c2e = _check("camera2ego", to_array("camera2ego", values.get("camera2ego")), (1, n, 4, 4))
    _check_rigid("camera2ego", c2e)
    _check_bounded("camera2ego", c2e[..., :3, 3], MAX_ABS["translation"], "translations (metres)", cfg)
    k = _check("camera_intrinsics", to_array("camera_intrinsics", values.get("camera_intrinsics")), (1, n, 4, 4),
               allow_3x3=True)
    _check_bounded("camera_intrinsics", k, MAX_ABS["camera_intrinsics"], "intrinsics entries (pixels)", cfg)
    if _singular(k):
        raise InputError("camera_intrinsics", "intrinsics K (top-left 3x3) must be invertible")
    aug = _check("img_aug_matrix", to_array("img_aug_matrix", values.get("img_aug_matrix")), (1, n, 4, 4))
    _check_bounded("img_aug_matrix", aug, MAX_ABS["img_aug_matrix"], "augmentation matrix entries", cfg)
    if _singular(aug):
        raise InputError("img_aug_matrix", "post-rotation [:3,:3] must be invertible")
    l2e = _check("lidar2ego", to_array("lidar2ego", values.get("lidar2ego")), (1, 4, 4))
    _check_rigid("lidar2ego", l2e)
    _check_bounded("lidar2ego", l2e[..., :3, 3], MAX_ABS["translation"], "translations (metres)")
    points = values.get("points")
    if cfg.fusion:
        if points is None:
            raise InputError("points", f"fusion model needs points of shape (N, {cfg.lidar_in_channels})")
        p = to_array("points", points)
        if p.ndim != 2 or p.shape[1] != cfg.lidar_in_channels:
            raise InputError("points", f"expected shape (N, {cfg.lidar_in_channels}), got {tuple(p.shape)}")
        if not np.isfinite(p).all():
            raise InputError("points", "contains NaN or inf")
        _check_bounded("points", p, MAX_ABS["points"], "point values (metres, intensity, seconds)")
    elif points is not None:
        raise InputError("points", "camera-only model takes no points")


def validate_arrays(cfg: ADMapConfig, arrays: Mapping[str, np.ndarray]) -> None:
    """Raise :class:`InputError` unless the numpy deploy inputs ``arrays`` (named as
    :func:`input_specs`) match :func:`input_specs`. Needs no torch, so the service can use it
    (the eager model's torch front is :func:`admap.modeling.inputs.validate_inputs`)."""
    validate_values(cfg, arrays, np.ndarray, _numpy_array)
