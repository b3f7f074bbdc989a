"""preprocess(): deploy-input names, shapes, normalisation, padding and img_aug_matrix consistency."""
import cv2
import numpy as np
import pytest

from admap.data import CAMERA_NAMES, INPUT_NAMES, FrameError, lidar2img, preprocess
from admap.data.preprocess import IMAGENET_MEAN, IMAGENET_STD, resize_matrix
from tests.data.test_frame import small_frame


def full_size_frame(seed=0):
    f = small_frame(seed, h=900, w=1600)
    for n in CAMERA_NAMES:
        k = np.array([[1260.0, 0, 800], [0, 1260.0, 450], [0, 0, 1]])
        f.intrinsics[n] = k
    return f


@pytest.fixture(scope="module")
def frame():
    return full_size_frame()


@pytest.fixture(scope="module")
def inputs(frame):
    return preprocess(frame)


def test_names_shapes_dtypes(inputs, frame):
    assert tuple(inputs) == INPUT_NAMES
    assert inputs["img"].shape == (1, 6, 3, 480, 800)
    assert inputs["camera2ego"].shape == (1, 6, 4, 4)
    assert inputs["camera_intrinsics"].shape == (1, 6, 4, 4)
    assert inputs["img_aug_matrix"].shape == (1, 6, 4, 4)
    assert inputs["lidar2ego"].shape == (1, 4, 4)
    assert inputs["points"].shape == (1000, 5)
    assert all(v.dtype == np.float32 for v in inputs.values())
    k4 = np.pad(frame.intrinsics["CAM_FRONT"], (0, 1)) + np.diag([0, 0, 0, 1])
    assert np.allclose(inputs["camera_intrinsics"][0, 0], k4)
    assert np.array_equal(inputs["img_aug_matrix"][0, 3], np.diag([0.5, 0.5, 1, 1]).astype(np.float32))
    assert np.allclose(inputs["lidar2ego"][0], frame.lidar2ego)


def test_normalised_resized_and_zero_padded(inputs, frame):
    raw = frame.images["CAM_BACK"].astype(np.float32)
    want = cv2.resize((raw - np.float32(IMAGENET_MEAN)) / np.float32(IMAGENET_STD), (800, 450),
                      interpolation=cv2.INTER_LINEAR)
    got = inputs["img"][0, 3].transpose(1, 2, 0)
    assert np.allclose(got[:450], want, atol=1e-5)
    assert np.all(got[450:] == 0)
    block = raw[100:102, 200:202].mean((0, 1))
    assert np.allclose(got[50, 100], (block - np.float32(IMAGENET_MEAN)) / np.float32(IMAGENET_STD), atol=1e-4)


def test_camera_order_follows_camera_names(frame, inputs):
    rev = tuple(reversed(CAMERA_NAMES))
    r = preprocess(frame, camera_names=rev)
    assert np.array_equal(r["img"][0, 0], inputs["img"][0, 5])
    assert np.array_equal(r["camera2ego"][0, 0], inputs["camera2ego"][0, 5])


def test_explicit_padded_size_and_scale(frame):
    r = preprocess(frame, image_size=(512, 832))
    assert r["img"].shape[-2:] == (512, 832)
    r = preprocess(frame, camera_names=["CAM_FRONT"], scale=1.0)
    assert r["img"].shape == (1, 1, 3, 928, 1600)
    assert np.array_equal(r["img_aug_matrix"][0, 0], np.eye(4, dtype=np.float32))
    with pytest.raises(FrameError, match="does not fit"):
        preprocess(frame, image_size=(448, 800))
    with pytest.raises(FrameError) as err:
        preprocess(frame, camera_names=["CAM_FRONT", "CAM_NOSE"])
    assert err.value.field == "cameras"


def test_resize_matrix():
    m = resize_matrix(0.25)
    assert m.dtype == np.float32
    assert np.array_equal(np.diag(m), [0.25, 0.25, 1, 1])


@pytest.mark.parametrize("camera", ["CAM_FRONT", "CAM_BACK_LEFT"])
def test_projected_point_lands_on_the_same_content(camera):
    """A bright marker drawn where a ground point projects in the raw image ends up, after
    preprocessing, where lidar2img (img_aug @ K @ inv(camera2ego) @ lidar2ego) puts it."""
    f = full_size_frame(seed=1)
    ci = CAMERA_NAMES.index(camera)
    ego = np.array([[9.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-9.0, 0.0, 0.0], [0.0, 0.0, 0.0],
                    [-4.0, 6.0, 0.0], [0.0, 0.0, 0.0]])[ci]
    lidar_pt = np.linalg.inv(f.lidar2ego) @ np.append(ego, 1.0)
    raw = f.lidar2image(camera) @ lidar_pt
    u, v = raw[:2] / raw[2]
    assert 50 < u < 1550
    assert 50 < v < 850
    img = np.zeros((900, 1600, 3), np.uint8)
    cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), 12 * 16, (255, 255, 255), -1, cv2.LINE_AA, 4)
    f.images[camera] = img
    r = preprocess(f)
    net = lidar2img(r)[0, ci] @ lidar_pt
    nu, nv = net[:2] / net[2]
    assert abs(nu - 0.5 * u) < 1e-3
    assert abs(nv - 0.5 * v) < 1e-3
    plane = r["img"][0, ci, 0, :450, :800]
    w = plane - plane.min()
    ys, xs = np.mgrid[: w.shape[0], : w.shape[1]]
    cu, cv = (w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()
    # pixel-centre convention of a 2x bilinear resize: net = (raw + 0.5) / 2 - 0.5
    assert abs(cu - ((u + 0.5) / 2 - 0.5)) < 0.1
    assert abs(cv - ((v + 0.5) / 2 - 0.5)) < 0.1
    assert abs(cu - nu) < 0.5
    assert abs(cv - nv) < 0.5
