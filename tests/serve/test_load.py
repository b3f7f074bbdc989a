"""Load: concurrent clients get their own frame's answer; a full queue answers 503 + Retry-After.

Concurrency is made certain rather than hoped for: a :class:`HeldRequest` sends all of a frame
but its last bytes over a raw socket, so the server is receiving it (``/readyz`` counts it in
``uploading``; an upload holds no queue slot) and cannot finish it until
:meth:`HeldRequest.release`. Releasing held frames together completes their bodies in the same
instant, so they all compete for the queue at once, whatever the thread scheduling.
"""
from __future__ import annotations

import json
import socket
import time

import httpx

from tests.serve.support import API_TOKEN, parts_of, post, same_elements

CLIENTS = 8
REQUEST_TIMEOUT_S = 120
HELD_BYTES = 64


class HeldRequest:
    """``POST /predict`` of one frame, sent but for its last :data:`HELD_BYTES` bytes."""

    def __init__(self, port: int, files, params=None, headers=None):
        req = httpx.Request("POST", f"http://127.0.0.1:{port}/predict", files=files, params=params, headers=headers)
        body = req.read()
        head = f"POST {req.url.raw_path.decode()} HTTP/1.1\r\n" + "".join(
            f"{k}: {v}\r\n" for k, v in req.headers.items()) + "Connection: close\r\n\r\n"
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=REQUEST_TIMEOUT_S)
        self.sock.sendall(head.encode("latin-1") + body[:-HELD_BYTES])
        self.rest = body[-HELD_BYTES:]

    def release(self) -> None:
        if self.rest:
            self.sock.sendall(self.rest)
            self.rest = b""

    def response(self) -> tuple:
        """(status, headers, json) once the server answered and closed the connection."""
        data = b""
        with self.sock:
            while chunk := self.sock.recv(1 << 16):
                data += chunk
        head, _, body = data.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        headers = dict(line.lower().split(": ", 1) for line in lines[1:])
        return int(lines[0].split()[1]), headers, json.loads(body)


def wait_uploading(url: str, n: int, timeout: float = 30) -> dict:
    """/readyz once it counts ``n`` requests receiving their body (uploads hold no queue slot,
    so it answers 200 meanwhile)."""
    deadline = time.monotonic() + timeout
    while True:
        r = httpx.get(url + "/readyz", timeout=10)
        if r.json()["uploading"] == n:
            assert r.status_code == 200, r.json()
            assert r.json()["in_flight"] == 0, r.json()
            return r
        assert time.monotonic() < deadline, f"never {n} uploads at once: {r.json()}"
        time.sleep(0.02)


def test_eight_concurrent_clients_get_their_own_answers(fusion_server, frames):
    assert len(frames) >= CLIENTS
    serial = []
    for f in frames[:CLIENTS]:
        r = post(fusion_server.url, parts_of(f), {"score_threshold": 0})
        assert r.status_code == 200, r.text
        serial.append(r.json())
    for i in range(CLIENTS):
        for j in range(i + 1, CLIENTS):
            assert serial[i]["elements"] != serial[j]["elements"], \
                f"frames {i} and {j} give the same answer: the comparison below could not tell them apart"
    t0 = time.monotonic()
    held = [HeldRequest(fusion_server.port, parts_of(f), {"score_threshold": 0}) for f in frames[:CLIENTS]]
    try:
        wait_uploading(fusion_server.url, CLIENTS)   # all eight nearly sent: released together
    finally:
        for h in held:
            h.release()
    results = [h.response() for h in held]
    wall = time.monotonic() - t0
    for i, (status, _, body) in enumerate(results):
        assert status == 200, (i, status, body)
        assert body["elements"] == serial[i]["elements"], f"client {i} got another frame's answer"
        assert body["model_id"] == serial[i]["model_id"]
    timing = [body["timing_ms"] for _, _, body in results]
    assert all(t["queue"] >= 0 for t in timing)
    # One inference thread, and no frame could reach it before the release (all eight were
    # receiving before it): the last answer waited for all eight inferences (rounded to 0.01 ms each).
    assert max(t["total"] for t in timing) >= sum(t["inference"] for t in timing) - 0.1, timing
    assert wall < REQUEST_TIMEOUT_S
    assert fusion_server.alive()


def test_full_queue_answers_503_with_retry_after(camera_server, frames):
    """ADMAP_MAX_QUEUE=1: eight held frames complete their bodies in the same instant; the first
    takes the only slot and the others, checked while it runs, get 503 + Retry-After (a JSON
    error naming the server); afterwards the server answers as before."""
    auth = {"Authorization": f"Bearer {API_TOKEN}"}
    serial = post(camera_server.url, parts_of(frames[3]), {"score_threshold": 0}, headers=auth)
    assert serial.status_code == 200, serial.text
    held = [HeldRequest(camera_server.port, parts_of(frames[3]), {"score_threshold": 0}, auth) for _ in range(CLIENTS)]
    try:
        wait_uploading(camera_server.url, CLIENTS)
    finally:
        for h in held:
            h.release()
    results = [h.response() for h in held]
    statuses = [status for status, _, _ in results]
    assert set(statuses) <= {200, 503}, statuses
    assert statuses.count(200) >= 1, statuses
    assert statuses.count(503) >= 1, statuses
    for status, headers, body in results:
        if status == 503:
            assert headers["retry-after"] == "2"
            assert body["error"]["code"] == "overloaded"
            assert body["error"]["field"] == "server"
            assert "queue is full" in body["error"]["message"]
        else:
            assert same_elements(body["elements"], serial.json()["elements"])
    again = post(camera_server.url, parts_of(frames[3]), {"score_threshold": 0}, headers=auth)
    assert again.status_code == 200
    assert same_elements(again.json()["elements"], serial.json()["elements"])
    ready = httpx.get(camera_server.url + "/readyz", timeout=10)
    assert ready.status_code == 200
    assert ready.json()["in_flight"] == 0
    assert ready.json()["uploading"] == 0
