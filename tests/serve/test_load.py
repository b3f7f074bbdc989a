"""Load: concurrent clients get their own frame's answer; a full queue answers 503 + Retry-After."""
from __future__ import annotations

import threading
import time

import httpx

from tests.serve.support import API_TOKEN, parts_of, post, same_elements


CLIENTS = 8
REQUEST_TIMEOUT_S = 120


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
    results = _burst(fusion_server.url, [parts_of(f) for f in frames[:CLIENTS]])
    wall = time.monotonic() - t0
    for i, (status, _, body) in enumerate(results):
        assert status == 200, (i, status, body)
        assert body["elements"] == serial[i]["elements"], f"client {i} got another frame's answer"
        assert body["model_id"] == serial[i]["model_id"]
    queued = [body["timing_ms"]["queue"] for _, _, body in results]
    assert max(queued) > 0.0
    assert wall < REQUEST_TIMEOUT_S
    assert fusion_server.alive()


def test_full_queue_answers_503_with_retry_after(camera_server, frames):
    """ADMAP_MAX_QUEUE=1: of a burst of 6, those that find the slot taken get 503 at once."""
    auth = {"Authorization": f"Bearer {API_TOKEN}"}
    serial = post(camera_server.url, parts_of(frames[3]), {"score_threshold": 0}, headers=auth)
    assert serial.status_code == 200, serial.text
    results = _burst(camera_server.url, [parts_of(frames[3]) for _ in range(6)], headers=auth)
    statuses = [s for s, _, _ in results]
    assert set(statuses) <= {200, 503}, results
    assert statuses.count(200) >= 1 and statuses.count(503) >= 1, statuses
    for status, headers, body in results:
        if status == 503:
            assert headers["retry-after"] == "2"
            assert body["error"]["code"] == "overloaded"
        else:
            assert same_elements(body["elements"], serial.json()["elements"])
    again = post(camera_server.url, parts_of(frames[3]), {"score_threshold": 0}, headers=auth)
    assert again.status_code == 200
    assert same_elements(again.json()["elements"], serial.json()["elements"])
    ready = httpx.get(camera_server.url + "/readyz", timeout=10)
    assert ready.status_code == 200 and ready.json()["in_flight"] == 0
