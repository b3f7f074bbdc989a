"""SensorFrame: directory round trip, byte-level encode/decode, validation messages."""
import json
import math

import numpy as np
import pytest

from admap.data.frame import (
    CAMERA_NAMES,
    FrameError,
    MapElement,
    SensorFrame,
    decode_frame,
    encode_frame,
    rigid_inverse,
)


def yaw_pose(yaw_deg, t):
    a = math.radians(yaw_deg)
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    m = np.eye(4)
    m[:3, :3] = rz @ base
    m[:3, 3] = t
    return m


def small_frame(seed=0, h=48, w=64, with_gt=True) -> SensorFrame:
    rng = np.random.default_rng(seed)
    images = {n: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for n in CAMERA_NAMES}
    k = np.array([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])
    yaws = [0, -55, 55, 180, 110, -110]
    lidar = np.eye(4)
    lidar[:3, :3] = np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]])
    lidar[:3, 3] = [0.94, 0.0, 1.84]
    pts = rng.normal(0, 10, (1000, 5)).astype(np.float32)
    gt = [MapElement("divider", np.array([[0.0, -10], [0.5, 0.0], [1.0, 10.0]])),
          MapElement("ped_crossing", np.array([[-3.0, 5], [3, 5], [3, 8], [-3, 8], [-3, 5]]))] if with_gt else None
    return SensorFrame(images=images, intrinsics={n: k.copy() for n in CAMERA_NAMES},
                       camera2ego={n: yaw_pose(y, (1.0, 0.0, 1.5)) for n, y in zip(CAMERA_NAMES, yaws)},
                       lidar2ego=lidar, points=pts, gt=gt, frame_id="tiny")


def test_png_round_trip_is_exact(tmp_path):
    f = small_frame()
    f.save(tmp_path / "f", image_format="png")
    g = SensorFrame.load(tmp_path / "f")
    assert g.camera_names == CAMERA_NAMES
    for n in CAMERA_NAMES:
        assert np.array_equal(g.images[n], f.images[n])
        assert np.array_equal(g.intrinsics[n], f.intrinsics[n])
        assert np.array_equal(g.camera2ego[n], f.camera2ego[n])
    assert np.array_equal(g.lidar2ego, f.lidar2ego)
    assert g.points.dtype == np.float32
    assert np.array_equal(g.points, f.points)
    assert g.frame_id == "tiny"
    assert [e.cls for e in g.gt] == ["divider", "ped_crossing"]
    assert np.allclose(g.gt[0].points, f.gt[0].points)


def test_directory_layout(tmp_path):
    small_frame().save(tmp_path / "f")
    names = sorted(p.name for p in (tmp_path / "f").iterdir())
    assert names == sorted([n + ".jpg" for n in CAMERA_NAMES] + ["calibration.json", "points.bin", "gt.json"])
    calib = json.loads((tmp_path / "f" / "calibration.json").read_text())
    assert set(calib) == {"cameras", "lidar2ego"}
    assert set(calib["cameras"]["CAM_FRONT"]) == {"intrinsics", "camera2ego"}
    raw = np.fromfile(tmp_path / "f" / "points.bin", dtype="<f4")
    assert raw.size == 1000 * 5


def test_jpeg_round_trip_is_close(tmp_path):
    f = small_frame()
    f.images = {n: np.full_like(img, 120) + (np.arange(64, dtype=np.uint8)[None, :, None])
                for n, img in f.images.items()}
    f.save(tmp_path / "f", image_format="jpg", jpeg_quality=95)
    g = SensorFrame.load(tmp_path / "f")
    for n in CAMERA_NAMES:
        assert np.abs(g.images[n].astype(int) - f.images[n].astype(int)).mean() < 2.0


def test_no_gt_and_frame_id_from_directory(tmp_path):
    small_frame(with_gt=False).save(tmp_path / "scene_7")
    g = SensorFrame.load(tmp_path / "scene_7")
    assert g.gt is None
    assert g.frame_id == "scene_7"


def test_bytes_round_trip_and_subset_of_cameras():
    f = small_frame()
    files = encode_frame(f, image_format="png")
    g = decode_frame(files)
    assert np.array_equal(g.points, f.points)
    two = {k: v for k, v in files.items() if not k.startswith("CAM_BACK")}
    calib = json.loads(two["calibration.json"])
    calib["cameras"] = {n: c for n, c in calib["cameras"].items() if not n.startswith("CAM_BACK")}
    two["calibration.json"] = json.dumps(calib).encode()
    g = decode_frame(two, required_cameras=["CAM_FRONT"])
    assert g.camera_names == ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT")


def test_lidar2image_composes_the_calibration():
    f = small_frame()
    n = "CAM_FRONT_LEFT"
    p = np.array([2.0, 12.0, -1.84, 1.0])
    k4 = np.eye(4)
    k4[:3, :3] = f.intrinsics[n]
    want = k4 @ np.linalg.inv(f.camera2ego[n]) @ f.lidar2ego @ p
    assert np.allclose(f.lidar2image(n) @ p, want)
    assert np.allclose(rigid_inverse(f.camera2ego[n]) @ f.camera2ego[n], np.eye(4))


def _mutate(frame, what):
    k = "CAM_FRONT"
    if what == "intrinsics_shape":
        frame.intrinsics[k] = np.eye(3)[:, :2]
    elif what == "intrinsics_nan":
        frame.intrinsics[k] = frame.intrinsics[k].copy()
        frame.intrinsics[k][0, 2] = np.nan
    elif what == "intrinsics_singular":
        frame.intrinsics[k] = frame.intrinsics[k].copy()
        frame.intrinsics[k][0, 0] = 0.0
    elif what == "intrinsics_not_pinhole":
        frame.intrinsics[k] = frame.intrinsics[k].copy()
        frame.intrinsics[k][2] = [0.1, 0, 1]
    elif what == "camera2ego_scaled":
        frame.camera2ego[k] = frame.camera2ego[k] @ np.diag([2.0, 1, 1, 1])
    elif what == "camera2ego_reflection":
        frame.camera2ego[k] = frame.camera2ego[k] @ np.diag([-1.0, 1, 1, 1])
    elif what == "camera2ego_bottom":
        frame.camera2ego[k] = frame.camera2ego[k].copy()
        frame.camera2ego[k][3, 0] = 1.0
    elif what == "lidar2ego_shape":
        frame.lidar2ego = np.eye(3)
    elif what == "missing_camera":
        del frame.images["CAM_BACK"], frame.intrinsics["CAM_BACK"], frame.camera2ego["CAM_BACK"]
    elif what == "missing_calibration":
        del frame.intrinsics["CAM_BACK"]
    elif what == "points_shape":
        frame.points = frame.points[:, :4]
    elif what == "points_nan":
        frame.points = frame.points.copy()
        frame.points[3, 1] = np.inf
    elif what == "image_gray":
        frame.images[k] = frame.images[k][..., 0]
    elif what == "image_float":
        frame.images[k] = frame.images[k].astype(np.float32)
    elif what == "gt_class":
        frame.gt[0].cls = "lane"
    elif what == "gt_points":
        frame.gt[0].points = frame.gt[0].points[:1]
    return frame


@pytest.mark.parametrize(("what", "field", "words"), [
    ("intrinsics_shape", "cameras.CAM_FRONT.intrinsics", "3x3"),
    ("intrinsics_nan", "cameras.CAM_FRONT.intrinsics", "NaN"),
    ("intrinsics_singular", "cameras.CAM_FRONT.intrinsics", "invertible"),
    ("intrinsics_not_pinhole", "cameras.CAM_FRONT.intrinsics", "[0, 0, 1]"),
    ("camera2ego_scaled", "cameras.CAM_FRONT.camera2ego", "rotation"),
    ("camera2ego_reflection", "cameras.CAM_FRONT.camera2ego", "det = 1"),
    ("camera2ego_bottom", "cameras.CAM_FRONT.camera2ego", "last row"),
    ("lidar2ego_shape", "lidar2ego", "4x4"),
    ("missing_camera", "cameras", "CAM_BACK"),
    ("missing_calibration", "calibration.cameras", "CAM_BACK"),
    ("points_shape", "points", "N x 5"),
    ("points_nan", "points", "NaN"),
    ("image_gray", "images.CAM_FRONT", "H x W x 3"),
    ("image_float", "images.CAM_FRONT", "uint8"),
    ("gt_class", "gt.elements[0].class", "divider"),
    ("gt_points", "gt.elements[0].points", "K >= 2"),
])
def test_validation_names_field_and_form(what, field, words):
    with pytest.raises(FrameError) as err:
        _mutate(small_frame(), what).validate()
    assert err.value.field == field
    assert words in str(err.value)


def _files():
    return encode_frame(small_frame(), image_format="png")


@pytest.mark.parametrize(("edit", "field", "words"), [
    (lambda f: f.pop("calibration.json"), "calibration.json", "missing"),
    (lambda f: f.update({"calibration.json": b"{nope"}), "calibration.json", "JSON"),
    (lambda f: f.update({"calibration.json": b'{"cameras": {}}'}), "calibration.json", "lidar2ego"),
    (lambda f: f.update({"points.bin": b"\0" * 21}), "points.bin", "20 bytes per point"),
    (lambda f: f.update({"CAM_FRONT.png": b"not an image"}), "images.CAM_FRONT", "readable"),
    (lambda f: f.update({"gt.json": b'{"elements": [{"class": "divider"}]}'}), "gt.elements[0]", "points"),
])
def test_decode_errors(edit, field, words):
    files = _files()
    edit(files)
    with pytest.raises(FrameError) as err:
        decode_frame(files)
    assert err.value.field == field
    assert words in str(err.value)


def test_load_rejects_non_directory(tmp_path):
    with pytest.raises(FrameError, match="not a directory"):
        SensorFrame.load(tmp_path / "absent")


def test_constants_agree_with_model_config():
    from admap import data
    from admap.config import presets as config
    from admap.data.preprocess import IMAGENET_MEAN, IMAGENET_STD
    assert data.CAMERA_NAMES == config.NUSCENES_CAMERAS
    assert data.MAP_CLASSES == config.MAP_CLASSES
    assert IMAGENET_MEAN == config.IMAGENET_MEAN
    assert IMAGENET_STD == config.IMAGENET_STD
