"""GT of MapTRv2's auxiliary parts: BEV / PV masks, depth bins, one-to-many targets.

Hand-made cases use a pinhole camera looking along lidar +y (camera x = lidar x,
camera y = -lidar z, camera z = lidar y), so a point (x, y, z) has depth y and lands on
u = cx + f x / y, v = cy - f z / y.
"""
import math

import numpy as np
import pytest
import torch

from admap.config.presets import PRESETS
from admap.data.frame import MapElement
from admap.data.preprocess import lidar2img, resized_size
from admap.data.synthetic import generate_frame
from admap.deploy.frame_inputs import camera_scale, frame_inputs
from admap.training.aux_targets import (
    bev_pixels,
    bev_seg_mask,
    depth_bins,
    depth_map,
    depth_targets,
    num_depth_bins,
    pv_seg_mask,
    repeat_targets,
    resample_line,
)
from admap.training.matching import hungarian_match
from admap.training.targets import build_targets

PC = (-15.0, -30.0, -10.0, 15.0, 30.0, 10.0)
BEV = (200, 100)
DB = (1.0, 35.0, 0.5)


def forward_camera(f: float, cx: float, cy: float) -> np.ndarray:
    lidar2cam = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
    k = np.eye(4)
    k[0, 0] = k[1, 1] = f
    k[0, 2], k[1, 2] = cx, cy
    return (k @ lidar2cam)[None]


def pixels(mask: np.ndarray) -> set:
    return {(int(r), int(c)) for r, c in zip(*np.nonzero(mask))}


# ----------------------------------------------------------------------------- BEV

def test_num_depth_bins():
    assert num_depth_bins(DB) == 68


def test_bev_horizontal_line_lands_on_expected_rows():
    # y = 3.1 m -> row trunc(3.1 * 200/60 + 100) = 110; x = -6.1 / 6.1 -> cols 29 / 70
    el = MapElement("divider", np.array([[-6.1, 3.1], [6.1, 3.1]]))
    m = bev_seg_mask([el], PC, BEV)
    assert m.shape == (1, 200, 100)
    assert m.dtype == torch.float32
    assert set(np.unique(m.numpy())) == {0.0, 1.0}
    # cv2 thickness 3: a 5-row band with rounded ends around the centre row 110
    expected = set()
    for row, (c0, c1) in {108: (29, 70), 109: (28, 71), 110: (27, 72), 111: (28, 71), 112: (29, 70)}.items():
        expected |= {(row, c) for c in range(c0, c1 + 1)}
    assert pixels(m[0].numpy()) == expected


def test_bev_thickness_one_is_the_bare_line():
    el = MapElement("divider", np.array([[-6.1, 3.1], [6.1, 3.1]]))
    m = bev_seg_mask([el], PC, BEV, thickness=1)
    assert pixels(m[0].numpy()) == {(110, c) for c in range(29, 71)}


def test_bev_orientation_rows_follow_y_cols_follow_x():
    # vertical line on the right (x = 10.1 -> col 83), from the rear (y = -20.2 -> row 32)
    # to the front (y = 25.25 -> row 184): no flips
    el = MapElement("boundary", np.array([[10.1, -20.2], [10.1, 25.25]]))
    m = bev_seg_mask([el], PC, BEV, thickness=1)[0].numpy()
    assert pixels(m) == {(r, 83) for r in range(32, 185)}
    np.testing.assert_array_equal(bev_pixels(np.array([[10.1, -20.2], [10.1, 25.25], [0.0, 0.0], [-15.0, -30.0]]),
                                             PC, BEV), [[83, 32], [83, 184], [50, 100], [0, 0]])


def test_bev_pixels_general_range():
    # x in [0, 10] over 10 cols, y in [0, 20] over 20 rows: 1 m per cell, origin at the corner
    np.testing.assert_array_equal(bev_pixels(np.array([[2.5, 7.5], [9.9, 19.9]]), (0, 0, -1, 10, 20, 1), (20, 10)),
                                  [[2, 7], [9, 19]])


def test_bev_channels_and_classes():
    div = MapElement("divider", np.array([[-6.1, 3.1], [6.1, 3.1]]))
    bnd = MapElement("boundary", np.array([[10.1, -20.2], [10.1, 25.25]]))
    other = MapElement("centerline", np.array([[-10.1, -20.2], [-10.1, 25.25]]))
    one = bev_seg_mask([div, bnd, other], PC, BEV)
    three = bev_seg_mask([div, bnd, other], PC, BEV, num_seg_classes=3)
    assert three.shape == (3, 200, 100)
    assert torch.equal(three[0], bev_seg_mask([div], PC, BEV)[0])
    assert three[1].sum() == 0
    assert torch.equal(three[2], bev_seg_mask([bnd], PC, BEV)[0])
    assert torch.equal(one[0], three.amax(0))        # the centerline is not a class here
    assert bev_seg_mask([], PC, BEV).sum() == 0
    with pytest.raises(ValueError, match="num_seg_classes"):
        bev_seg_mask([div], PC, BEV, num_seg_classes=2)


# ----------------------------------------------------------------------------- PV

def test_resample_line_by_2d_arc_length():
    pts = resample_line(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), 5)
    np.testing.assert_allclose(pts, [[0, 0], [5, 0], [10, 0], [10, 5], [10, 10]])
    # z is interpolated along, the length is the x-y one
    pts3 = resample_line(np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 8.0]]), 3)
    np.testing.assert_allclose(pts3, [[0, 0, 0], [2, 0, 4], [4, 0, 8]])
    assert len(resample_line(np.array([[1.0, 2.0], [1.0, 2.0]]), 200)) == 200


PV_CAM = forward_camera(320.0, 260.0, 128.0)   # 512 x 256 network image -> 16 x 8 feature grid


def test_pv_horizontal_line_on_expected_row():
    # y = 10 m ahead at z = -1.6: v = 128 + 320 * 1.6 / 10 = 179.2 -> row 5;
    # x = -/+4.9: u = 260 -/+ 156.8 -> cols 3 .. 13
    el = MapElement("divider", np.array([[-4.9, 10.0], [4.9, 10.0]]))
    m = pv_seg_mask([el], PV_CAM, (256, 512))
    assert m.shape == (1, 1, 8, 16)
    assert m.dtype == torch.float32
    assert pixels(m[0, 0].numpy()) == {(5, c) for c in range(3, 14)}
    # a 3-D element keeps its own z: z = -1.6 is the same, z = +1.6 goes up to row 2 (76.8 / 32)
    el3 = MapElement("divider", np.array([[-4.9, 10.0, -1.6], [4.9, 10.0, -1.6]]))
    assert torch.equal(pv_seg_mask([el3], PV_CAM, (256, 512)), m)
    up = MapElement("divider", np.array([[-4.9, 10.0, 1.6], [4.9, 10.0, 1.6]]))
    assert pixels(pv_seg_mask([up], PV_CAM, (256, 512))[0, 0].numpy()) == {(2, c) for c in range(3, 14)}
    # the z argument moves 2-D elements
    assert torch.equal(pv_seg_mask([el], PV_CAM, (256, 512), z=1.6), pv_seg_mask([up], PV_CAM, (256, 512)))


def test_pv_points_behind_the_camera_are_dropped():
    # a line through the camera from 10 m ahead to 10 m behind: only the part ahead is drawn,
    # going down (v -> +inf) from row 5 at col 8 (u = 260/32 = 8.1)
    el = MapElement("divider", np.array([[0.0, 10.0], [0.0, -10.0]]))
    m = pv_seg_mask([el], PV_CAM, (256, 512))
    assert pixels(m[0, 0].numpy()) == {(5, 8), (6, 8), (7, 8)}
    # a line entirely behind draws nothing
    behind = MapElement("divider", np.array([[-4.9, -10.0], [4.9, -10.0]]))
    assert pv_seg_mask([behind], PV_CAM, (256, 512)).sum() == 0


def test_pv_dropped_points_are_bridged_like_the_official_code():
    # projection u = x / z, v = y / z (feature units), depth = z: a 3-D element at z = 1
    # for x in [2, 6] and [10, 14], at z = -1 in between (vertical z jumps, no samples on them)
    m = np.diag([32.0, 32.0, 1.0, 1.0])[None]
    pts = np.array([[2, 2.5, 1], [6, 2.5, 1], [6, 2.5, -1], [10, 2.5, -1], [10, 2.5, 1], [14, 2.5, 1]], float)
    mask = pv_seg_mask([MapElement("divider", pts)], m, (256, 512))[0, 0].numpy()
    # u = x / (1 + 1e-7) truncates 2 -> 1 and 14 -> 13; cols 6..9 come only from the segment
    # joining the last kept point before the dropped run to the first one after it
    assert pixels(mask) == {(2, c) for c in range(1, 14)}


def test_pv_channels_cameras_and_shape():
    el = MapElement("boundary", np.array([[-4.9, 10.0], [4.9, 10.0]]))
    back = forward_camera(320.0, 260.0, 128.0) @ np.diag([-1.0, -1.0, 1.0, 1.0])  # looks along -y
    cams = np.concatenate([PV_CAM, back])
    m = pv_seg_mask([el], cams, (256, 512), num_seg_classes=3)
    assert m.shape == (2, 3, 8, 16)
    assert m[0, 2].sum() == 11
    assert m[0, :2].sum() == 0
    assert m[1].sum() == 0
    # (1, N, 4, 4) as lidar2img() returns is accepted
    assert torch.equal(pv_seg_mask([el], cams[None], (256, 512)), pv_seg_mask([el], cams, (256, 512)))
    # another stride scales the projection and the grid together
    assert pv_seg_mask([el], PV_CAM, (256, 512), stride=16).shape == (1, 1, 16, 32)


# ----------------------------------------------------------------------------- depth

DEPTH_CAM = forward_camera(64.0, 64.0, 32.0)   # 128 x 64 image, 4 x 2 patches of 32


def pts(*xyz) -> np.ndarray:
    out = np.zeros((len(xyz), 5), dtype=np.float32)
    out[:, :3] = xyz
    return out


def test_depth_bins_rule():
    d = torch.tensor([0.0, 0.5, 0.99, 1.0, 1.49, 1.5, 10.0, 34.99, 35.0, math.inf, math.nan, 1e5])
    assert depth_bins(d, DB).tolist() == [-1, -1, -1, 0, 0, 1, 18, 67, -1, -1, -1, -1]
    assert depth_bins(d, DB).dtype == torch.int64
    # for d in [dmin, dmax) the rule is floor((d - dmin) / step)
    g = torch.linspace(1.0, 34.999, 997)
    assert torch.equal(depth_bins(g, DB), torch.floor((g - 1.0) / 0.5).long())


def test_point_straight_ahead_lands_in_its_cell_and_bin():
    t = depth_targets(pts((0.0, 10.0, 0.0)), DEPTH_CAM, (64, 128), DB)
    assert t.shape == (1, 2, 4)
    assert t.dtype == torch.int64
    # pixel (u, v) = (64, 32) -> patch (1, 2); (10 - 0.5) / 0.5 = 19 -> column 19 - 1 = 18
    expected = torch.full((1, 2, 4), -1)
    expected[0, 1, 2] = 18
    assert torch.equal(t, expected)


def test_points_behind_the_camera_are_dropped():
    # (0, -10, 0) has depth -10 and "projects" onto the very same pixel as (0, 10, 0)
    assert (depth_targets(pts((0.0, -10.0, 0.0)), DEPTH_CAM, (64, 128), DB) == -1).all()
    assert depth_map(pts((0.0, -10.0, 0.0)), DEPTH_CAM, (64, 128), DB).sum() == 0


def test_nearest_point_wins_per_pixel():
    far_first = pts((0.0, 20.0, 0.0), (0.0, 10.0, 0.0), (0.0, 30.0, 0.0))   # one ray, one pixel
    dm = depth_map(far_first, DEPTH_CAM, (64, 128), DB)
    assert dm.shape == (1, 64, 128)
    assert dm.dtype == torch.float32
    assert float(dm[0, 32, 64]) == 10.0
    assert int((dm > 0).sum()) == 1


def test_min_depth_per_patch():
    # (0, 10, 0) -> pixel (32, 64), (1, 20, 0) -> u = 64 + 64/20 = 67.2 -> pixel (32, 67): one patch
    dm = depth_map(pts((1.0, 20.0, 0.0), (0.0, 10.0, 0.0)), DEPTH_CAM, (64, 128), DB)
    assert float(dm[0, 32, 67]) == 20.0
    assert float(dm[0, 32, 64]) == 10.0
    assert int(depth_targets(pts((1.0, 20.0, 0.0), (0.0, 10.0, 0.0)), DEPTH_CAM, (64, 128), DB)[0, 1, 2]) == 18
    assert int(depth_targets(pts((1.0, 20.0, 0.0)), DEPTH_CAM, (64, 128), DB)[0, 1, 2]) == 38


def test_depth_range_rounding_and_valid_region():
    t = lambda p, **kw: depth_targets(pts(p), DEPTH_CAM, (64, 128), DB, **kw)
    assert int(t((0.0, 1.0, 0.0))[0, 1, 2]) == 0                 # d = dmin: first bin
    assert int(t((0.0, 34.99, 0.0))[0, 1, 2]) == 67              # last bin
    assert (t((0.0, 35.0, 0.0)) == -1).all()                     # d = dmax: out
    assert (t((0.0, 0.99, 0.0)) == -1).all()                     # d < dmin: out
    # u = 64 + 64 * 4.921875 / 10 = 95.5 rounds half to even to 96: patch column 3
    assert int(t((4.921875, 10.0, 0.0))[0, 1, 3]) == 18
    # v = 32 + 64 * 2.8 / 10 = 49.92 -> row 50: in the padded image, outside a 48-row valid one
    assert int(t((0.0, 10.0, -2.8))[0, 1, 2]) == 18
    assert (t((0.0, 10.0, -2.8), valid_hw=(48, 128)) == -1).all()
    # outside the image entirely
    assert (t((100.0, 10.0, 0.0)) == -1).all()
    with pytest.raises(ValueError, match="multiple of stride"):
        depth_targets(pts((0.0, 10.0, 0.0)), DEPTH_CAM, (60, 128), DB)


def test_depth_targets_several_cameras_and_no_points():
    cams = np.concatenate([DEPTH_CAM, DEPTH_CAM @ np.diag([-1.0, -1.0, 1.0, 1.0])])
    t = depth_targets(pts((0.0, 10.0, 0.0), (0.0, -20.0, 0.0)), cams, (64, 128), DB)
    assert t.shape == (2, 2, 4)
    assert int(t[0, 1, 2]) == 18
    assert int(t[1, 1, 2]) == 38
    assert int((t >= 0).sum()) == 2
    assert (depth_targets(np.zeros((0, 5), np.float32), cams, (64, 128), DB) == -1).all()


# ----------------------------------------------------------------------------- one-to-many

def make_targets():
    els = [MapElement("divider", np.array([[0.0, 0.0], [5.0, 0.0]])),
           MapElement("boundary", np.array([[-5.0, -10.0], [-5.0, 10.0], [-4.0, 12.0]])),
           MapElement("ped_crossing", np.array([[1.0, 1.0], [3.0, 1.0], [3.0, 4.0], [1.0, 4.0], [1.0, 1.0]]))]
    return build_targets(els, ("divider", "ped_crossing", "boundary"), PC, num_pts=20)


def test_repeat_targets_order_and_shapes():
    t = make_targets()
    g, kk = t.num_gt, t.perms.shape[1]
    r = repeat_targets(t, 3)
    assert r.num_gt == 3 * g
    assert r.labels.tolist() == t.labels.tolist() * 3           # list repetition, not interleaved
    assert r.points.shape == (3 * g, 20, 2)
    assert r.perms.shape == (3 * g, kk, 20, 2)
    assert r.perm_valid.shape == (3 * g, kk)
    assert r.closed.shape == (3 * g,)
    for j in range(3):
        rows = slice(j * g, (j + 1) * g)
        for name in ("labels", "points", "perms", "perm_valid", "closed"):
            assert torch.equal(getattr(r, name)[rows], getattr(t, name)), name
    assert torch.equal(r.perms[:, 0], r.points)
    assert torch.equal(repeat_targets(t, 1).perms, t.perms)
    batch = repeat_targets([t, t], 2)
    assert isinstance(batch, list)
    assert [b.num_gt for b in batch] == [2 * g, 2 * g]
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match=f"k must be a positive integer, got {bad!r}"):
            repeat_targets(t, bad)
    with pytest.raises(TypeError):
        repeat_targets({"labels": t.labels}, 2)


def test_repeated_targets_match_every_copy():
    t = make_targets()
    r = repeat_targets(t, 2)
    q = 8
    torch.manual_seed(0)
    m = hungarian_match(torch.randn(q, 3), torch.rand(q, 20, 2), r)
    assert m.num_matched == 2 * t.num_gt
    assert sorted((m.gt_idx % t.num_gt).tolist()) == sorted(list(range(t.num_gt)) * 2)
    assert (m.order_idx < r.perm_valid.sum(1)[m.gt_idx]).all()


# ----------------------------------------------------------------------------- synthetic frame

@pytest.fixture(scope="module")
def synth():
    cfg = PRESETS["tiny_fusion"]
    frame = generate_frame(0)
    arrays = frame_inputs(frame, cfg).arrays
    return cfg, frame, arrays, lidar2img(arrays)[0]


def test_synthetic_bev_mask_covers_gt(synth):
    cfg, frame, _, _ = synth
    m = bev_seg_mask(frame.gt, cfg.pc_range, (cfg.bev_h, cfg.bev_w))
    assert m.shape == (1, cfg.bev_h, cfg.bev_w)
    assert m.sum() > 0
    on = m[0].numpy() > 0
    drawn = set()
    for el in frame.gt:
        cr = bev_pixels(el.points, cfg.pc_range, (cfg.bev_h, cfg.bev_w))
        inside = (cr[:, 0] >= 0) & (cr[:, 0] < cfg.bev_w) & (cr[:, 1] >= 0) & (cr[:, 1] < cfg.bev_h)
        assert on[cr[inside, 1], cr[inside, 0]].all()
        dense = bev_pixels(resample_line(el.points, 2000), cfg.pc_range, (cfg.bev_h, cfg.bev_w))
        drawn |= {(int(r), int(c)) for c, r in dense}
    # and nothing far from a polyline: every mask pixel is within 2 cells of a GT sample
    rows, cols = np.nonzero(on)
    near = np.array([min(max(abs(r - a), abs(c - b)) for a, b in drawn) for r, c in zip(rows, cols)])
    assert near.max() <= 2
    per_class = bev_seg_mask(frame.gt, cfg.pc_range, (cfg.bev_h, cfg.bev_w), num_seg_classes=3)
    assert torch.equal(per_class.amax(0), m[0])


def test_synthetic_pv_mask_where_cameras_see_road(synth):
    cfg, frame, _, l2i = synth
    ph, pw = cfg.image_size
    s = cfg.feat_down_sample
    m = pv_seg_mask(frame.gt, l2i, (ph, pw), stride=s)
    assert m.shape == (len(cfg.camera_names), 1, ph // s, pw // s)
    assert m[cfg.camera_names.index("CAM_FRONT")].sum() > 0
    seen = 0
    for cam, name in enumerate(cfg.camera_names):
        # independent projection: the frame's own raw-image calibration times the resize
        scale = camera_scale(cfg, frame.images[name].shape[:2])
        proj = np.diag([scale / s, scale / s, 1.0, 1.0]) @ frame.lidar2image(name)
        for el in frame.gt:
            line = resample_line(el.points, 200)
            xyz1 = np.concatenate([line, np.full((200, 1), -1.6), np.ones((200, 1))], 1)
            p = xyz1 @ proj.T
            p = p[p[:, 2] > 0]
            uv = (p[:, :2] / (p[:, 2:3] + 1e-7)).astype(np.int64)
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < pw // s) & (uv[:, 1] >= 0) & (uv[:, 1] < ph // s)
            if ok.any():
                seen += 1
                # every resampled point that lands on the grid is drawn
                assert (m[cam, 0].numpy()[uv[ok, 1], uv[ok, 0]] == 1).all(), name
    assert seen > 0


def test_synthetic_depth_targets(synth):
    cfg, frame, arrays, l2i = synth
    ph, pw = cfg.image_size
    s = cfg.feat_down_sample
    d = num_depth_bins(cfg.dbound)
    valid_hw = resized_size(cfg.source_image_size, cfg.image_scale)
    t = depth_targets(arrays["points"], l2i, (ph, pw), cfg.dbound, stride=s, valid_hw=valid_hw)
    assert t.shape == (len(cfg.camera_names), ph // s, pw // s)
    assert t.dtype == torch.int64
    valid = t >= 0
    assert valid.any()
    assert (t[valid] < d).all()
    assert (t[~valid] == -1).all()
    for cam, name in enumerate(cfg.camera_names):
        scale = camera_scale(cfg, frame.images[name].shape[:2])
        proj = np.diag([scale, scale, 1.0, 1.0]) @ frame.lidar2image(name)
        xyz1 = np.concatenate([frame.points[:, :3].astype(np.float64), np.ones((len(frame.points), 1))], 1)
        p = xyz1 @ proj.T
        dep = p[:, 2]
        keep = (dep >= cfg.dbound[0]) & (dep < cfg.dbound[1])
        u, v = np.rint(p[keep, 0] / dep[keep]), np.rint(p[keep, 1] / dep[keep])
        ok = (u >= 0) & (u < valid_hw[1]) & (v >= 0) & (v < valid_hw[0])
        cells = np.full((ph // s, pw // s), np.inf)
        np.minimum.at(cells, ((v[ok] // s).astype(int), (u[ok] // s).astype(int)), dep[keep][ok])
        hit = np.isfinite(cells)
        # valid exactly where lidar points project, with the bin of the nearest one
        np.testing.assert_array_equal(valid[cam].numpy(), hit, err_msg=name)
        np.testing.assert_array_equal(t[cam].numpy()[hit], np.floor((cells[hit] - 1.0) / 0.5).astype(int))
