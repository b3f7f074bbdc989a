"""The official range filter: strict on both sides, applied by the dataset readers."""
import numpy as np
import pytest

from admap.data.frame import FrameError
from admap.data.nuscenes import NuScenesDataset
from admap.data.points_range import NUSCENES_POINT_CLOUD_RANGE, in_range_mask, points_range_filter
from tests.data.tiny_datasets import shared_nuscenes

R = NUSCENES_POINT_CLOUD_RANGE


def _cloud():
    lo, hi = np.float32(R[:3]), np.float32(R[3:])
    rows = [[0.0, 0.0, 0.0]]
    for axis in range(3):
        for v in (lo[axis], hi[axis], np.nextafter(lo[axis], np.float32(0)), np.nextafter(hi[axis], np.float32(0)),
                  np.nextafter(lo[axis], np.float32(-100)), np.nextafter(hi[axis], np.float32(100))):
            p = [0.0, 0.0, 0.0]
            p[axis] = float(v)
            rows.append(p)
    pts = np.zeros((len(rows), 5), np.float32)
    pts[:, :3] = rows
    pts[:, 3] = np.arange(len(rows))
    return pts


def test_strict_on_both_sides_in_float32():
    pts = _cloud()
    kept = points_range_filter(pts, R)
    # per axis: on lo, on hi, just inside lo, just inside hi, just outside lo, just outside hi
    assert kept[:, 3].tolist() == [0.0] + [float(1 + 6 * a + j) for a in range(3) for j in (2, 3)]
    assert points_range_filter(pts, None) is pts
    mask = in_range_mask(pts.astype(np.float64), R)
    np.testing.assert_array_equal(mask, np.isin(pts[:, 3], kept[:, 3]))


def test_bad_ranges_are_named():
    with pytest.raises(FrameError, match=r"point_cloud_range: expected \[x_lo, y_lo, z_lo, x_hi, y_hi, z_hi\] "
                                         r"with lo < hi, got \[1.0, 0.0, 0.0, 0.0, 1.0, 1.0\]"):
        points_range_filter(_cloud(), (1, 0, 0, 0, 1, 1))
    with pytest.raises(FrameError, match="point_cloud_range: expected"):
        points_range_filter(_cloud(), "all")


def test_the_nuscenes_reader_applies_the_filter_the_config_gives():
    tiny = shared_nuscenes()
    full = NuScenesDataset(tiny.root, tiny.info, point_cloud_range=None)
    ds = NuScenesDataset(tiny.root, tiny.info)
    wide = NuScenesDataset(tiny.root, tiny.info, point_cloud_range=(-50, -50, -10, 50, 50, 10))
    raw = full.frame(0).points
    got = ds.frame(0).points
    np.testing.assert_array_equal(got, raw[in_range_mask(raw, R)])
    np.testing.assert_array_equal(ds.points(0, range_filter=False), raw)
    assert 0 < len(got) < len(raw)
    assert len(got) < len(wide.frame(0).points) <= len(raw)
    xyz = got[:, :3]
    assert (xyz > np.float32(R[:3])).all()
    assert (xyz < np.float32(R[3:])).all()
