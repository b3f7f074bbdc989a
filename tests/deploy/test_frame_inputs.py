"""Frames -> deploy inputs: the canvas rule of the AV2 configs (unpadded rings are padded as the
official loader pads them, RGB (0, 0, 128), before the resize)."""
import numpy as np
import pytest

from admap.config.constants import AV2_PAD_RGB
from admap.config.presets import PRESETS
from admap.data.av2 import pad_images
from admap.data.frame import SensorFrame
from admap.deploy.frame_inputs import canvas_frame, frame_inputs


def _rings(cfg, rng) -> SensorFrame:
    """The AV2 ring as it comes off the cameras: the front centre portrait, the others landscape."""
    images, intrinsics, camera2ego = {}, {}, {}
    for i, cam in enumerate(cfg.camera_names):
        hw = (2048, 1550) if i == 0 else (1550, 2048)
        images[cam] = rng.integers(0, 256, (*hw, 3), dtype=np.uint8)
        intrinsics[cam] = np.array([[1000.0, 0, hw[1] / 2], [0, 1000.0, hw[0] / 2], [0, 0, 1]])
        c2e = np.eye(4)
        c2e[:3, 3] = (1.5, 0.1 * i, 1.6)
        camera2ego[cam] = c2e
    return SensorFrame(images=images, intrinsics=intrinsics, camera2ego=camera2ego, lidar2ego=np.eye(4),
                       points=np.zeros((0, 5), np.float32))


@pytest.mark.parametrize("name", ["av2_camera", "maptrv2_av2_3d"])
def test_unpadded_av2_rings_are_padded_with_the_official_colour(name):
    """A frame of unpadded rings gives the inputs of the same frame padded by the AV2 reader (the
    official loader's canvas), not zero (mean-grey) padding after a resize of its own."""
    cfg = PRESETS[name]
    assert cfg.image_pad_rgb == AV2_PAD_RGB
    frame = _rings(cfg, np.random.default_rng(0))
    padded = SensorFrame(**{**frame.__dict__, "images": pad_images(frame.images)})
    assert {im.shape[:2] for im in padded.images.values()} == {tuple(cfg.source_image_size)}
    got = frame_inputs(frame, cfg).arrays
    want = frame_inputs(padded, cfg).arrays
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    # the right edge of a portrait ring is padding: the normalised official colour, not 0
    mean, std = np.asarray(cfg.img_mean), np.asarray(cfg.img_std)
    pad_norm = (np.asarray(AV2_PAD_RGB) - mean) / std
    edge = got["img"][0, 0, :, 10, int(cfg.image_size[1] * 0.9)]
    np.testing.assert_allclose(edge, pad_norm, atol=1e-4)
    assert np.abs(pad_norm).max() > 2.0


def test_configs_without_a_canvas_leave_images_as_they_are():
    cfg = PRESETS["tiny_camera"]
    assert cfg.image_pad_rgb is None
    rng = np.random.default_rng(1)
    h0, w0 = cfg.source_image_size
    frame = SensorFrame(
        images={c: rng.integers(0, 256, (h0 // 2, w0 // 2, 3), dtype=np.uint8) for c in cfg.camera_names},
        intrinsics={c: np.array([[400.0, 0, w0 / 4], [0, 400.0, h0 / 4], [0, 0, 1]]) for c in cfg.camera_names},
        camera2ego={c: np.eye(4) for c in cfg.camera_names}, lidar2ego=np.eye(4),
        points=np.zeros((0, 5), np.float32))
    assert canvas_frame(frame, cfg, tuple(cfg.camera_names)) is frame
    # the same half-size images under a canvas colour are padded to the source size first
    padded = canvas_frame(frame, cfg.replace(image_pad_rgb=AV2_PAD_RGB), tuple(cfg.camera_names))
    assert {im.shape[:2] for im in padded.images.values()} == {(h0, w0)}
    assert not np.array_equal(frame_inputs(frame, cfg).arrays["img"],
                              frame_inputs(padded, cfg).arrays["img"])
