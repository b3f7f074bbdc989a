"""Slow and stalled clients against a real ``python -m serve`` on 127.0.0.1: they are cut at
their deadlines, hold no inference slot, and good clients, ``/healthz`` and ``/readyz`` keep
answering (JSON) while they run.

Each case is the fault as a client makes it: raw sockets that stop mid-request, trickle a
body, never finish their headers, or stream a chunked body past the limit.
"""
from __future__ import annotations

import json
import select
import socket
import statistics
import threading
import time

import httpx
import pytest

from tests.serve.support import FUSION_LIMITS, error_of, free_port, parts_of, post, running, serve_cmd, server_env

BODY_TIMEOUT_S = 15.0
HEADER_TIMEOUT_S = 3.0
MAX_REQUESTS = 16
SLOW_CLIENTS = 8
HALF_OPEN = 70
KEEP_ALIVE_S = 2.0
MAX_CONNECTIONS = 90
GUARD_LIMITS = dict(ADMAP_MAX_BODY_BYTES=256_000_000, ADMAP_MAX_POINTS=300_000, ADMAP_MAX_QUEUE=8,
                    ADMAP_BODY_TIMEOUT_S=BODY_TIMEOUT_S, ADMAP_HEADER_TIMEOUT_S=HEADER_TIMEOUT_S,
                    ADMAP_KEEP_ALIVE_S=KEEP_ALIVE_S, ADMAP_MAX_REQUESTS=MAX_REQUESTS,
                    ADMAP_MAX_CONNECTIONS=MAX_CONNECTIONS, ADMAP_WORKERS=2, ADMAP_THREADS=1)


@pytest.fixture(scope="module")
def guard_server(fusion_model, tmp_path_factory):
    """The fusion model with the default queue (8), a body limit above 200 MB (so a declared
    200 MB body is within it and only the deadline can end it) and short deadlines."""
    port = free_port()
    log = tmp_path_factory.mktemp("serve_logs") / "guard_server.log"
    with running(serve_cmd(fusion_model, port), server_env(**GUARD_LIMITS), log, port) as srv:
        yield srv


def _head(method: str, path: str, headers: dict) -> bytes:
    return (f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            + "".join(f"{k}: {v}\r\n" for k, v in headers.items()) + "\r\n").encode("latin-1")


def _frame_request(files) -> tuple[dict, bytes]:
    """Headers and body of a real ``POST /predict`` of one frame, as httpx builds it."""
    req = httpx.Request("POST", "http://127.0.0.1/predict", files=parts_of(files))
    return {"Content-Type": req.headers["content-type"]}, req.read()


def _read_to_eof(sock: socket.socket, timeout: float) -> tuple[bytes, float]:
    """Everything the server sends until it closes; (data, seconds until the close)."""
    t0 = time.monotonic()
    sock.settimeout(timeout)
    data = b""
    while chunk := sock.recv(1 << 16):
        data += chunk
    return data, time.monotonic() - t0


def _answer(data: bytes) -> tuple[int, dict, dict]:
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = dict(line.lower().split(": ", 1) for line in lines[1:])
    assert headers["content-type"].startswith("application/json"), data[:300]
    return int(lines[0].split()[1]), headers, json.loads(body)


def _ready(url: str) -> tuple[int, dict]:
    r = httpx.get(url + "/readyz", timeout=10)
    return r.status_code, r.json()


def _wait_for(url: str, key: str, value: int, timeout: float = 20) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        _, body = _ready(url)
        if body[key] == value:
            return body
        assert time.monotonic() < deadline, f"/readyz never had {key} == {value}: {body}"
        time.sleep(0.05)


class SlowUpload:
    """A real frame's ``POST /predict`` whose body goes out at ``rate`` bytes/s (0: not at all
    after ``first`` bytes), on its own thread, until the server answers or closes."""

    def __init__(self, port: int, headers: dict, body: bytes, rate: float, first: int = 0,
                 declared: int | None = None):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=30)
        size = len(body) if declared is None else declared
        self.sock.sendall(_head("POST", "/predict", {**headers, "Content-Length": size}) + body[:first])
        self.body, self.sent, self.rate = body, first, rate
        self.t0 = time.monotonic()
        self.data, self.closed_after = b"", None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        step = 10
        try:
            while self.sent < len(self.body):
                readable, _, _ = select.select([self.sock], [], [], step / self.rate if self.rate else 30)
                if readable:
                    break
                if self.rate:
                    self.sock.sendall(self.body[self.sent:self.sent + step])
                    self.sent += step
            self.data, _ = _read_to_eof(self.sock, 30)
        except OSError as exc:
            self.data += repr(exc).encode()
        self.closed_after = time.monotonic() - self.t0

    def result(self, timeout: float) -> tuple[int, dict, dict]:
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the server neither answered nor closed a slow upload"
        self.sock.close()
        return _answer(self.data)

    def abandon(self) -> None:
        self.sock.close()
        self.thread.join(10)


def test_silent_client_is_cut_at_the_body_deadline_and_holds_no_slot(guard_server, frames):
    """Declares 200 MB (within this server's limit), sends 1 KB, goes silent: while it waits it
    holds no inference slot (a good frame is answered, /readyz is 200 with in_flight 0), and at
    ADMAP_BODY_TIMEOUT_S it gets a JSON 408 and the connection is closed."""
    headers, body = _frame_request(frames[0])
    silent = SlowUpload(guard_server.port, headers, body, rate=0, first=1024, declared=200_000_000)
    assert _wait_for(guard_server.url, "uploading", 1)["in_flight"] == 0
    good = post(guard_server.url, parts_of(frames[0]), {"score_threshold": 0})
    assert good.status_code == 200, good.text
    status, ready = _ready(guard_server.url)
    assert status == 200, ready
    assert ready["in_flight"] == 0, ready
    assert ready["uploading"] == 1, ready
    code, _, answer = silent.result(BODY_TIMEOUT_S + 15)
    assert code == 408, answer
    assert answer["error"]["code"] == "body_timeout", answer
    assert BODY_TIMEOUT_S - 0.5 <= silent.closed_after <= BODY_TIMEOUT_S + 4, silent.closed_after
    assert _wait_for(guard_server.url, "uploading", 0)["open_requests"] == 0


def test_declared_body_over_the_limit_is_refused_at_once(fusion_server):
    """Content-Length 200 MB over a 12 MB limit, 1 KB sent, then silence: 413 JSON at once,
    not at the body deadline, and the connection is closed."""
    limit = FUSION_LIMITS["ADMAP_MAX_BODY_BYTES"]
    with socket.create_connection(("127.0.0.1", fusion_server.port), timeout=30) as s:
        s.sendall(_head("POST", "/predict", {"Content-Type": "multipart/form-data; boundary=BB",
                                             "Content-Length": 200_000_000}) + b"--BB\r\n" + b"x" * 1018)
        data, took = _read_to_eof(s, 30)
    code, _, answer = _answer(data)
    assert code == 413
    assert answer["error"]["code"] == "body_too_large"
    assert str(limit) in answer["error"]["expected"]
    assert took < FUSION_LIMITS["ADMAP_BODY_TIMEOUT_S"] / 2, took


def _good_latencies(url: str, files, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t = time.perf_counter()
        r = post(url, parts_of(files), {"score_threshold": 0})
        out.append(time.perf_counter() - t)
        assert r.status_code == 200, r.text
        status, ready = _ready(url)
        assert status == 200, ready
    return out


def test_slow_uploaders_do_not_lock_out_good_clients(guard_server, frames):
    """Eight clients uploading a real frame at ~100 bytes/s (the queue is 8): good clients get
    200 (no 503), /readyz stays 200 and /healthz answers while they run; each slow client
    gets a JSON 408 at its deadline. Prints the load figures."""
    headers, body = _frame_request(frames[1])
    alone = _good_latencies(guard_server.url, frames[1], 3)
    slow = [SlowUpload(guard_server.port, headers, body, rate=100) for _ in range(SLOW_CLIENTS)]
    _wait_for(guard_server.url, "uploading", SLOW_CLIENTS)
    t_start = time.monotonic()
    during = _good_latencies(guard_server.url, frames[1], 3)
    health = httpx.get(guard_server.url + "/healthz", timeout=5)
    assert health.status_code == 200
    assert health.json() == {"status": "alive"}
    status, ready = _ready(guard_server.url)
    assert status == 200, ready
    assert ready["uploading"] == SLOW_CLIENTS, ready
    assert ready["in_flight"] == 0, ready
    assert time.monotonic() - t_start < BODY_TIMEOUT_S - 1, "good clients were not served while slow ones ran"
    answers = [s.result(BODY_TIMEOUT_S + 15) for s in slow]
    assert [a[0] for a in answers] == [408] * SLOW_CLIENTS, answers
    assert all(s.sent < len(body) for s in slow)
    print("\nLOAD slow-uploaders " + json.dumps({
        "slow_clients": SLOW_CLIENTS, "slow_rate_bytes_per_s": 100, "good_requests": len(alone) + len(during),
        "answers": {"good_200": len(alone) + len(during), "good_503": 0,
                    "slow_408": sum(a[0] == 408 for a in answers)},
        "good_latency_ms_alone_median": round(1000 * statistics.median(alone), 1),
        "good_latency_ms_with_slow_median": round(1000 * statistics.median(during), 1),
        "good_latency_ms_with_slow_max": round(1000 * max(during), 1)}))


def test_past_the_request_limit_the_refusal_is_json(guard_server, frames):
    """ADMAP_MAX_REQUESTS stalled uploads: the next /predict gets a JSON 503 with Retry-After,
    while /healthz and /readyz still answer 200."""
    headers, body = _frame_request(frames[2])
    stalled = [SlowUpload(guard_server.port, headers, body, rate=0, first=100) for _ in range(MAX_REQUESTS)]
    try:
        _wait_for(guard_server.url, "open_requests", MAX_REQUESTS)
        r = post(guard_server.url, parts_of(frames[2]))
        assert r.status_code == 503, r.text
        assert r.headers["retry-after"], r.text
        assert error_of(r)["code"] == "overloaded"
        assert str(MAX_REQUESTS) in r.json()["error"]["message"]
        assert httpx.get(guard_server.url + "/healthz", timeout=5).status_code == 200
        assert _ready(guard_server.url)[0] == 200
    finally:
        for s in stalled:
            s.abandon()
    _wait_for(guard_server.url, "open_requests", 0)
    assert post(guard_server.url, parts_of(frames[2])).status_code == 200


def test_unfinished_headers_are_closed_and_do_not_block(guard_server, frames):
    """70 connections that never finish their headers (and one that trickles a header byte
    every 0.3 s): /predict and /healthz answer correctly meanwhile, and the server closes each
    of them with a JSON 408 at ADMAP_HEADER_TIMEOUT_S."""
    t0 = time.monotonic()
    half = []
    for _ in range(HALF_OPEN):
        s = socket.create_connection(("127.0.0.1", guard_server.port), timeout=30)
        s.sendall(b"POST /predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Ty")
        half.append(s)
    trickle = socket.create_connection(("127.0.0.1", guard_server.port), timeout=30)
    stop = threading.Event()

    def drip():
        for byte in b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Padding: " + b"a" * 200:
            if stop.wait(0.3):
                return
            try:
                trickle.send(bytes([byte]))
            except OSError:
                return

    dripper = threading.Thread(target=drip, daemon=True)
    dripper.start()
    health = httpx.get(guard_server.url + "/healthz", timeout=5)
    assert health.status_code == 200
    assert health.json() == {"status": "alive"}
    r = post(guard_server.url, parts_of(frames[3]), {"score_threshold": 0})
    assert r.status_code == 200, r.text
    assert r.json()["num_elements"] > 0, r.text
    assert time.monotonic() - t0 < HEADER_TIMEOUT_S, "the half-open connections were closed before the checks"
    try:
        for s in [*half, trickle]:
            with s:
                data, _ = _read_to_eof(s, HEADER_TIMEOUT_S + 10)
            code, _, answer = _answer(data)
            assert code == 408, answer
            assert answer["error"]["code"] == "header_timeout", answer
        closed_after = time.monotonic() - t0
    finally:
        stop.set()
        dripper.join(5)
    assert HEADER_TIMEOUT_S - 0.5 <= closed_after <= HEADER_TIMEOUT_S + 5, closed_after
    assert httpx.get(guard_server.url + "/healthz", timeout=5).status_code == 200


def test_chunked_body_over_the_limit_is_refused_before_it_ends(fusion_server):
    """A chunked upload of 10x the body limit, 64 KB chunks, reading between chunks: the JSON
    413 arrives once the limit is passed, long before the client could finish."""
    limit = FUSION_LIMITS["ADMAP_MAX_BODY_BYTES"]
    chunk = b"x" * 65536
    total = 10 * limit
    with socket.create_connection(("127.0.0.1", fusion_server.port), timeout=30) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 65536)
        s.sendall(_head("POST", "/predict", {"Content-Type": "multipart/form-data; boundary=BB",
                                             "Transfer-Encoding": "chunked"}))
        first = b'--BB\r\nContent-Disposition: form-data; name="CAM_FRONT"; filename="a.jpg"\r\n\r\n'
        s.sendall(b"%x\r\n%s\r\n" % (len(first), first))
        sent, data = len(first), b""
        while sent < total:
            if select.select([s], [], [], 0)[0]:
                break
            s.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
            sent += len(chunk)
        rest, _ = _read_to_eof(s, 30)
        data += rest
    code, _, answer = _answer(data)
    assert code == 413, answer
    assert answer["error"]["code"] == "body_too_large", answer
    assert limit < sent < limit + 4_000_000, f"refused after {sent} bytes, the limit is {limit}"
    print(f"\nLOAD chunked-over-limit: refused after {sent} bytes sent (limit {limit}, body {total})")


def _healthz_keep_alive(sock: socket.socket) -> None:
    """One complete keep-alive ``GET /healthz`` on ``sock``, its answer read."""
    sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    data = b""
    while b'"alive"' not in data:
        chunk = sock.recv(4096)
        assert chunk, data
        data += chunk
    assert data.startswith(b"HTTP/1.1 200"), data


def test_keep_alive_connections_are_closed_idle_and_half_sent(guard_server):
    """After a complete request, an idle keep-alive connection is closed after
    ADMAP_KEEP_ALIVE_S, and one whose next request stops mid-headers gets the JSON 408 at
    ADMAP_HEADER_TIMEOUT_S."""
    with socket.create_connection(("127.0.0.1", guard_server.port), timeout=30) as idle, \
            socket.create_connection(("127.0.0.1", guard_server.port), timeout=30) as half:
        _healthz_keep_alive(idle)
        _healthz_keep_alive(half)
        half.sendall(b"GET /readyz HTTP/1.1\r\nHo")
        data, idle_after = _read_to_eof(idle, KEEP_ALIVE_S + 10)
        assert data == b"", (data, idle_after)
        assert KEEP_ALIVE_S - 0.5 <= idle_after <= KEEP_ALIVE_S + 3, (data, idle_after)
        data, _ = _read_to_eof(half, HEADER_TIMEOUT_S + 10)
    code, _, answer = _answer(data)
    assert code == 408, answer
    assert answer["error"]["code"] == "header_timeout", answer


def test_past_the_connection_limit_the_refusal_is_json(guard_server):
    """ADMAP_MAX_CONNECTIONS open connections: the next one gets a JSON 503 and is closed; once
    the server closed the idle ones (header deadline), it answers again."""
    _wait_for(guard_server.url, "open_requests", 0)
    time.sleep(2.5)      # earlier tests' lingering connections are gone
    socks, refused = [], None
    try:
        for i in range(MAX_CONNECTIONS + 5):
            s = socket.create_connection(("127.0.0.1", guard_server.port), timeout=30)
            socks.append(s)
            if select.select([s], [], [], 0.05)[0]:
                refused = i
                break
        assert refused == MAX_CONNECTIONS, f"refused at connection {refused}, the limit is {MAX_CONNECTIONS}"
        data, _ = _read_to_eof(socks[-1], 10)
        code, headers, answer = _answer(data)
        assert code == 503, answer
        assert answer["error"]["code"] == "too_many_connections", answer
        assert headers["retry-after"], answer
    finally:
        for s in socks:
            s.close()
    deadline = time.monotonic() + HEADER_TIMEOUT_S + 10
    while True:
        try:
            if httpx.get(guard_server.url + "/healthz", timeout=5).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, "the server did not answer again after the connections closed"
        time.sleep(0.2)


@pytest.mark.parametrize("request_bytes", [b"BLAH\r\n\r\n", b"GET /healthz HTTP/1.1\r\nX-Big: " + b"a" * 20000,
                                           b"POST /predict HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n"
                                           b"Content-Type: multipart/form-data; boundary=BB\r\n\r\nzz\r\n"],
                         ids=["bad_request_line", "headers_over_16k", "bad_chunk_size"])
def test_unparsable_requests_get_a_json_400(guard_server, request_bytes):
    with socket.create_connection(("127.0.0.1", guard_server.port), timeout=30) as s:
        s.sendall(request_bytes)
        data, _ = _read_to_eof(s, 10)
    code, _, answer = _answer(data)
    assert code == 400, answer
    assert answer["error"]["code"] == "malformed_request", answer
    assert httpx.get(guard_server.url + "/healthz", timeout=5).status_code == 200
