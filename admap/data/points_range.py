"""The official point range filter (``CustomPointsRangeFilter``), the last step of the lidar pipeline.

mmdetection3d's ``in_range_3d`` keeps a point when ``lo < p < hi`` on x, y and z: strict on
*both* sides, compared in float32 (the points' dtype). The model's voxel grid is half-open
and its cell index is a float32 division, so leaving the filter to the voxelizer keeps the
points exactly on a lower bound (and, by rounding, some on an upper one) that the official
pipeline removes; the dataset readers apply this filter where the official pipelines do.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from admap.data.frame import FrameError

NUSCENES_POINT_CLOUD_RANGE = (-15.0, -30.0, -5.0, 15.0, 30.0, 3.0)
AV2_POINT_CLOUD_RANGE = (-30.0, -15.0, -5.0, 30.0, 15.0, 3.0)


def check_range(point_cloud_range, where: str = "point_cloud_range") -> tuple[float, ...]:
    """``[x_lo, y_lo, z_lo, x_hi, y_hi, z_hi]`` as six finite floats with ``lo < hi``."""
    try:
        r = tuple(float(v) for v in point_cloud_range)
    except (TypeError, ValueError):
        raise FrameError(where, f"expected [x_lo, y_lo, z_lo, x_hi, y_hi, z_hi], got {point_cloud_range!r}") from None
    if len(r) != 6 or not np.isfinite(r).all() or not all(r[i] < r[i + 3] for i in range(3)):
        raise FrameError(where, f"expected [x_lo, y_lo, z_lo, x_hi, y_hi, z_hi] with lo < hi, got {list(r)}")
    return r


def in_range_mask(points: np.ndarray, point_cloud_range: Sequence[float]) -> np.ndarray:
    """Boolean mask of the points strictly inside the range (``lo < p < hi``, float32 compares)."""
    r = np.asarray(check_range(point_cloud_range), dtype=np.float32)
    xyz = np.asarray(points)[:, :3].astype(np.float32, copy=False)
    return ((xyz > r[:3]) & (xyz < r[3:])).all(axis=1)


def points_range_filter(points: np.ndarray, point_cloud_range: Sequence[float] | None) -> np.ndarray:
    """The points strictly inside ``point_cloud_range``, order kept (``None``: all of them)."""
    if point_cloud_range is None:
        return points
    return points[in_range_mask(points, point_cloud_range)]
