"""Strict image streams: every encoding OpenCV writes is accepted; damaged streams (written to
disk and read back as a frame, the way a bad file reaches the readers) are refused with the
file named, where the decoder alone returns a half-grey image."""
import cv2
import numpy as np
import pytest

from admap.data.frame import FrameError, decode_frame, decode_image, encode_frame
from admap.data.image_stream import ImageStreamError, check_image_stream
from tests.data.test_frame import small_frame


def _photo(h=96, w=160) -> np.ndarray:
    """A textured BGR image (so the scan data is long and busy)."""
    rng = np.random.default_rng(3)
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([(x * 3 + y) % 256, (y * 5) % 256, (x * y) % 256], -1).astype(np.int16)
    return np.clip(img + rng.integers(-20, 20, img.shape), 0, 255).astype(np.uint8)


def _jpeg(params=()) -> bytes:
    return cv2.imencode(".jpg", _photo(), [cv2.IMWRITE_JPEG_QUALITY, 90, *params])[1].tobytes()


def _scan_start(jpg: bytes) -> int:
    sos = jpg.index(b"\xff\xda")
    return sos + 2 + int.from_bytes(jpg[sos + 2:sos + 4], "big")


def _end_markers_in_scan(jpg: bytes) -> bytes:
    """FF D9 written over the scan data at 30 % and 60 % of it (the file keeps its length)."""
    out = bytearray(jpg)
    start = _scan_start(jpg)
    for frac in (0.3, 0.6):
        i = start + int((len(jpg) - 2 - start) * frac)
        out[i:i + 2] = b"\xff\xd9"
    return bytes(out)


@pytest.mark.parametrize("params", [(), (cv2.IMWRITE_JPEG_PROGRESSIVE, 1), (cv2.IMWRITE_JPEG_OPTIMIZE, 1),
                                    (cv2.IMWRITE_JPEG_RST_INTERVAL, 2),
                                    (cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444)],
                         ids=["baseline", "progressive", "optimized", "restart_markers", "444"])
def test_every_jpeg_opencv_writes_is_accepted(params):
    jpg = _jpeg(params)
    assert check_image_stream(jpg) == "jpeg"
    assert decode_image(jpg, "images.CAM_FRONT").shape == (96, 160, 3)


def test_restart_markers_are_really_there():
    """The restart case above exercises the RST order check only if the encoder wrote them."""
    jpg = _jpeg((cv2.IMWRITE_JPEG_RST_INTERVAL, 2))
    assert sum(jpg.count(bytes([0xFF, m])) for m in range(0xD0, 0xD8)) > 4


def test_png_is_accepted():
    png = cv2.imencode(".png", _photo())[1].tobytes()
    assert check_image_stream(png) == "png"
    gray = cv2.imencode(".png", _photo()[..., 0])[1].tobytes()
    assert check_image_stream(gray) == "png"


def _restart_swapped() -> bytes:
    jpg = bytearray(_jpeg((cv2.IMWRITE_JPEG_RST_INTERVAL, 2)))
    i = jpg.index(b"\xff\xd1")
    jpg[i + 1] = 0xD3
    return bytes(jpg)


def _png_flip() -> bytes:
    png = bytearray(cv2.imencode(".png", _photo())[1].tobytes())
    png[len(png) // 2] ^= 0x10
    return bytes(png)


def _png() -> bytes:
    return cv2.imencode(".png", _photo())[1].tobytes()


DAMAGED = {
    "jpeg_end_markers_in_scan": (lambda: _end_markers_in_scan(_jpeg()), "end-of-image marker at byte"),
    "jpeg_truncated_in_scan": (lambda: _jpeg()[: int(len(_jpeg()) * 0.7)], "truncated"),
    "jpeg_truncated_in_header": (lambda: _jpeg()[:300], "truncated"),
    "jpeg_only_soi": (lambda: b"\xff\xd8\xff", "truncated"),
    "jpeg_restart_out_of_order": (_restart_swapped, "restart markers out of order"),
    "jpeg_data_appended": (lambda: _jpeg() + b"tail", "goes on"),
    "jpeg_no_scan": (lambda: _jpeg()[:_scan_start(_jpeg()) - 100] + b"\xff\xd9", "JPEG"),
    "png_truncated": (lambda: _png()[: len(_png()) // 2], "truncated"),
    "png_bit_flip": (_png_flip, "fails its CRC"),
    "png_no_iend": (lambda: _png()[:-12], "truncated"),
    "png_data_appended": (lambda: _png() + b"\0" * 8, "goes on"),
}


@pytest.mark.parametrize("case", list(DAMAGED))
def test_damaged_stream_is_refused(case):
    build, words = DAMAGED[case]
    data = build()
    with pytest.raises(ImageStreamError, match=words):
        check_image_stream(data)
    with pytest.raises(FrameError, match=r"images.CAM_FRONT: not a readable JPEG or PNG image \("):
        decode_image(data, "images.CAM_FRONT")


def test_end_markers_in_scan_decode_half_grey_without_the_check():
    """The fault as it was: OpenCV decodes the damaged stream to an image, most of it grey."""
    bad = _end_markers_in_scan(_jpeg())
    img = cv2.imdecode(np.frombuffer(bad, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    assert img.shape == (96, 160, 3)
    good = cv2.imdecode(np.frombuffer(_jpeg(), np.uint8), cv2.IMREAD_COLOR)
    assert np.abs(img.astype(int) - good).mean() > 10


@pytest.mark.parametrize("damage", ["end_markers", "truncated"])
def test_damaged_file_on_disk_names_the_camera(tmp_path, damage):
    """A frame directory whose CAM_BACK.jpg was damaged on disk is refused naming that file."""
    files = encode_frame(small_frame(h=96, w=160))
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    path = tmp_path / "CAM_BACK.jpg"
    data = path.read_bytes()
    path.write_bytes(_end_markers_in_scan(data) if damage == "end_markers" else data[: len(data) * 2 // 3])
    read = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(FrameError, match=r"images.CAM_BACK: not a readable JPEG or PNG image \("):
        decode_frame(read)
    read["CAM_BACK.jpg"] = data
    assert decode_frame(read).images["CAM_BACK"].shape == (96, 160, 3)
