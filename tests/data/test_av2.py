import copy
import pickle

import numpy as np
import pytest

from admap.config.constants import AV2_CAMERAS
from admap.data import av2 as av2_mod
from admap.data.av2 import PAD_RGB, PAD_VALUE, AV2Dataset, pad_images
from admap.data.frame import FrameError
from tests.data.tiny_datasets import shared_av2, write_pickle


@pytest.fixture(scope="module")
def tiny():
    return shared_av2()


def test_frames_follow_the_official_av2_pipeline(tiny):
    ds = AV2Dataset(tiny.root, tiny.info)
    assert ds.tokens == [f.frame_id for f in tiny.frames]   # sorted by timestamp (the pickle is reversed)
    want = tiny.frames[0]
    got = ds.frame(want.frame_id, with_points=False)
    assert tuple(got.images) == AV2_CAMERAS
    np.testing.assert_array_equal(got.lidar2ego, np.eye(4))
    info = ds.infos[0]
    for cam in AV2_CAMERAS:
        np.testing.assert_array_equal(got.intrinsics[cam], want.intrinsics[cam])
        np.testing.assert_allclose(got.camera2ego[cam], want.camera2ego[cam], atol=1e-12)
        # the official lidar2img is K @ extrinsics (lidar = ego)
        k = np.eye(4)
        k[:3, :3] = info["cams"][cam]["intrinsics"]
        np.testing.assert_allclose(got.lidar2image(cam), k @ info["cams"][cam]["extrinsics"], atol=1e-6)
    # every ring padded to the largest H and W with RGB (0, 0, 128); the pixels themselves untouched
    assert {im.shape for im in got.images.values()} == {(900, 1600, 3)}
    front = got.images["ring_front_center"]
    np.testing.assert_array_equal(front[:, :700], want.images["ring_front_center"])
    assert (front[:, 700:] == PAD_RGB).all()
    np.testing.assert_array_equal(got.images["ring_rear_left"], want.images["ring_rear_left"])
    assert got.points.shape == (0, 5)


def test_unpadded_frames_keep_the_file_sizes(tiny):
    got = AV2Dataset(tiny.root, tiny.info, pad=False).frame(0, with_points=False)
    assert got.images["ring_front_center"].shape == (900, 700, 3)


def test_pad_images_pads_bottom_right():
    a = np.zeros((2, 3, 3), np.uint8)
    b = np.ones((4, 1, 3), np.uint8)
    out = pad_images({"a": a, "b": b})
    assert out["a"].shape == out["b"].shape == (4, 3, 3)
    assert (out["a"][:2] == 0).all()
    assert (out["a"][2:] == PAD_RGB).all()
    assert (out["b"][:, :1] == 1).all()
    assert (out["b"][:, 1:] == PAD_RGB).all()
    grey = pad_images({"a": a, "b": b}, value=128)
    assert (grey["a"][2:] == 128).all()
    canvas = pad_images({"a": a}, size=(5, 6))["a"]
    assert canvas.shape == (5, 6, 3)
    assert (canvas[:2, :3] == 0).all()
    assert (canvas[2:] == PAD_RGB).all()


def test_padding_is_blue_because_opencv_reads_pad_val_128_as_a_bgr_scalar():
    """The official loader: ``mmcv.imread`` (BGR) then ``mmcv.impad(img, shape=(2048, 2048),
    pad_val=128)``, i.e. ``cv2.copyMakeBorder(..., BORDER_CONSTANT, value=128)``. OpenCV widens
    the number 128 to the Scalar (128, 0, 0, 0): channel 0 (blue in BGR) 128, the others 0. The
    normalisation's ``to_rgb`` then makes it RGB (0, 0, 128): the official models saw blue."""
    import cv2

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 4, 3), dtype=np.uint8)
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    official_bgr = cv2.copyMakeBorder(bgr, 0, 3, 0, 5, cv2.BORDER_CONSTANT, value=PAD_VALUE)
    official_rgb = official_bgr[..., ::-1]
    ours = pad_images({"small": rgb, "full": np.zeros((9, 9, 3), np.uint8)})["small"]
    np.testing.assert_array_equal(ours, official_rgb)
    assert tuple(official_rgb[-1, -1]) == PAD_RGB == (0, 0, 128)
    assert tuple(pad_images({"small": rgb, "full": np.zeros((9, 9, 3), np.uint8)}, value=128)["small"][-1, -1]) \
        != tuple(official_rgb[-1, -1])


def test_padding_in_normalised_units_before_and_after():
    """What the network sees in the padding: grey (128, 128, 128) vs the official blue."""
    from admap.config.constants import IMAGENET_MEAN, IMAGENET_STD
    from admap.data.preprocess import normalize_image

    grey = normalize_image(np.full((1, 1, 3), 128, np.uint8), IMAGENET_MEAN, IMAGENET_STD)[0, 0]
    blue = normalize_image(np.array([[PAD_RGB]], np.uint8), IMAGENET_MEAN, IMAGENET_STD)[0, 0]
    np.testing.assert_allclose(blue - grey, [-128 / IMAGENET_STD[0], -128 / IMAGENET_STD[1], 0.0], rtol=1e-5)
    assert abs(blue - grey).max() == pytest.approx(2.2409, abs=1e-3)


def test_lidar_sweep_from_feather(tiny):
    pytest.importorskip("pyarrow")
    want = tiny.frames[1]
    got = AV2Dataset(tiny.root, tiny.info).frame(want.frame_id)
    np.testing.assert_array_equal(got.points, want.points)
    assert (got.points[:, 4] == 0).all()
    assert got.points.dtype == np.float32


def test_samples_from_the_sensor_logs_match_the_info_file(tiny):
    pytest.importorskip("pyarrow")
    logs = AV2Dataset.from_logs(tiny.root, "val")
    info = AV2Dataset(tiny.root, tiny.info)
    assert logs.tokens == info.tokens
    for token in info.tokens:
        a, b = logs.frame(token), info.frame(token)
        np.testing.assert_array_equal(a.points, b.points)
        for cam in AV2_CAMERAS:
            np.testing.assert_array_equal(a.images[cam], b.images[cam])
            np.testing.assert_allclose(a.intrinsics[cam], b.intrinsics[cam], atol=1e-9)
            np.testing.assert_allclose(a.camera2ego[cam], b.camera2ego[cam], atol=1e-9)
    np.testing.assert_allclose(logs.infos[0]["e2g_translation"], [5.0, 0.0, 0.0])
    short = AV2Dataset.from_logs(tiny.root, "val", camera_names=AV2_CAMERAS[:1]).infos
    assert len(short) == 2
    assert list(short[0]["cams"]) == ["ring_front_center"]
    with pytest.raises(FrameError, match="is not a directory of av2 logs"):
        AV2Dataset.from_logs(tiny.root, "test")


def test_lidar_without_pyarrow_is_a_clear_error(tiny, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_pyarrow(name, *args, **kwargs):
        if name.startswith("pyarrow"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pyarrow)
    with pytest.raises(FrameError, match=r"samples\[0\]\.lidar_path: .*needs pyarrow \(pip install 'admap\[av2\]'\)"):
        av2_mod.read_lidar_feather(tiny.root / "x.feather", "samples[0].lidar_path")


def test_v1_lidar_key_and_errors(tiny, tmp_path):
    data = pickle.loads(tiny.info.read_bytes())
    v1 = copy.deepcopy(data)
    for s in v1["samples"]:
        s["lidar_fpath"] = s.pop("lidar_path") + ".missing"
    ds = AV2Dataset(tiny.root, write_pickle(tmp_path / "v1.pkl", v1))
    with pytest.raises(FrameError, match=r"samples\[0\]\.lidar_fpath: file .*\.missing not found"):
        ds.frame(0)
    bad = copy.deepcopy(data)
    first = min(bad["samples"], key=lambda s: s["timestamp"])
    first["cams"]["ring_side_left"]["extrinsics"] = np.diag([2.0, 1.0, 1.0, 1.0])
    del first["cams"]["ring_rear_right"]
    ds = AV2Dataset(tiny.root, write_pickle(tmp_path / "bad.pkl", bad))
    with pytest.raises(FrameError, match=r"samples\[0\]\.cams\.ring_rear_right: camera missing"):
        ds.frame(0, with_points=False)
    first["cams"]["ring_rear_right"] = data["samples"][0]["cams"]["ring_rear_right"]
    ds = AV2Dataset(tiny.root, write_pickle(tmp_path / "bad.pkl", bad))
    with pytest.raises(FrameError, match=r"samples\[0\]\.cams\.ring_side_left\.extrinsics: expected a rigid"):
        ds.frame(0, with_points=False)
    with pytest.raises(FrameError, match=r'expected \{"samples"'):
        AV2Dataset(tiny.root, write_pickle(tmp_path / "nus.pkl", {"infos": []}))


def test_load_interval_keeps_every_nth(tiny):
    every2 = AV2Dataset(tiny.root, tiny.info, load_interval=2)
    assert every2.tokens == [tiny.frames[0].frame_id]
