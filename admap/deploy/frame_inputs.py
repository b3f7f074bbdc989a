"""SensorFrame -> the deploy inputs of one model: the crossing every consumer uses.

The exporter's parity frames, the FPS harness, the HTTP service and training all turn frames
into model inputs here, so they feed the model the same arrays.

Image size rule: an image of the config's source size (``source_image_size``, e.g. 900x1600)
is resized by ``image_scale`` exactly as in training. An image of any other size H x W is
resized by ``s = image_scale * min(H0 / H, W0 / W)`` (aspect ratio kept) so that it fits the
box the source size would fill; the result is padded bottom/right with zeros to the network
size and ``img_aug_matrix`` is ``diag(s, s, 1, 1)``, so the geometry stays exact with the
intrinsics of the raw image.

Canvas rule: for a config whose official loader pads raw images to the source canvas
(``image_pad_rgb``, the AV2 rings: RGB (0, 0, 128) to 2048 x 2048), images that fit the canvas
are padded bottom/right with that colour first, as that loader does, so a frame of unpadded
rings is seen as the research code saw it; an image larger than the canvas takes the size rule.

Points: the first ``lidar_in_channels`` channels as float32. The exported graph takes at
least :data:`MIN_DEPLOY_POINTS` points; a shorter cloud is filled with points outside the
voxelizer range, which the model drops, so a cloud of 0 or 1 points is answered as it is.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from admap.config.constants import MIN_DEPLOY_POINTS
from admap.config.presets import ADMapConfig
from admap.data.av2 import pad_images
from admap.data.frame import FrameError, SensorFrame
from admap.data.preprocess import preprocess
from admap.structures.specs import validate_arrays

CAMERA_KEYS = ("img", "camera2ego", "camera_intrinsics", "img_aug_matrix")


@dataclass
class FrameInputs:
    """Deploy inputs of one frame (numpy, batch 1, named as ``input_specs``) and what the
    conversion has to say about the frame."""

    arrays: dict[str, np.ndarray]
    num_points: int | None = None
    warnings: list[str] = field(default_factory=list)


def camera_scale(cfg: ADMapConfig, hw: tuple[int, int]) -> float:
    """The resize factor of an H x W image (module docstring: image size rule)."""
    h0, w0 = cfg.source_image_size
    if tuple(hw) == (h0, w0):
        return float(cfg.image_scale)
    return float(cfg.image_scale) * min(h0 / hw[0], w0 / hw[1])


def placeholder_points(cfg: ADMapConfig, n: int) -> np.ndarray:
    """``n`` points outside the voxelizer range (dropped by the model)."""
    lo, hi = np.asarray(cfg.lidar_range[:3]), np.asarray(cfg.lidar_range[3:])
    p = np.zeros((n, cfg.lidar_in_channels), dtype=np.float32)
    p[:, :3] = hi + (hi - lo)
    return p


def canvas_frame(frame: SensorFrame, cfg: ADMapConfig, cams: tuple[str, ...]) -> SensorFrame:
    """``frame`` with its images on the official loader's canvas (module docstring: canvas rule)."""
    if cfg.image_pad_rgb is None:
        return frame
    h0, w0 = cfg.source_image_size
    shapes = {c: frame.images[c].shape[:2] for c in cams}
    fits = {c: frame.images[c] for c, (h, w) in shapes.items() if (h, w) != (h0, w0) and h <= h0 and w <= w0}
    if not fits:
        return frame
    return dataclasses.replace(frame, images={**frame.images, **pad_images(fits, value=cfg.image_pad_rgb,
                                                                                size=(h0, w0))})


def frame_inputs(frame: SensorFrame, cfg: ADMapConfig, validate: bool = True) -> FrameInputs:
    """The deploy inputs of ``frame`` for a model of config ``cfg``.

    Raises :class:`admap.data.FrameError` for a malformed frame and, with ``validate``,
    :class:`admap.structures.specs.InputError` when the inputs break :func:`input_specs`
    (e.g. a non-rigid camera2ego).
    """
    cams = tuple(cfg.camera_names)
    frame.validate(required_cameras=cams)
    frame = canvas_frame(frame, cfg, cams)
    groups: dict[tuple[int, int], list[str]] = {}
    for cam in cams:
        groups.setdefault(tuple(frame.images[cam].shape[:2]), []).append(cam)
    per_cam: dict[str, dict] = {}
    for hw, names in groups.items():
        scale = camera_scale(cfg, hw)
        if int(hw[0] * scale) < 1 or int(hw[1] * scale) < 1:
            raise FrameError(f"images.{names[0]}", f"a {hw[1]}x{hw[0]} image shrinks to nothing at the "
                                                   f"network size {cfg.image_size[1]}x{cfg.image_size[0]}")
        sub = frame if len(groups) == 1 else SensorFrame(
            images={c: frame.images[c] for c in names}, intrinsics={c: frame.intrinsics[c] for c in names},
            camera2ego={c: frame.camera2ego[c] for c in names}, lidar2ego=frame.lidar2ego,
            points=frame.points[:0])
        try:
            arrays = preprocess(sub, names, image_size=tuple(cfg.image_size), scale=scale,
                                mean=cfg.img_mean, std=cfg.img_std)
        except FrameError as exc:
            if exc.field.startswith(("images.", "cameras.", "calibration", "lidar2ego", "points")):
                raise
            raise FrameError(f"images.{names[0]}", f"{hw[1]}x{hw[0]} image: {exc}") from None
        for i, c in enumerate(names):
            per_cam[c] = {k: arrays[k][:, i] for k in CAMERA_KEYS}
    out = {k: np.ascontiguousarray(np.stack([per_cam[c][k] for c in cams], axis=1)) for k in CAMERA_KEYS}
    out["lidar2ego"] = np.asarray(frame.lidar2ego, dtype=np.float32)[None]
    result = FrameInputs(out)
    if cfg.fusion:
        pts = np.ascontiguousarray(frame.points[:, :cfg.lidar_in_channels], dtype=np.float32)
        if pts.shape[1] < cfg.lidar_in_channels:
            raise FrameError("points", f"expected {cfg.lidar_in_channels} channels per point, got {pts.shape[1]}")
        result.num_points = int(len(pts))
        if len(pts) == 0:
            result.warnings.append("points: empty point cloud; the lidar branch sees no points")
        if len(pts) < MIN_DEPLOY_POINTS:
            pts = np.concatenate([pts, placeholder_points(cfg, MIN_DEPLOY_POINTS - len(pts))])
        out["points"] = pts
    if validate:
        validate_arrays(cfg, out)
    return result


def resample_points(arrays: dict[str, np.ndarray], num_points: int, seed: int) -> dict[str, np.ndarray]:
    """``arrays`` with the cloud resampled to ``num_points`` (sorted draw, with replacement when
    the cloud is smaller); used for parity frames of chosen sizes."""
    pts = arrays["points"]
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(pts), size=num_points, replace=len(pts) < num_points)
    return {**arrays, "points": np.ascontiguousarray(pts[np.sort(idx)], dtype=np.float32)}
