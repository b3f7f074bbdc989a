"""Strict structure checks of JPEG and PNG streams, before they are decoded.

libjpeg only warns about a damaged stream (an end-of-image marker inside the scan data, a
scan cut short, stray markers) and OpenCV passes the warning to stderr and returns an image
whose missing part is grey; libpng stops at a short file in the same way. A sensor frame
decoded like that is silently wrong, so the stream's structure is checked first:

* JPEG: start-of-image, every segment's length inside the file, a frame header and at least
  one scan before the end-of-image marker, inside scan data only byte stuffing (``FF 00``)
  and restart markers in their cyclic order, and the end-of-image marker as the last bytes;
* PNG: the signature, every chunk inside the file with its CRC, IHDR first, image data, and
  IEND as the last chunk.

Damage that keeps the marker structure (bits flipped inside the entropy-coded data, or a scan
cut short and closed with a new end-of-image marker) still decodes to wrong pixels; only the
decoder could tell, and through OpenCV it does not say.
"""
from __future__ import annotations

import struct
import zlib

import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_RST = range(0xD0, 0xD8)
SOI, EOI, SOS, TEM = 0xD8, 0xD9, 0xDA, 0x01


class ImageStreamError(ValueError):
    """The stream is not a complete, well-formed JPEG or PNG; the message says where."""


def check_image_stream(data: bytes) -> str:
    """``"jpeg"`` or ``"png"`` when ``data`` is a complete, well-formed stream of that format;
    :class:`ImageStreamError` otherwise."""
    if data[:2] == b"\xff\xd8":
        check_jpeg(data)
        return "jpeg"
    if data[:8] == PNG_SIGNATURE:
        check_png(data)
        return "png"
    raise ImageStreamError(f"neither JPEG nor PNG (starts with {bytes(data[:8])!r})" if data else "empty image")


def _scan_end(buf: np.ndarray, start: int) -> int:
    """Offset of the marker that ends the entropy-coded data starting at ``start``; checks the
    byte stuffing and the order of restart markers on the way."""
    ff = np.flatnonzero(buf[start:-1] == 0xFF) + start
    nxt = buf[ff + 1]
    # a run of FF is fill before a marker: the marker byte is the first non-FF after it
    keep = nxt != 0xFF
    ff, nxt = ff[keep], nxt[keep]
    ends = np.flatnonzero((nxt != 0x00) & ((nxt < 0xD0) | (nxt > 0xD7)))
    end = int(ff[ends[0]]) if len(ends) else len(buf)
    rst = nxt[(ff < end) & (nxt >= 0xD0) & (nxt <= 0xD7)].astype(np.int64)
    if len(rst):
        if rst[0] != 0xD0:
            raise ImageStreamError(f"JPEG scan at byte {start}: first restart marker is RST{rst[0] - 0xD0}, not RST0")
        bad = np.flatnonzero(np.diff(rst - 0xD0) % 8 != 1)
        if len(bad):
            raise ImageStreamError(f"JPEG scan at byte {start}: restart markers out of order (corrupt scan data)")
    if end >= len(buf) - 1:
        raise ImageStreamError("JPEG scan data runs to the end of the file: no end-of-image marker (truncated)")
    while end > start and buf[end - 1] == 0xFF:   # fill bytes belong to the marker
        end -= 1
    return end


def check_jpeg(data: bytes) -> None:
    """:class:`ImageStreamError` unless ``data`` is a complete, well-formed JPEG stream."""
    buf = np.frombuffer(data, dtype=np.uint8)
    n = len(buf)
    if n < 2 or buf[0] != 0xFF or buf[1] != SOI:
        raise ImageStreamError("JPEG does not start with the start-of-image marker (FF D8)")
    i, frame, scans = 2, False, 0
    while True:
        if i >= n - 1:
            raise ImageStreamError(f"JPEG ends at byte {n} before its end-of-image marker (truncated)")
        if buf[i] != 0xFF:
            raise ImageStreamError(f"JPEG marker expected at byte {i}, found {int(buf[i]):#04x} (corrupt stream)")
        while i < n - 1 and buf[i + 1] == 0xFF:
            i += 1
        marker = int(buf[i + 1])
        if marker == EOI:
            break
        if marker == SOI or marker == 0x00 or marker in _RST:
            raise ImageStreamError(f"JPEG marker FF {marker:02X} at byte {i} outside scan data (corrupt stream)")
        if marker == TEM:
            i += 2
            continue
        if i + 4 > n:
            raise ImageStreamError(f"JPEG segment header at byte {i} is cut off (truncated)")
        length = (int(buf[i + 2]) << 8) | int(buf[i + 3])
        if length < 2 or i + 2 + length > n:
            raise ImageStreamError(f"JPEG segment FF {marker:02X} at byte {i} of length {length} does not fit "
                                   f"in the {n} bytes (truncated)")
        if marker in _SOF:
            frame = True
        i += 2 + length
        if marker == SOS:
            if not frame:
                raise ImageStreamError("JPEG scan before any frame header")
            scans += 1
            i = _scan_end(buf, i)
    if not frame or not scans:
        raise ImageStreamError("JPEG has no " + ("frame header" if not frame else "scan") + " before its end marker")
    if i + 2 != n:
        raise ImageStreamError(f"JPEG end-of-image marker at byte {i} but the stream goes on to byte {n} "
                               "(an end marker inside the scan data, or data appended)")


def check_png(data: bytes) -> None:
    """:class:`ImageStreamError` unless ``data`` is a complete PNG: every chunk inside the
    stream with a matching CRC, IHDR first, IDAT present, IEND last."""
    i, n, first, idat = len(PNG_SIGNATURE), len(data), True, False
    while True:
        if i + 12 > n:
            raise ImageStreamError(f"PNG ends at byte {n} before its IEND chunk (truncated)")
        length, kind = struct.unpack(">I4s", data[i:i + 8])
        if i + 12 + length > n:
            raise ImageStreamError(f"PNG chunk {kind!r} at byte {i} of length {length} does not fit in the "
                                   f"{n} bytes (truncated)")
        (crc,) = struct.unpack(">I", data[i + 8 + length:i + 12 + length])
        if zlib.crc32(data[i + 4:i + 8 + length]) != crc:
            raise ImageStreamError(f"PNG chunk {kind!r} at byte {i} fails its CRC (corrupt stream)")
        if first and kind != b"IHDR":
            raise ImageStreamError(f"PNG starts with chunk {kind!r}, not IHDR")
        first = False
        idat |= kind == b"IDAT"
        i += 12 + length
        if kind == b"IEND":
            break
    if not idat:
        raise ImageStreamError("PNG has no image data (IDAT)")
    if i != n:
        raise ImageStreamError(f"PNG IEND at byte {i - 12} but the stream goes on to byte {n} (data appended)")
