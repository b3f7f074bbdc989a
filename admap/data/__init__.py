"""Sensor frames on disk and in memory, their preprocessing to deploy inputs, synthetic scenes.

Light on purpose (numpy + OpenCV, no torch) so that the HTTP service can use it.
``admap.data.synthetic`` is imported on demand.
"""
from admap.config.constants import IMAGENET_MEAN, IMAGENET_STD, INPUT_NAMES
from admap.data.frame import (CAMERA_NAMES, MAP_CLASSES, FrameError, MapElement, SensorFrame, decode_frame,
                              encode_frame, gt_from_json, gt_to_json, rigid_inverse)
from admap.data.preprocess import lidar2img, preprocess, resize_matrix

__all__ = [
    "CAMERA_NAMES", "MAP_CLASSES", "FrameError", "MapElement", "SensorFrame", "decode_frame",
    "encode_frame", "gt_from_json", "gt_to_json", "rigid_inverse", "IMAGENET_MEAN", "IMAGENET_STD",
    "INPUT_NAMES", "lidar2img", "preprocess", "resize_matrix",
]
