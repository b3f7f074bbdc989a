"""Load: concurrent clients get their own frame's answer; a full queue answers 503 + Retry-After.

Concurrency is made certain rather than hoped for: a :class:`HeldRequest` sends all of a frame
but its last bytes over a raw socket, so the server has admitted it (``/readyz`` counts it in
``in_flight``) and cannot finish it until :meth:`HeldRequest.release`. Holding frames that way
fills the queue, or puts several frames in flight together, whatever the thread scheduling.
"""
from __future__ import annotations

import json
import socket
import threading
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


def wait_in_flight(url: str, n: int, timeout: float = 30) -> dict:
    """/readyz once it counts ``n`` frames in flight (it answers 503 while the queue is full)."""
    deadline = time.monotonic() + timeout
    while True:
        r = httpx.get(url + "/readyz", timeout=10)
        if r.json()["in_flight"] == n:
            return r
        assert time.monotonic() < deadline, f"never {n} frames in flight: {r.json()}"
        time.sleep(0.02)


def _burst(url: str, bodies: list, headers=None) -> list:
    """One request per body, all released at once; (status, headers, json) per request."""
    results = [None] * len(bodies)
    barrier = threading.Barrier(len(bodies))

    def client(i):
        barrier.wait(timeout=30)
        try:
            r = post(url, bodies[i], {"score_threshold": 0}, timeout=REQUEST_TIMEOUT_S, headers=headers)
            results[i] = (r.status_code, r.headers, r.json())
        except Exception as exc:  # noqa: BLE001 - recorded and asserted on below
            results[i] = (None, {}, repr(exc))

    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(len(bodies))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(REQUEST_TIMEOUT_S + 30)
    assert not any(t.is_alive() for t in threads), "a client hung"
    return results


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
        wait_in_flight(fusion_server.url, CLIENTS)   # all eight admitted: served side by side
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
    # One inference thread, and no frame could reach it before the release: the last answer
    # waited for all eight inferences (rounded to 0.01 ms each).
    assert max(t["total"] for t in timing) >= sum(t["inference"] for t in timing) - 0.1, timing
    assert wall < REQUEST_TIMEOUT_S
    assert fusion_server.alive()


def test_full_queue_answers_503_with_retry_after(camera_server, frames):
    """ADMAP_MAX_QUEUE=1: while a held frame has the only slot, /readyz says not ready and every
    request of a burst of 6 gets 503 + Retry-After at once; the held frame is then answered."""
    auth = {"Authorization": f"Bearer {API_TOKEN}"}
    serial = post(camera_server.url, parts_of(frames[3]), {"score_threshold": 0}, headers=auth)
    assert serial.status_code == 200, serial.text
    held = HeldRequest(camera_server.port, parts_of(frames[3]), {"score_threshold": 0}, auth)
    try:
        full = wait_in_flight(camera_server.url, 1)
        results = _burst(camera_server.url, [parts_of(frames[3]) for _ in range(6)], headers=auth)
    finally:
        held.release()
    assert full.status_code == 503 and full.json()["ready"] is False and full.json()["max_queue"] == 1
    assert [s for s, _, _ in results] == [503] * 6, results
    for _, headers, body in results:
        assert headers["retry-after"] == "2"
        assert body["error"]["code"] == "overloaded" and body["error"]["field"] == "server"
    status, _, body = held.response()
    assert status == 200, body
    assert same_elements(body["elements"], serial.json()["elements"])
    again = post(camera_server.url, parts_of(frames[3]), {"score_threshold": 0}, headers=auth)
    assert again.status_code == 200
    assert same_elements(again.json()["elements"], serial.json()["elements"])
    ready = httpx.get(camera_server.url + "/readyz", timeout=10)
    assert ready.status_code == 200 and ready.json()["in_flight"] == 0
