"""Requests at once: past ``ADMAP_MAX_REQUESTS`` open requests a new one gets a JSON 503.

This bounds what slow uploads can pin (each open request may buffer up to the body limit)
without a plain-text answer from the server underneath. Liveness and readiness
(``GET /healthz``, ``GET /readyz``) are never refused here: they cost nothing and must keep
answering while uploads are slow.
"""
from __future__ import annotations

import json

EXEMPT = {("GET", "/healthz"), ("HEAD", "/healthz"), ("GET", "/readyz"), ("HEAD", "/readyz")}


class RequestLimit:
    """ASGI middleware counting open HTTP requests in ``counts.open_requests`` (shared with
    ``/readyz``), refusing past ``max_requests``."""

    def __init__(self, app, counts, max_requests: int, retry_after_s: int):
        self.app, self.counts = app, counts
        self.max_requests, self.retry_after_s = max_requests, retry_after_s

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or (scope["method"], scope["path"]) in EXEMPT:
            await self.app(scope, receive, send)
            return
        if self.counts.open_requests >= self.max_requests:
            await self._refuse(send)
            return
        self.counts.open_requests += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.counts.open_requests -= 1

    async def _refuse(self, send) -> None:
        body = json.dumps({"error": {
            "code": "overloaded", "field": "server",
            "message": f"{self.counts.open_requests} requests open, the limit is {self.max_requests}",
            "expected": f"retry after {self.retry_after_s} s (ADMAP_MAX_REQUESTS)"}}).encode()
        await send({"type": "http.response.start", "status": 503, "headers": [
            (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
            (b"retry-after", str(self.retry_after_s).encode())]})
        await send({"type": "http.response.body", "body": body})
