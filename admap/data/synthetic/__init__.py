"""Deterministic synthetic road scenes: six camera images, a lidar sweep stack, map ground truth.

A scene (:mod:`.scene`: a road layout in the lidar frame) is painted into one top-down raster
(:mod:`.raster`) that serves both sensors: the cameras (:mod:`.cameras`) and the lidar
(:mod:`.lidar`, the one lidar simulator of the project). :func:`generate_frame` (:mod:`.frames`)
draws a whole frame from ``numpy.random.default_rng([seed, index])``. Ground truth
(``divider``, ``ped_crossing`` as closed polygons, ``boundary``) is clipped to the perception
range x in [-15, 15], y in [-30, 30].

CLI: ``python -m admap.data.synthetic --out DIR --seed S --count K`` (:mod:`.cli`).
"""
from admap.data.synthetic.cameras import SYNTHETIC_CAMERAS
from admap.data.synthetic.frames import generate_frame, write_frames
from admap.data.synthetic.scene import LAYOUTS

__all__ = ["LAYOUTS", "SYNTHETIC_CAMERAS", "generate_frame", "write_frames"]
