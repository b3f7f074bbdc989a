"""Synthetic scenes: determinism, sensor plausibility, GT consistency, CLI."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from admap.data import CAMERA_NAMES, SensorFrame
from admap.data.synthetic import LAYOUTS, generate_frame
from admap.data.synthetic.cameras import RIG, render_camera, sample_look, sample_rig
from admap.data.synthetic.geometry import clip_polygon, clip_polyline
from admap.data.synthetic.lidar import LIDAR_MAX_RANGE, SWEEP_PERIOD, simulate_lidar
from admap.data.synthetic.raster import rasterize
from admap.data.synthetic.scene import ASPHALT, WHITE, YELLOW, sample_scene
from admap.eval import parse_frames


@pytest.fixture(scope="module")
def frame():
    return generate_frame(0)


def test_same_seed_same_frame_other_seed_differs(frame):
    again = generate_frame(0)
    for n in CAMERA_NAMES:
        assert np.array_equal(again.images[n], frame.images[n])
        assert np.array_equal(again.camera2ego[n], frame.camera2ego[n])
    assert np.array_equal(again.points, frame.points)
    assert [(e.cls, e.points.tolist()) for e in again.gt] == [(e.cls, e.points.tolist()) for e in frame.gt]
    other = generate_frame(0, index=1)
    assert not np.array_equal(other.images["CAM_FRONT"], frame.images["CAM_FRONT"])
    assert other.frame_id != frame.frame_id


def test_frame_is_valid_and_nuscenes_like(frame):
    frame.validate()
    for n in CAMERA_NAMES:
        assert frame.images[n].shape == (900, 1600, 3)
        assert frame.images[n].dtype == np.uint8
        k = frame.intrinsics[n]
        assert 780 < k[0, 0] < 1300
        assert abs(k[0, 2] - 800) < 40
        assert abs(k[1, 2] - 450) < 40
        c2e = frame.camera2ego[n]
        assert 1.4 < c2e[2, 3] < 1.7
        forward = c2e[:3, 2]
        yaw = math.degrees(math.atan2(forward[1], forward[0]))
        assert abs((yaw - RIG[n][0] + 180) % 360 - 180) < 3
    assert abs(frame.lidar2ego[2, 3] - 1.84) < 0.05
    assert np.allclose(frame.lidar2ego[:3, :3] @ [0, 1, 0], [1, 0, 0], atol=0.02)


def test_images_have_sky_above_and_road_below(frame):
    img = frame.images["CAM_FRONT"].astype(float)
    top, bottom = img[:150].mean((0, 1)), img[-150:].mean((0, 1))
    assert top[2] > top[0] + 15
    assert bottom.mean() < top.mean()
    assert img.std() > 10


def test_lidar_cloud(frame):
    p = frame.points
    assert p.shape[1] == 5
    assert len(p) >= 250_000
    lags = np.unique(p[:, 4])
    assert np.allclose(lags, SWEEP_PERIOD * np.arange(10), atol=1e-6)
    in_range = (np.abs(p[:, 0]) <= 15) & (np.abs(p[:, 1]) <= 30)
    assert 0.2 < in_range.mean() < 0.99
    ground = -frame.lidar2ego[2, 3]
    vertical = p[:, 2] > ground + 0.5
    assert vertical.sum() > 5_000
    key = p[p[:, 4] == 0]
    assert np.linalg.norm(key[:, :3], axis=1).max() <= LIDAR_MAX_RANGE + 0.1


def test_paint_is_brighter_than_asphalt_for_the_lidar():
    rng = np.random.default_rng(5)
    scene = sample_scene(rng, "junction")
    raster = rasterize(scene, rng)
    pts = simulate_lidar(scene, raster, sample_rig(rng), rng, speed=5.0)
    mat = raster.lookup(pts[:, :2].astype(np.float64))
    on_ground = np.abs(pts[:, 2] + 1.84) < 0.2
    paint = pts[on_ground & (mat == WHITE), 3]
    asphalt = pts[on_ground & (mat == ASPHALT), 3]
    assert len(paint) > 500
    assert len(asphalt) > 5000
    assert paint.mean() > 5 * asphalt.mean()


@pytest.mark.parametrize("layout", LAYOUTS)
def test_ground_truth_is_clipped_and_well_formed(layout):
    seen = set()
    for index in range(4):
        scene = sample_scene(np.random.default_rng([3, index]), layout)
        assert scene.kind == layout
        for e in scene.ground_truth():
            e.validate()
            seen.add(e.cls)
            assert np.all(np.abs(e.points[:, 0]) <= 15 + 1e-9)
            assert np.all(np.abs(e.points[:, 1]) <= 30 + 1e-9)
            if e.cls == "ped_crossing":
                assert np.array_equal(e.points[0], e.points[-1])
                assert len(e.points) >= 4
    assert {"divider", "boundary"} <= seen
    if layout == "junction":
        assert "ped_crossing" in seen


def test_clip_polyline_splits_at_the_box():
    line = np.array([[-20.0, 0.0], [0.0, 0.0], [0.0, 40.0], [5.0, 40.0], [5.0, 10.0]])
    parts = clip_polyline(line)
    assert len(parts) == 2
    assert np.allclose(parts[0], [[-15, 0], [0, 0], [0, 30]])
    assert np.allclose(parts[1], [[5, 30], [5, 10]])


def test_clip_polygon_to_box():
    ring = clip_polygon(np.array([[10.0, 0.0], [20.0, 0.0], [20.0, 4.0], [10.0, 4.0]]))
    xs = sorted(set(np.round(ring[:, 0], 9)))
    assert xs == [10.0, 15.0]


def test_painted_centre_line_is_where_the_gt_divider_projects():
    """GT and pixels agree: the yellow centre line shows up where its GT divider projects."""
    for index in range(20):
        rng = np.random.default_rng([7, index])
        scene = sample_scene(rng, "straight")
        if any(m == YELLOW for _, _, m in scene.paints):
            break
    rig, look = sample_rig(rng), sample_look(rng)
    img = render_camera(rasterize(scene, rng), rig, "CAM_FRONT", scene, look, rng).astype(int)
    yellow = (img[..., 0] + img[..., 1]) / 2 - img[..., 2]
    frame = SensorFrame(images={"CAM_FRONT": img.astype(np.uint8)}, intrinsics=rig.intrinsics,
                        camera2ego=rig.camera2ego, lidar2ego=rig.lidar2ego, points=np.zeros((0, 5), np.float32))
    proj = frame.lidar2image("CAM_FRONT")
    best = []
    for d in scene.dividers:
        if not np.all(np.diff(d[:, 1]) > 0):
            continue
        for y in (8.0, 12.0, 16.0):
            x = np.interp(y, d[:, 1], d[:, 0])
            q = proj @ np.array([x, y, -rig.lidar_height, 1.0])
            u, v = np.rint(q[:2] / q[2]).astype(int)
            if abs(x) < 12 and 10 <= u < 1590 and 10 <= v < 890:
                best.append(yellow[v - 8:v + 9, u - 8:u + 9].max())
    assert len(best) >= 3
    assert max(best) > 60
    assert np.median(best) < 60


def test_cli_writes_loadable_frames(tmp_path):
    out = tmp_path / "synth"
    r = subprocess.run([sys.executable, "-m", "admap.data.synthetic", "--out", str(out), "--seed", "2",
                        "--count", "1", "--format", "png"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    f = SensorFrame.load(out / "synth_2_0000")
    assert f.frame_id == "synth_2_0000"
    assert len(f.gt) > 0
    gt = parse_frames(json.loads((out / "ground_truth.json").read_text()), with_scores=False)
    assert list(gt) == ["synth_2_0000"]
    assert len(gt["synth_2_0000"]) == len(f.gt)
    assert np.array_equal(f.images["CAM_FRONT"], generate_frame(2).images["CAM_FRONT"])
