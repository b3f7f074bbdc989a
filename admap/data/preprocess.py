"""SensorFrame -> the model's deploy inputs, as the official ADMap test pipeline prepares them.

Official order: load as float32, normalise with ImageNet mean/std (RGB), resize every image to
``int(side * scale)`` with bilinear interpolation (``cv2.INTER_LINEAR``, what ``mmcv.imresize``
calls), then pad bottom/right with zeros (in normalised units) to a multiple of 32.
``img_aug_matrix`` is ``diag(scale, scale, 1, 1)``: the resize, no crop (padding does not move
pixels). Here the float32 image is resized *before* it is normalised: bilinear weights sum to
one, so both orders agree to float rounding (< 1e-6), and resizing first normalises the
smaller image.
All functions are pure and only need numpy and OpenCV.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from admap.config.constants import IMAGENET_MEAN, IMAGENET_STD
from admap.data.frame import CAMERA_NAMES, FrameError, SensorFrame

DEFAULT_SCALE = 0.5
SIZE_DIVISOR = 32


def resized_size(hw: tuple[int, int], scale: float) -> tuple[int, int]:
    """(H, W) after the official resize: each side truncated, ``int(side * scale)``."""
    return int(hw[0] * scale), int(hw[1] * scale)


def padded_size(hw: tuple[int, int], divisor: int = SIZE_DIVISOR) -> tuple[int, int]:
    return tuple(int(math.ceil(s / divisor) * divisor) for s in hw)


def resize_matrix(scale: float) -> np.ndarray:
    """4x4 ``img_aug_matrix`` of a pure resize: post_rot = diag(s, s, 1), post_trans = 0."""
    m = np.eye(4, dtype=np.float32)
    m[0, 0] = m[1, 1] = scale
    return m


def normalize_image(img: np.ndarray, mean=IMAGENET_MEAN, std=IMAGENET_STD) -> np.ndarray:
    """RGB H x W x 3 (uint8 or float) -> float32 (img - mean) / std."""
    mean = np.asarray(mean, dtype=np.float32)
    std = np.asarray(std, dtype=np.float32)
    return (img.astype(np.float32) - mean) * (1.0 / std)


def resize_image(img: np.ndarray, scale: float) -> np.ndarray:
    import cv2

    h, w = resized_size(img.shape[:2], scale)
    if (h, w) == img.shape[:2]:
        return img
    if h < 1 or w < 1:
        raise FrameError("scale", f"scale {scale} shrinks a {img.shape[0]}x{img.shape[1]} image to nothing")
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)


def pad_image(img: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Zero-pad bottom/right to ``size_hw``."""
    h, w = img.shape[:2]
    if h > size_hw[0] or w > size_hw[1]:
        raise FrameError("image_size", f"resized image {h}x{w} does not fit the padded size "
                                       f"{size_hw[0]}x{size_hw[1]}")
    out = np.zeros((size_hw[0], size_hw[1], *img.shape[2:]), dtype=img.dtype)
    out[:h, :w] = img
    return out


def intrinsics_4x4(k: np.ndarray) -> np.ndarray:
    m = np.eye(4, dtype=np.float32)
    m[:3, :3] = k
    return m


def preprocess(frame: SensorFrame, camera_names: Sequence[str] = CAMERA_NAMES,
               image_size: tuple[int, int] | None = None, scale: float = DEFAULT_SCALE,
               mean=IMAGENET_MEAN, std=IMAGENET_STD) -> dict[str, np.ndarray]:
    """Deploy inputs for one frame, float32 numpy arrays named as in :data:`INPUT_NAMES`.

    ``image_size`` is the padded network size (H, W); by default the largest resized image
    rounded up to a multiple of 32 (480 x 800 for nuScenes at scale 0.5).
    """
    frame.validate(required_cameras=camera_names)
    if not (isinstance(scale, (int, float)) and 0 < scale and math.isfinite(scale)):
        raise FrameError("scale", f"expected a positive number, got {scale!r}")
    imgs = [normalize_image(resize_image(frame.images[n].astype(np.float32), scale), mean, std)
            for n in camera_names]
    if image_size is None:
        image_size = padded_size((max(i.shape[0] for i in imgs), max(i.shape[1] for i in imgs)))
    img = np.stack([pad_image(i, tuple(image_size)).transpose(2, 0, 1) for i in imgs])
    n = len(camera_names)
    return {
        "img": img[None].astype(np.float32, copy=False),
        "camera2ego": np.stack([frame.camera2ego[c] for c in camera_names]).astype(np.float32)[None],
        "camera_intrinsics": np.stack([intrinsics_4x4(frame.intrinsics[c]) for c in camera_names])[None],
        "img_aug_matrix": np.broadcast_to(resize_matrix(scale), (1, n, 4, 4)).copy(),
        "lidar2ego": np.asarray(frame.lidar2ego, dtype=np.float32)[None],
        "points": np.ascontiguousarray(frame.points, dtype=np.float32),
    }


def lidar2img(inputs: dict[str, np.ndarray]) -> np.ndarray:
    """(1, Ncam, 4, 4) lidar -> network-input pixels: img_aug @ K @ inv(camera2ego) @ lidar2ego."""
    c2e = inputs["camera2ego"][0].astype(np.float64)
    r_t = np.transpose(c2e[:, :3, :3], (0, 2, 1))
    ego2cam = np.tile(np.eye(4), (len(c2e), 1, 1))
    ego2cam[:, :3, :3] = r_t
    ego2cam[:, :3, 3] = -np.einsum("nij,nj->ni", r_t, c2e[:, :3, 3])
    k = inputs["camera_intrinsics"][0].astype(np.float64)
    aug = inputs["img_aug_matrix"][0].astype(np.float64)
    return (aug @ k @ ego2cam @ inputs["lidar2ego"][0].astype(np.float64))[None]
