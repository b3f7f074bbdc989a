"""Sensor frames on disk and in memory, their preprocessing to deploy inputs, synthetic scenes.

Light on purpose (numpy + OpenCV, no torch) so that the HTTP service can use it.
``admap.data.synthetic`` is imported on demand. Official datasets: ``NuScenesDataset`` /
``AV2Dataset`` read the converters' info pickles, ``admap.data.official_format`` the GT and
submission JSON files.
"""
from admap.config.constants import IMAGENET_MEAN, IMAGENET_STD, INPUT_NAMES, MAP_CLASSES
from admap.data.av2 import AV2Dataset
from admap.data.frame import (
    CAMERA_NAMES,
    FrameError,
    MapElement,
    SensorFrame,
    decode_frame,
    encode_frame,
    gt_from_json,
    gt_to_json,
    rigid_inverse,
)
from admap.data.nuscenes import NuScenesDataset
from admap.data.preprocess import lidar2img, preprocess, resize_matrix

__all__ = [
    "CAMERA_NAMES",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "INPUT_NAMES",
    "MAP_CLASSES",
    "AV2Dataset",
    "FrameError",
    "MapElement",
    "NuScenesDataset",
    "SensorFrame",
    "decode_frame",
    "encode_frame",
    "gt_from_json",
    "gt_to_json",
    "lidar2img",
    "preprocess",
    "resize_matrix",
    "rigid_inverse",
]
