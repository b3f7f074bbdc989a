"""Streaming multipart/form-data reader with hard limits, into memory.

Starlette's form parser spools files to disk and caps plain fields at 1 MB; a sensor frame
is a handful of parts whose sizes we bound ourselves, so we drive python-multipart directly:
the body is counted as it arrives (413 past ``max_body``, before it is all buffered), each
part has its own cap, duplicates and unnamed parts are rejected, and the whole body must
arrive by the request's deadline (408).
"""
from __future__ import annotations

import asyncio
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect, Request

from .errors import ApiError

BODY_READ = "admap.body_read"


@dataclass
class Part:
    name: str
    filename: str | None
    content_type: str | None
    data: bytearray = field(default_factory=bytearray)
    complete: bool = False


def _latin1(b: bytes) -> str:
    return b.decode("latin-1")


def _text(b: bytes) -> str:
    """A part or file name: UTF-8, as browsers (HTML5), httpx and requests send it; latin-1 when
    it is not UTF-8, so any byte string still names the part."""
    try:
        return b.decode("utf-8")
    except UnicodeDecodeError:
        return b.decode("latin-1")


class _Collector:
    def __init__(self, max_parts: int, part_limits: Mapping[str, tuple[int, str]], default_part_limit: int,
                 allowed: tuple[str, ...] | None = None):
        self.parts: dict[str, Part] = {}
        self.allowed = allowed
        self.max_parts, self.part_limits, self.default_part_limit = max_parts, part_limits, default_part_limit
        self._headers: dict[bytes, bytes] = {}
        self._hname = b""
        self._hvalue = b""
        self._part: Part | None = None
        self._limit, self._limit_text = default_part_limit, f"at most {default_part_limit} bytes"

    def on_part_begin(self):
        self._headers, self._part = {}, None

    def on_header_field(self, data, start, end):
        self._hname += data[start:end]

    def on_header_value(self, data, start, end):
        self._hvalue += data[start:end]

    def on_header_end(self):
        self._headers[self._hname.strip().lower()] = self._hvalue.strip()
        self._hname, self._hvalue = b"", b""

    def on_headers_finished(self):
        _, opts = parse_options_header(self._headers.get(b"content-disposition", b""))
        if b"name" not in opts or not opts[b"name"]:
            raise ApiError(400, "malformed_body", "body", "a multipart part has no Content-Disposition name",
                           'every part needs Content-Disposition: form-data; name="PART"')
        name = _text(opts[b"name"])
        if self.allowed is not None and name not in self.allowed:
            raise ApiError(422, "unexpected_part", name, f"unexpected part {name!r}",
                           "parts " + ", ".join(self.allowed))
        if name in self.parts:
            raise ApiError(422, "duplicate_part", name, f"part {name!r} was sent more than once",
                           "each part exactly once")
        if len(self.parts) >= self.max_parts:
            raise ApiError(422, "too_many_parts", "body", f"more than {self.max_parts} parts",
                           f"at most {self.max_parts} parts: one per camera, calibration, points")
        ctype = self._headers.get(b"content-type")
        self._part = Part(name, _text(opts[b"filename"]) if b"filename" in opts else None,
                          _latin1(parse_options_header(ctype)[0]).lower() if ctype else None)
        self._limit, self._limit_text = self.part_limits.get(
            name, (self.default_part_limit, f"at most {self.default_part_limit} bytes"))
        self.parts[name] = self._part

    def on_part_data(self, data, start, end):
        part = self._part
        if len(part.data) + (end - start) > self._limit:
            raise ApiError(413, "part_too_large", part.name, f"part {part.name!r} is larger than {self._limit} bytes",
                           self._limit_text)
        part.data += data[start:end]

    def on_part_end(self):
        self._part.complete = True
        self._part = None

    def callbacks(self) -> dict:
        return {k: getattr(self, k) for k in ("on_part_begin", "on_header_field", "on_header_value",
                                               "on_header_end", "on_headers_finished", "on_part_data",
                                               "on_part_end")}


def multipart_boundary(content_type: str | None, expected: str) -> bytes:
    """The boundary of a ``multipart/form-data`` Content-Type; 415/400 otherwise."""
    if not content_type:
        raise ApiError(415, "unsupported_media_type", "content-type", "no Content-Type header", expected)
    mime, opts = parse_options_header(content_type)
    if mime.lower() != b"multipart/form-data":
        raise ApiError(415, "unsupported_media_type", "content-type",
                       f"Content-Type {_latin1(mime)!r} is not multipart/form-data", expected)
    boundary = opts.get(b"boundary")
    if not boundary:
        raise ApiError(400, "malformed_body", "content-type", "multipart/form-data without a boundary", expected)
    return boundary


async def drain_unread(request: Request, budget: int, timeout_s: float) -> None:
    """Read and drop a body nobody read (the request was refused before
    :func:`read_multipart`: a bad token, path or query), for at most ``timeout_s`` (a timer)
    and ``budget`` bytes, so that a client that sends its whole body before reading gets the
    answer instead of a reset even without :mod:`serve.protocol` underneath."""
    if request.scope.get(BODY_READ) or request.method in ("GET", "HEAD"):
        return
    if request.headers.get("content-length", "0") == "0" and "chunked" not in request.headers.get(
            "transfer-encoding", ""):
        return
    request.scope[BODY_READ] = True
    try:
        async with asyncio.timeout(timeout_s):
            async for chunk in request.stream():
                budget -= len(chunk)
                if budget < 0:
                    return
    except (TimeoutError, ClientDisconnect, RuntimeError):
        return


async def read_multipart(request: Request, *, max_body: int, deadline: float, timeout_s: float, max_parts: int,
                         part_limits: Mapping[str, tuple[int, str]], expected: str,
                         allowed: tuple[str, ...] | None = None) -> dict[str, Part]:
    """All parts of the request body by name (only ``allowed`` names, if given); raises
    :class:`ApiError` (400/408/413/415/422).

    The whole body must be in by ``deadline`` (``time.monotonic()``; ``timeout_s`` is what
    the 408 says): a timer, not a check per chunk, so a client that goes silent is cut too.
    A body over ``max_body`` is refused as soon as that is known (from Content-Length, or
    the first chunk past it), never read to its end; the connection then discards the rest
    (:mod:`serve.protocol`)."""
    boundary = multipart_boundary(request.headers.get("content-type"), expected)
    collector = _Collector(max_parts, part_limits, max_body, allowed)
    try:
        parser = MultipartParser(boundary, collector.callbacks())
    except FormParserError as exc:   # e.g. a boundary over python-multipart's 256 bytes
        raise ApiError(400, "malformed_body", "content-type", f"unusable multipart boundary ({exc})",
                       "a boundary of 1 to 70 characters (RFC 2046)") from None
    too_large = ApiError(413, "body_too_large", "body", f"request body is larger than {max_body} bytes",
                         f"at most {max_body} bytes (ADMAP_MAX_BODY_BYTES)")
    request.scope[BODY_READ] = True
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            declared_n = int(declared)
        except ValueError:
            raise ApiError(400, "malformed_body", "content-length", f"Content-Length {declared!r} is not a number",
                           "a byte count") from None
        if declared_n > max_body:
            raise too_large
    received = 0
    try:
        async with asyncio.timeout(max(0.0, deadline - time.monotonic())):
            async for chunk in request.stream():
                received += len(chunk)
                if received > max_body:
                    raise too_large
                parser.write(chunk)
            parser.finalize()
    except TimeoutError:
        raise ApiError(408, "body_timeout", "body", f"the request body did not arrive within {timeout_s:g} s",
                       "the whole body within ADMAP_BODY_TIMEOUT_S seconds") from None
    except ClientDisconnect:
        raise ApiError(400, "client_disconnected", "body",
                       "the client went away before sending the whole body") from None
    except FormParserError as exc:
        raise ApiError(400, "malformed_body", "body", f"malformed multipart body ({exc})", expected) from None
    if not collector.parts:
        raise ApiError(400, "malformed_body", "body", "multipart body has no parts", expected)
    cut = [p.name for p in collector.parts.values() if not p.complete]
    if cut:
        raise ApiError(400, "malformed_body", cut[0], f"part {cut[0]!r} is cut off (no closing boundary)", expected)
    return collector.parts
