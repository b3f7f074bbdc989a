"""Bad input against a real server: every case gets a 4xx JSON naming the field, the process
stays up, and afterwards it still gives the same answer as before for a good frame."""
from __future__ import annotations

import json
import math
import socket
import struct
import time

import cv2
import numpy as np
import pytest

from tests.serve.support import FUSION_LIMITS, calibration_of, error_of, parts_of, post

MAX_BODY = FUSION_LIMITS["ADMAP_MAX_BODY_BYTES"]
MAX_POINTS = FUSION_LIMITS["ADMAP_MAX_POINTS"]


def _cal(files, edit) -> tuple:
    cal = calibration_of(files)
    edit(cal)
    return ("calibration.json", json.dumps(cal).encode(), "application/json")


def _set(path, value):
    def edit(cal):
        node = cal
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return edit


def _points(files, edit) -> bytes:
    p = np.frombuffer(files["points.bin"], dtype="<f4").reshape(-1, 5).copy()
    return edit(p).astype("<f4").tobytes()


def _png(h, w) -> bytes:
    return cv2.imencode(".png", np.zeros((h, w, 3), np.uint8))[1].tobytes()


def _end_markers_in_scan(jpg: bytes) -> bytes:
    """A real JPEG with end-of-image markers (FF D9) written over its scan data at 30 % and
    60 % (OpenCV decodes it, with the rest of the image grey)."""
    sos = jpg.index(b"\xff\xda")
    start = sos + 2 + int.from_bytes(jpg[sos + 2:sos + 4], "big")
    out = bytearray(jpg)
    for frac in (0.3, 0.6):
        i = start + int((len(jpg) - 2 - start) * frac)
        out[i:i + 2] = b"\xff\xd9"
    assert cv2.imdecode(np.frombuffer(bytes(out), np.uint8), cv2.IMREAD_COLOR) is not None
    return bytes(out)


def _raw_multipart(chunks: list[bytes]) -> dict:
    return {"content": b"".join(chunks), "headers": {"content-type": "multipart/form-data; boundary=BB"}}


def _oversize_body(files) -> bytes:
    return b"".join([b'--BB\r\nContent-Disposition: form-data; name="CAM_FRONT"; filename="a.jpg"\r\n\r\n',
                     b"\0" * (MAX_BODY + 1_000_000), b"\r\n--BB--\r\n"])


def _chunks(data: bytes, size: int = 1 << 20):
    for i in range(0, len(data), size):
        yield data[i:i + size]


def _cut_body(files) -> dict:
    import httpx

    req = httpx.Request("POST", "http://x/predict", files=parts_of(files))
    body = req.read()
    return {"content": body[: int(len(body) * 0.6)], "headers": {"content-type": req.headers["content-type"]}}


# id -> (request kwargs builder, status, field, code or None)
CASES = {
    "json_body": (lambda f: {"content": b"{}", "headers": {"content-type": "application/json"}},
                  415, "content-type", "unsupported_media_type"),
    "no_content_type": (lambda f: {"content": b"abc"}, 415, "content-type", "unsupported_media_type"),
    "multipart_without_boundary": (lambda f: {"content": b"--x\r\n",
                                              "headers": {"content-type": "multipart/form-data"}},
                                   400, "content-type", "malformed_body"),
    "garbage_multipart": (lambda f: _raw_multipart([b"\x00\x01garbage" * 100]), 400, "body", "malformed_body"),
    "unnamed_part": (lambda f: _raw_multipart([b"--BB\r\nContent-Disposition: form-data\r\n\r\nabc\r\n--BB--\r\n"]),
                     400, "body", "malformed_body"),
    "body_cut_off": (_cut_body, 400, None, "malformed_body"),
    "missing_camera": (lambda f: {"files": parts_of(f, drop=("CAM_BACK",))}, 422, "CAM_BACK", "invalid_field"),
    "extra_camera": (lambda f: {"files": parts_of(f, extra=[
        ("CAM_EXTRA", ("x.jpg", f["CAM_FRONT.jpg"], "image/jpeg"))])}, 422, "CAM_EXTRA", "unexpected_part"),
    "duplicate_camera": (lambda f: {"files": parts_of(f, extra=[
        ("CAM_FRONT", ("x.jpg", f["CAM_FRONT.jpg"], "image/jpeg"))])}, 422, "CAM_FRONT", "duplicate_part"),
    "undecodable_image": (lambda f: {"files": parts_of(f, replace={"CAM_FRONT": np.random.default_rng(0).bytes(5000)})},
                          422, "CAM_FRONT", "undecodable_image"),
    "truncated_jpeg": (lambda f: {"files": parts_of(f, replace={"CAM_FRONT_LEFT": f["CAM_FRONT_LEFT.jpg"][:40_000]})},
                       422, "CAM_FRONT_LEFT", "invalid_field"),
    "jpeg_end_markers_in_scan": (lambda f: {"files": parts_of(f, replace={
        "CAM_BACK_RIGHT": _end_markers_in_scan(f["CAM_BACK_RIGHT.jpg"])})}, 422, "CAM_BACK_RIGHT", "invalid_field"),
    "jpeg_truncated_in_scan": (lambda f: {"files": parts_of(f, replace={
        "CAM_BACK_LEFT": f["CAM_BACK_LEFT.jpg"][: len(f["CAM_BACK_LEFT.jpg"]) * 2 // 3]})},
        422, "CAM_BACK_LEFT", "invalid_field"),
    "gif_image": (lambda f: {"files": parts_of(f, replace={"CAM_BACK": b"GIF89a" + b"\0" * 100})},
                  422, "CAM_BACK", "undecodable_image"),
    "image_content_type_text": (lambda f: {"files": parts_of(f, replace={
        "CAM_FRONT": ("CAM_FRONT.jpg", f["CAM_FRONT.jpg"], "text/plain")})},
        415, "CAM_FRONT", "unsupported_media_type"),
    "image_over_pixel_limit": (lambda f: {"files": parts_of(f, replace={
        "CAM_FRONT": ("CAM_FRONT.png", _png(2000, 2500), "image/png")})}, 413, "CAM_FRONT", "image_too_large"),
    "calibration_missing": (lambda f: {"files": parts_of(f, drop=("calibration",))},
                            422, "calibration", "invalid_field"),
    "calibration_not_json": (lambda f: {"files": parts_of(f, replace={"calibration": b"{not json"})},
                             422, "calibration", "invalid_field"),
    "calibration_not_utf8": (lambda f: {"files": parts_of(f, replace={"calibration": b"\xff\xfe\xfa{}"})},
                             422, "calibration", "invalid_field"),
    "calibration_deep_nesting": (lambda f: {"files": parts_of(f, replace={"calibration": b"[" * 200_000})},
                                 422, "calibration", "invalid_field"),
    "calibration_huge_integer": (lambda f: {"files": parts_of(f, replace={
        "calibration": b'{"cameras": ' + b"9" * 5000 + b"}"})}, 422, "calibration", "invalid_field"),
    "calibration_schema": (lambda f: {"files": parts_of(f, replace={"calibration": b'{"cams": {}}'})},
                           422, "calibration", "invalid_field"),
    "calibration_nan_intrinsics": (lambda f: {"files": parts_of(f, replace={"calibration": _cal(
        f, _set(["cameras", "CAM_FRONT", "intrinsics", 0, 0], math.nan))})},
        422, "calibration.cameras.CAM_FRONT.intrinsics", "invalid_field"),
    "calibration_inf_lidar2ego": (lambda f: {"files": parts_of(f, replace={"calibration": _cal(
        f, _set(["lidar2ego", 0, 3], math.inf))})}, 422, "calibration.lidar2ego", "invalid_field"),
    "calibration_singular_intrinsics": (lambda f: {"files": parts_of(f, replace={"calibration": _cal(
        f, _set(["cameras", "CAM_BACK", "intrinsics"], [[0, 0, 0], [0, 0, 0], [0, 0, 1]]))})},
        422, "calibration.cameras.CAM_BACK.intrinsics", "invalid_field"),
    "calibration_wrong_shape": (lambda f: {"files": parts_of(f, replace={"calibration": _cal(
        f, _set(["cameras", "CAM_FRONT", "intrinsics"], [[1000, 0], [0, 1000]]))})},
        422, "calibration.cameras.CAM_FRONT.intrinsics", "invalid_field"),
    "calibration_not_rigid": (lambda f: {"files": parts_of(f, replace={"calibration": _cal(
        f, _set(["cameras", "CAM_FRONT_RIGHT", "camera2ego"],
                [[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]]))})},
        422, "calibration.cameras.CAM_FRONT_RIGHT.camera2ego", "invalid_field"),
    "calibration_lacks_camera": (lambda f: {"files": parts_of(f, replace={"calibration": _cal(
        f, lambda c: c["cameras"].pop("CAM_BACK_LEFT"))})}, 422, "calibration.cameras", "invalid_field"),
    "calibration_no_lidar2ego": (lambda f: {"files": parts_of(f, replace={"calibration": _cal(
        f, lambda c: c.pop("lidar2ego"))})}, 422, "calibration", "invalid_field"),
    "calibration_content_type": (lambda f: {"files": parts_of(f, replace={
        "calibration": ("calibration.json", f["calibration.json"], "image/png")})},
        415, "calibration", "unsupported_media_type"),
    "calibration_too_large": (lambda f: {"files": parts_of(f, replace={"calibration": b" " * 1_500_000})},
                              413, "calibration", "part_too_large"),
    "points_missing": (lambda f: {"files": parts_of(f, drop=("points",))}, 422, "points", "invalid_field"),
    "points_not_multiple_of_20": (lambda f: {"files": parts_of(f, replace={"points": f["points.bin"][:-3]})},
                                  422, "points", "invalid_field"),
    "points_nan": (lambda f: {"files": parts_of(f, replace={
        "points": _points(f, lambda p: (p.__setitem__((7, 2), np.nan), p)[1])})}, 422, "points", "invalid_field"),
    "points_inf": (lambda f: {"files": parts_of(f, replace={
        "points": _points(f, lambda p: (p.__setitem__((0, 0), -np.inf), p)[1])})}, 422, "points", "invalid_field"),
    # finite, but the model's float32 arithmetic overflows on it: was a 500 (OutputError: NaN or inf)
    "points_intensity_3e38": (lambda f: {"files": parts_of(f, replace={
        "points": _points(f, lambda p: (p.__setitem__((slice(None), 3), 3e38), p)[1])})},
        422, "points", "invalid_field"),
    "camera_translation_1e30": (lambda f: {"files": parts_of(f, replace={"calibration": _cal(
        f, _set(["cameras", "CAM_BACK", "camera2ego", 0, 3], 1e30))})}, 422, "calibration.cameras", "invalid_field"),
    "points_over_limit": (lambda f: {"files": parts_of(f, replace={"points": b"\0" * 20 * (MAX_POINTS + 1)})},
                          413, "points", None),
    "points_content_type": (lambda f: {"files": parts_of(f, replace={
        "points": ("points.bin", f["points.bin"], "text/plain")})}, 415, "points", "unsupported_media_type"),
    "body_over_limit": (lambda f: {"content": _oversize_body(f),
                                   "headers": {"content-type": "multipart/form-data; boundary=BB"}},
                        413, "body", "body_too_large"),
    "body_over_limit_chunked": (lambda f: {"content": _chunks(_oversize_body(f)),
                                           "headers": {"content-type": "multipart/form-data; boundary=BB"}},
                                413, "body", "body_too_large"),
    "score_threshold_above_1": (lambda f: {"files": parts_of(f), "params": {"score_threshold": 1.5}},
                                422, "score_threshold", "invalid_field"),
    "score_threshold_not_a_number": (lambda f: {"files": parts_of(f), "params": {"score_threshold": "abc"}},
                                     422, "score_threshold", "invalid_field"),
    # found by tests/serve/test_schemathesis.py: an integer no float64 holds (JSON allows it;
    # numpy raised OverflowError, a 500)
    "calibration_integer_beyond_float64": (lambda f: {"files": parts_of(f, replace={"calibration": _cal(
        f, _set(["cameras", "CAM_BACK_LEFT", "camera2ego", 1, 3], 10 ** 400))})},
        422, "calibration.cameras.CAM_BACK_LEFT.camera2ego", "invalid_field"),
    "calibration_integer_beyond_float64_lidar2ego": (lambda f: {"files": parts_of(f, replace={"calibration": _cal(
        f, _set(["lidar2ego", 2, 3], -(10 ** 309)))})}, 422, "calibration.lidar2ego", "invalid_field"),
    # numbers written as strings or booleans were read as numbers ("0.94" -> 0.94, true -> 1)
    "calibration_number_as_string": (lambda f: {"files": parts_of(f, replace={"calibration": _cal(
        f, _set(["lidar2ego", 0, 3], "0.94"))})}, 422, "calibration.lidar2ego", "invalid_field"),
    "calibration_number_as_boolean": (lambda f: {"files": parts_of(f, replace={"calibration": _cal(
        f, _set(["cameras", "CAM_FRONT", "intrinsics", 2, 2], True))})},
        422, "calibration.cameras.CAM_FRONT.intrinsics", "invalid_field"),
    # found probing what the fuzzing cannot send: a part name that is not ASCII is named as
    # sent (UTF-8), not as latin-1 mojibake ("CAM_FRÃ\x96NT")
    "non_ascii_part_name": (lambda f: {"files": parts_of(f, extra=[("CAM_FRÖNT", ("x.jpg", f["CAM_FRONT.jpg"],
                                                                                  "image/jpeg"))])},
                            422, "CAM_FRÖNT", "unexpected_part"),
    # a boundary python-multipart refuses (> 256 bytes) was a 500 from the parser's constructor
    "boundary_too_long": (lambda f: {"content": b"--" + b"B" * 300 + b"\r\n", "headers": {
        "content-type": "multipart/form-data; boundary=" + "B" * 300}}, 400, "content-type", "malformed_body"),
}


@pytest.fixture(scope="module")
def baseline(fusion_server, frames):
    r = post(fusion_server.url, parts_of(frames[0]), {"score_threshold": 0})
    assert r.status_code == 200, r.text
    return r.json()


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_a_4xx_naming_the_field(fusion_server, frames, baseline, case):
    build, status, field, code = CASES[case]
    r = post(fusion_server.url, **build(frames[0]))
    assert r.status_code == status, (case, r.status_code, r.text[:500])
    err = error_of(r)
    if field is not None:
        assert err["field"] == field, err
    if code is not None:
        assert err["code"] == code, err
    if status in (413, 415, 422):
        assert err.get("expected"), err
    assert fusion_server.alive()


@pytest.mark.parametrize(("case", "words"), [("jpeg_end_markers_in_scan", "end-of-image marker at byte"),
                                             ("jpeg_truncated_in_scan", "truncated")])
def test_corrupt_jpeg_is_refused_saying_why(fusion_server, frames, case, words):
    r = post(fusion_server.url, **CASES[case][0](frames[0]))
    assert r.status_code == 422, r.text
    assert words in error_of(r)["message"], r.json()


def test_points_at_the_value_bound_are_answered(fusion_server, frames):
    """Intensity and time lag of every point at the largest accepted value: a finite answer."""
    from admap.structures.specs import MAX_ABS

    big = _points(frames[0], lambda p: (p.__setitem__((slice(None), slice(3, 5)), MAX_ABS["points"]), p)[1])
    r = post(fusion_server.url, parts_of(frames[0], replace={"points": big}), {"score_threshold": 0})
    assert r.status_code == 200, r.text
    assert all(math.isfinite(e["score"]) for e in r.json()["elements"])
    over = _points(frames[0], lambda p: (p.__setitem__((3, 3), np.float32(MAX_ABS["points"] * 1.01)), p)[1])
    r = post(fusion_server.url, parts_of(frames[0], replace={"points": over}))
    assert r.status_code == 422, r.text
    assert "column 3 (intensity)" in error_of(r)["message"], r.text


def test_get_predict_is_405_json(fusion_server):
    import httpx

    r = httpx.get(fusion_server.url + "/predict", timeout=10)
    assert r.status_code == 405
    assert error_of(r)["code"] == "method_not_allowed"


def test_empty_cloud_is_answered_as_no_lidar(fusion_server, frames):
    """0 points: 200 with a warning, and the same elements as a cloud entirely outside the
    lidar range (which the voxelizer drops); exactness is checked in test_serve_predictor."""
    f = frames[1]
    empty = post(fusion_server.url, parts_of(f, replace={"points": b""}), {"score_threshold": 0})
    assert empty.status_code == 200, empty.text
    body = empty.json()
    assert body["num_points"] == 0
    assert any("empty point cloud" in w for w in body["warnings"])
    far = np.zeros((50, 5), np.float32)
    far[:, 0] = 500.0
    outside = post(fusion_server.url, parts_of(f, replace={"points": far.tobytes()}), {"score_threshold": 0})
    assert outside.status_code == 200
    assert outside.json()["warnings"] == []
    assert outside.json()["elements"] == body["elements"]


def test_single_point_cloud(fusion_server, frames):
    one = np.array([[1.0, 2.0, 0.5, 10.0, 0.0]], np.float32)
    r = post(fusion_server.url, parts_of(frames[1], replace={"points": one.tobytes()}), {"score_threshold": 0})
    assert r.status_code == 200, r.text
    assert r.json()["num_points"] == 1
    assert r.json()["num_elements"] > 0


def test_exif_rotation_is_ignored(fusion_server, frames, baseline):
    """A JPEG carrying EXIF orientation 6 (rotate 90) must be read as stored: intrinsics refer
    to the sensor grid, so a rotated decode would be a silently wrong answer."""
    f = frames[0]
    tiff = (b"MM\x00\x2a" + struct.pack(">I", 8) + struct.pack(">H", 1)
            + struct.pack(">HHI", 0x0112, 3, 1) + struct.pack(">HH", 6, 0) + struct.pack(">I", 0))
    app1 = b"Exif\x00\x00" + tiff
    jpg = f["CAM_FRONT.jpg"]
    tagged = jpg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpg[2:]
    assert cv2.imdecode(np.frombuffer(tagged, np.uint8), cv2.IMREAD_COLOR).shape[:2] == (1600, 900)
    r = post(fusion_server.url, parts_of(f, replace={"CAM_FRONT": tagged}), {"score_threshold": 0})
    assert r.status_code == 200, r.text
    assert r.json()["elements"] == baseline["elements"]


def test_slow_body_gets_408(fusion_server):
    """A client that sends headers and then stalls is cut off after ADMAP_BODY_TIMEOUT_S."""
    timeout = FUSION_LIMITS["ADMAP_BODY_TIMEOUT_S"]
    with socket.create_connection(("127.0.0.1", fusion_server.port), timeout=timeout + 10) as s:
        s.sendall(b"POST /predict HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                  b"Content-Type: multipart/form-data; boundary=BB\r\nContent-Length: 100000\r\n\r\n--BB\r\n")
        t0 = time.monotonic()
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(4096)
            if not chunk:
                break
            data += chunk
    assert data.startswith(b"HTTP/1.1 408"), data[:200]
    assert timeout - 0.5 <= time.monotonic() - t0 <= timeout + 8


def test_other_resolutions_are_accepted(fusion_server, frames):
    """Half-size images with halved intrinsics, and one 4:3 camera among 16:9 ones."""
    f = dict(frames[2])
    cal = calibration_of(f)
    for name in list(f):
        if name.endswith(".jpg"):
            cam = name[:-4]
            img = cv2.imdecode(np.frombuffer(f[name], np.uint8), cv2.IMREAD_COLOR)
            size = (640, 480) if cam == "CAM_BACK" else (800, 450)
            k = np.asarray(cal["cameras"][cam]["intrinsics"])
            k[0] *= size[0] / img.shape[1]
            k[1] *= size[1] / img.shape[0]
            cal["cameras"][cam]["intrinsics"] = k.tolist()
            f[name] = cv2.imencode(".png", cv2.resize(img, size, interpolation=cv2.INTER_AREA))[1].tobytes()
    f["calibration.json"] = json.dumps(cal).encode()
    r = post(fusion_server.url, parts_of(f), {"score_threshold": 0})
    assert r.status_code == 200, r.text
    assert r.json()["num_elements"] > 0


def test_server_still_right_after_bad_input(fusion_server, frames, baseline):
    """Runs last in this module: same process, same answer as before all the bad requests."""
    assert fusion_server.alive()
    r = post(fusion_server.url, parts_of(frames[0]), {"score_threshold": 0})
    assert r.status_code == 200
    assert r.json()["elements"] == baseline["elements"]
    assert r.json()["model_id"] == baseline["model_id"]
