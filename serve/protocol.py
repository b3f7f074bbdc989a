"""The HTTP/1.1 connection guard under the app: half-sent and idle connections are closed.

uvicorn times a connection out only between requests (keep-alive), so a client that opens a
connection and never finishes its request headers holds it forever, and its
``limit_concurrency`` answers plain text. :class:`GuardedH11Protocol` adds, per connection:

* a header deadline: the request line and headers must arrive within ``header_timeout_s`` of
  the connection opening (or of the first byte of a keep-alive request), else a JSON 408 and
  close;
* a connection cap: past ``max_connections`` open connections a new one gets a JSON 503 and
  is closed;
* JSON for what h11 cannot parse (uvicorn answers that in plain text);
* a lingering close: when the answer is complete but the client is still sending its body
  (a refused upload), the server stops reading for the app, half-closes, and discards what
  still arrives for at most ``linger_s`` / ``linger_bytes`` before closing, so the client
  reads the answer instead of a reset, and a refused body can never hold the connection.

The body deadline and the request cap are the app's (:mod:`serve.multipart`,
:mod:`serve.admission`), where the answers can name the request.
"""
from __future__ import annotations

import asyncio
import json

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from .settings import Settings

_DEFAULTS = Settings()


def raw_json_response(status: int, reason: str, code: str, message: str, expected: str,
                      retry_after: int | None = None) -> bytes:
    """A complete ``Connection: close`` response with the service's error body, for answers
    given outside any request cycle (no request was read, so h11 cannot frame one)."""
    body = json.dumps({"error": {"code": code, "field": "connection", "message": message,
                                 "expected": expected}}).encode()
    head = (f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\n"
            f"content-length: {len(body)}\r\nconnection: close\r\n"
            + (f"retry-after: {retry_after}\r\n" if retry_after is not None else "") + "\r\n")
    return head.encode("latin-1") + body


class _LingeringTransport:
    """The connection's transport as uvicorn sees it: ``close()`` while the client is still
    sending becomes a lingering close."""

    def __init__(self, transport: asyncio.Transport, protocol: GuardedH11Protocol):
        self._transport, self._protocol = transport, protocol

    def __getattr__(self, name):
        return getattr(self._transport, name)

    def close(self) -> None:
        p = self._protocol
        if not p._lingering and not self._transport.is_closing() and p.conn.their_state is h11.SEND_BODY:
            p._linger()
        elif not p._lingering:
            self._transport.close()

    def is_closing(self) -> bool:
        return self._protocol._lingering or self._transport.is_closing()


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol plus the header deadline, connection cap and lingering close;
    limits are class attributes (:func:`guarded_protocol` makes a class per settings)."""

    header_timeout_s: float = _DEFAULTS.header_timeout_s
    max_connections: int = _DEFAULTS.max_connections
    retry_after_s: int = _DEFAULTS.retry_after_s
    linger_s: float = 2.0
    linger_bytes: int = 16 * 1024 * 1024

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._header_timer: asyncio.TimerHandle | None = None
        self._linger_timer: asyncio.TimerHandle | None = None
        self._lingering = False
        self._lingered = 0
        self._raw = transport
        super().connection_made(_LingeringTransport(transport, self))  # type: ignore[arg-type]
        if len(self.connections) > self.max_connections:
            self._refuse(raw_json_response(
                503, "Service Unavailable", "too_many_connections",
                f"more than {self.max_connections} open connections",
                f"retry after {self.retry_after_s} s (ADMAP_MAX_CONNECTIONS)", self.retry_after_s))
            return
        self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_timers()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._lingering:
            self._lingered += len(data)
            if self._lingered > self.linger_bytes:
                self._close_now()
            return
        super().data_received(data)
        if self.transport.is_closing():
            return
        if self.conn.their_state is h11.IDLE:
            self._arm_header_timer()     # a (keep-alive) request has begun but its headers have not
        elif self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def eof_received(self) -> bool | None:
        if self._lingering:
            self._close_now()
        return None

    def send_400_response(self, msg: str) -> None:
        """What h11 cannot parse (a malformed request line, headers over its size limit) gets
        the service's JSON error instead of uvicorn's plain text."""
        cycle = self.cycle
        if cycle is not None and not cycle.response_complete:
            if cycle.response_started:     # an answer is half written: nothing more can be said
                self._close_now()
                return
            cycle.disconnected = True      # the app (reading a body that broke) stops here
            cycle.message_event.set()
        self._refuse(raw_json_response(400, "Bad Request", "malformed_request", msg,
                                       "an HTTP/1.1 request with headers of at most 16 KiB"))

    def on_response_complete(self) -> None:
        if not self.transport.is_closing() and self.conn.their_state is h11.SEND_BODY:
            self.server_state.total_requests += 1
            self._linger()               # answered before the body ended: never read the rest
            return
        super().on_response_complete()

    # ------------------------------------------------------------------ internals

    def _arm_header_timer(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(self.header_timeout_s, self._headers_too_slow)

    def _headers_too_slow(self) -> None:
        self._header_timer = None
        if self.transport.is_closing() or self.conn.their_state is not h11.IDLE:
            return
        self._refuse(raw_json_response(
            408, "Request Timeout", "header_timeout",
            f"the request headers did not arrive within {self.header_timeout_s:g} s",
            "the request line and headers within ADMAP_HEADER_TIMEOUT_S seconds"))

    def _refuse(self, response: bytes) -> None:
        self._raw.write(response)
        self._linger()

    def _linger(self) -> None:
        """Half-close after the queued answer, discard input, close at EOF or the linger limit."""
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None
        if self._lingering or self._raw.is_closing():
            return
        self._lingering = True
        self.flow.resume_reading()
        if self._raw.can_write_eof():
            self._raw.write_eof()
        self._linger_timer = self.loop.call_later(self.linger_s, self._close_now)

    def _close_now(self) -> None:
        self._cancel_timers()
        if not self._raw.is_closing():
            self._raw.close()

    def _cancel_timers(self) -> None:
        for name in ("_header_timer", "_linger_timer"):
            timer = getattr(self, name, None)
            if timer is not None:
                timer.cancel()
                setattr(self, name, None)


def guarded_protocol(settings: Settings) -> type[GuardedH11Protocol]:
    """The protocol class for uvicorn's ``http=`` with these settings' limits."""
    return type("GuardedH11Protocol", (GuardedH11Protocol,), {
        "header_timeout_s": settings.header_timeout_s, "max_connections": settings.max_connections,
        "retry_after_s": settings.retry_after_s, "linger_bytes": settings.max_body_bytes})
