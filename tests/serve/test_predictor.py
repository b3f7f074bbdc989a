"""The service's model side in process: inputs exactly as admap.data.preprocess makes them,
the image-size rule, the empty-cloud rule, output checks, image header sniffing."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from admap.data import decode_frame, lidar2img, preprocess
from admap.deploy.frame_inputs import camera_scale
from serve.images import ImageHeaderError, sniff_image
from serve.predictor import Predictor
from serve.settings import Settings


@pytest.fixture(scope="module")
def predictor(fusion_model) -> Predictor:
    # one thread: answers are compared bit for bit
    return Predictor(Settings(model_dir=str(fusion_model), threads=1).check())


def _files(frame_files):
    return {k: v for k, v in frame_files.items() if k != "gt.json"}


def test_inputs_are_admap_preprocess_with_manifest_recipe(predictor, frames):
    files = _files(frames[0])
    got = predictor.prepare(files).inputs
    cfg = predictor.manifest["config"]
    frame = decode_frame(files, cfg["camera_names"])
    want = preprocess(frame, cfg["camera_names"], tuple(cfg["image_size"]), cfg["image_scale"],
                      cfg["img_mean"], cfg["img_std"])
    assert sorted(got) == sorted(want)
    for k in want:
        assert got[k].dtype == np.float32, k
        assert got[k].shape == want[k].shape, k
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    spec = {s["name"]: s["shape"] for s in predictor.manifest["inputs"]}
    for k, shape in spec.items():
        assert all(isinstance(d, str) or d == n for d, n in zip(shape, got[k].shape)), (k, shape, got[k].shape)


def _resized(files, sizes: dict) -> dict:
    """Frame files with some cameras resized to (W, H) and their intrinsics scaled to match."""
    out = dict(files)
    cal = json.loads(files["calibration.json"])
    for cam, (w, h) in sizes.items():
        img = cv2.imdecode(np.frombuffer(files[f"{cam}.jpg"], np.uint8), cv2.IMREAD_COLOR)
        k = np.asarray(cal["cameras"][cam]["intrinsics"])
        k[0] *= w / img.shape[1]
        k[1] *= h / img.shape[0]
        cal["cameras"][cam]["intrinsics"] = k.tolist()
        out[f"{cam}.jpg"] = cv2.imencode(".png", cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA))[1].tobytes()
    out["calibration.json"] = json.dumps(cal).encode()
    return out


def test_image_size_rule(predictor):
    cfg = predictor.cfg
    s = cfg.image_scale
    assert camera_scale(cfg, (900, 1600)) == s
    assert camera_scale(cfg, (450, 800)) == pytest.approx(2 * s)
    assert camera_scale(cfg, (480, 640)) == pytest.approx(s * 900 / 480)
    assert camera_scale(cfg, (1800, 1600)) == pytest.approx(s * 0.5)


def test_half_resolution_keeps_the_geometry(predictor, frames):
    files = _files(frames[0])
    full = predictor.prepare(files).inputs
    cams = predictor.camera_names
    half = predictor.prepare(_resized(files, {c: (800, 450) for c in cams})).inputs
    np.testing.assert_allclose(lidar2img(half), lidar2img(full), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(half["img_aug_matrix"][0, :, 0, 0], 2 * predictor.cfg.image_scale, rtol=1e-6)
    h, w = (int(900 * predictor.cfg.image_scale), int(1600 * predictor.cfg.image_scale))
    diff = np.abs(half["img"][0, :, :, :h, :w] - full["img"][0, :, :, :h, :w]).mean()
    assert diff < 0.15, diff
    assert not half["img"][0, :, :, h:, :].any()


def test_mixed_resolutions_and_aspect_ratio(predictor, frames):
    files = _files(frames[0])
    full = predictor.prepare(files).inputs
    mixed = predictor.prepare(_resized(files, {"CAM_BACK": (640, 480)})).inputs
    i = predictor.camera_names.index("CAM_BACK")
    scale = predictor.cfg.image_scale * 900 / 480
    assert mixed["img_aug_matrix"][0, i, 0, 0] == pytest.approx(scale)
    content_w = int(640 * scale)
    assert content_w < predictor.cfg.image_size[1]
    assert mixed["img"][0, i, :, :int(480 * scale), :content_w].any()
    assert not mixed["img"][0, i, :, :, content_w:].any()
    # the 4:3 image was squashed from 16:9: y keeps its projection, x is scaled by 640/1600 * s / s0
    want = lidar2img(full)[0, i].copy()
    want[0] *= (640 / 1600) * scale / predictor.cfg.image_scale
    np.testing.assert_allclose(lidar2img(mixed)[0, i], want, rtol=1e-5, atol=1e-3)
    others = [j for j in range(len(predictor.camera_names)) if j != i]
    for k in ("img", "camera2ego", "camera_intrinsics", "img_aug_matrix"):
        np.testing.assert_array_equal(mixed[k][0, others], full[k][0, others], err_msg=k)


def test_empty_cloud_equals_no_points(predictor, frames):
    """The placeholder points change nothing: same outputs as feeding the graph 0 points."""
    files = _files(frames[1])
    files["points.bin"] = b""
    prepared = predictor.prepare(files)
    assert prepared.num_points == 0
    assert prepared.warnings
    pts = prepared.inputs["points"]
    lo, hi = np.asarray(predictor.cfg.lidar_range[:3]), np.asarray(predictor.cfg.lidar_range[3:])
    assert len(pts) >= 2
    assert ((pts[:, :3] < lo) | (pts[:, :3] > hi)).any(axis=1).all()
    got, _ = predictor.infer(prepared.inputs)
    raw = dict(prepared.inputs, points=np.zeros((0, predictor.cfg.lidar_in_channels), np.float32))
    want = predictor.backend.run(raw)
    for k in ("scores", "labels", "pts"):
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_elements_threshold_sort_and_checks(predictor):
    k, p = predictor.cfg.max_num, predictor.cfg.num_pts
    rng = np.random.default_rng(0)
    scores = rng.uniform(0, 1, (1, k)).astype(np.float32)
    labels = rng.integers(0, len(predictor.class_names), (1, k))
    pts = rng.uniform(-10, 10, (1, k, p, 2)).astype(np.float32)
    els = predictor.elements({"scores": scores, "labels": labels, "pts": pts}, 0.5)
    assert [e["score"] for e in els] == sorted((float(s) for s in scores[0] if s >= 0.5), reverse=True)
    for e in els:
        i = int(np.flatnonzero(scores[0] == np.float32(e["score"]))[0])
        assert e["label"] == labels[0, i]
        assert e["class"] == predictor.class_names[labels[0, i]]
        np.testing.assert_allclose(e["points"], pts[0, i], atol=1e-4)
    assert predictor.elements({"scores": scores, "labels": labels, "pts": pts}, 1.0) == [
        e for e in els if e["score"] >= 1.0]
    bad = pts.copy()
    bad[0, 3, 2, 1] = np.nan
    with pytest.raises(RuntimeError, match="NaN"):
        predictor.elements({"scores": scores, "labels": labels, "pts": bad}, 0.0)
    with pytest.raises(RuntimeError, match="shapes"):
        predictor.elements({"scores": scores[:, :3], "labels": labels, "pts": pts}, 0.0)
    with pytest.raises(RuntimeError, match="labels"):
        predictor.elements({"scores": scores, "labels": labels + 10, "pts": pts}, 0.0)


def test_sniff_image():
    img = np.zeros((37, 91, 3), np.uint8)
    assert sniff_image(cv2.imencode(".png", img)[1].tobytes()) == ("png", 37, 91)
    assert sniff_image(cv2.imencode(".jpg", img)[1].tobytes()) == ("jpeg", 37, 91)
    prog = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    assert sniff_image(prog) == ("jpeg", 37, 91)
    for bad in (b"", b"GIF89a....", cv2.imencode(".bmp", img)[1].tobytes(), b"\xff\xd8\xff\xe0\x00\x10JFIF",
                b"\x89PNG\r\n\x1a\n\x00\x00"):
        with pytest.raises(ImageHeaderError):
            sniff_image(bad)
