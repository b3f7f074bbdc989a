"""Image headers read without decoding: format and size, so a decompression bomb or a
non-JPEG/PNG file is refused before OpenCV sees it (OpenCV would also decode BMP, TIFF, ...)."""
from __future__ import annotations

import struct

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_STANDALONE = {0x01, 0xD8} | set(range(0xD0, 0xD8))


class ImageHeaderError(ValueError):
    """Not a JPEG or PNG, or its header is unreadable."""


def sniff_image(data: bytes) -> tuple[str, int, int]:
    """``(format, height, width)`` of a JPEG or PNG from its header bytes."""
    if data.startswith(PNG_MAGIC):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ImageHeaderError("PNG without an IHDR header")
        w, h = struct.unpack(">II", data[16:24])
        if w < 1 or h < 1:
            raise ImageHeaderError(f"PNG header says {w}x{h} pixels")
        return "png", h, w
    if data.startswith(JPEG_MAGIC):
        return ("jpeg", *_jpeg_size(data))
    head = bytes(data[:8])
    raise ImageHeaderError(f"neither JPEG nor PNG (starts with {head!r})" if head else "empty part")


def _jpeg_size(data: bytes) -> tuple[int, int]:
    i, n = 2, len(data)
    while i + 3 < n:
        if data[i] != 0xFF:
            raise ImageHeaderError(f"JPEG marker expected at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        if marker in _JPEG_STANDALONE:
            i += 2
            continue
        if marker in (0xD9, 0xDA):
            break
        seg_len = (data[i + 2] << 8) | data[i + 3]
        if seg_len < 2:
            raise ImageHeaderError(f"JPEG segment of length {seg_len} at byte {i}")
        if marker in _JPEG_SOF:
            if i + 9 > n:
                break
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            if h < 1 or w < 1:
                raise ImageHeaderError(f"JPEG frame header says {w}x{h} pixels")
            return h, w
        i += 2 + seg_len
    raise ImageHeaderError("JPEG without a frame header (truncated?)")
