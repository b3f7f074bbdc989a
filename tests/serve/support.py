"""Shared fixtures for the serve tests: exported tiny models, synthetic frames, real servers.

Servers are ``python -m serve`` / ``uvicorn --factory`` subprocesses on 127.0.0.1 and a free
port, started once per session, always terminated. The exported tiny models
(``fusion_model`` / ``camera_model``) come from ``tests/conftest.py``.
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests import REPO

NUM_FRAMES = 8
START_TIMEOUT_S = 120


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    """Linux: the server gets SIGTERM if the test process dies without tearing down."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class Server:
    """A service subprocess; ``url`` once /readyz answered 200."""

    def __init__(self, cmd: list[str], env: dict, log: Path, port: int, cwd: Path = REPO):
        self.cmd, self.log_path, self.port = cmd, log, port
        self.url = f"http://127.0.0.1:{port}"
        self._log = open(log, "wb")
        self.proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=self._log, stderr=subprocess.STDOUT,
                                     preexec_fn=_die_with_parent)

    def wait_ready(self, timeout: float = START_TIMEOUT_S) -> Server:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        self.stop()
        raise RuntimeError(f"server not ready after {timeout} s:\n{self.log()}")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")[-4000:]

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()
        return self.proc.returncode


def server_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ADMAP_")}
    env.update(PYTHONPATH=str(REPO), ADMAP_THREADS="2", ADMAP_LOG_LEVEL="warning")
    env.update({k: str(v) for k, v in extra.items()})
    return env


@contextlib.contextmanager
def running(cmd: list[str], env: dict, log: Path, port: int):
    srv = Server(cmd, env, log, port)
    try:
        yield srv.wait_ready()
    finally:
        srv.stop()


def serve_cmd(model_dir, port: int, *args) -> list[str]:
    return [sys.executable, "-m", "serve", "--model", str(model_dir), "--port", str(port), *args]


# ---------------------------------------------------------------- request building

def parts_of(files: dict, drop=(), replace=None, extra=()) -> list:
    """httpx ``files=`` list from frame files (admap.data layout), with edits."""
    replace = replace or {}
    out = []
    for fname, data in files.items():
        stem, ext = fname.rsplit(".", 1)
        name = {"calibration": "calibration", "points": "points"}.get(stem, stem)
        if fname == "gt.json" or name in drop:
            continue
        ctype = {"jpg": "image/jpeg", "png": "image/png", "json": "application/json"}.get(
            ext, "application/octet-stream")
        if name in replace:
            value = replace[name]
            if value is None:
                continue
            if isinstance(value, tuple):
                out.append((name, value))
                continue
            data = value
        out.append((name, (fname, data, ctype)))
    out.extend(extra)
    return out


def calibration_of(files: dict) -> dict:
    return json.loads(files["calibration.json"])


def error_of(resp: httpx.Response) -> dict:
    assert resp.headers["content-type"].startswith("application/json"), resp.text[:200]
    body = resp.json()
    assert set(body) == {"error"}, body
    err = body["error"]
    assert isinstance(err["field"], str)
    assert err["field"]
    assert isinstance(err["message"], str)
    assert err["message"]
    return err


def post(url: str, files=None, params=None, timeout: float = 60, **kw) -> httpx.Response:
    return httpx.post(url + "/predict", files=files, params=params, timeout=timeout, **kw)


# ---------------------------------------------------------------- fixtures

@pytest.fixture(scope="session")
def frames() -> list[dict]:
    """Encoded synthetic frames {file name: bytes}, different scenes, same rig."""
    from admap.data import encode_frame
    from admap.data.synthetic import generate_frame

    return [encode_frame(generate_frame(seed)) for seed in range(NUM_FRAMES)]


@pytest.fixture(scope="session")
def frame_dir(tmp_path_factory, frames) -> Path:
    d = tmp_path_factory.mktemp("serve_frame")
    for name, data in frames[0].items():
        (d / name).write_bytes(data)
    return d


# One inference thread: the random-weight tiny model's answers for different frames differ by
# less than multi-threaded float noise, so the fusion server runs on one thread and answers are
# compared exactly.
FUSION_LIMITS = dict(ADMAP_MAX_BODY_BYTES=12_000_000, ADMAP_MAX_POINTS=300_000, ADMAP_MAX_IMAGE_PIXELS=4_000_000,
                     ADMAP_MAX_QUEUE=8, ADMAP_BODY_TIMEOUT_S=3, ADMAP_WORKERS=2, ADMAP_THREADS=1)


@pytest.fixture(scope="session")
def fusion_server(fusion_model, tmp_path_factory):
    """Fusion model, ORT on one thread (bit-reproducible), ``python -m serve`` with the default
    host, small limits."""
    port = free_port()
    log = tmp_path_factory.mktemp("serve_logs") / "fusion_server.log"
    with running(serve_cmd(fusion_model, port), server_env(**FUSION_LIMITS), log, port) as srv:
        yield srv


API_TOKEN = "test-token-" + "x" * 20


@pytest.fixture(scope="session")
def camera_server(camera_model, tmp_path_factory):
    """Camera model, TorchScript, started as a deployment would (uvicorn factory, env only),
    bearer token on, a queue of one."""
    port = free_port()
    log = tmp_path_factory.mktemp("serve_logs") / "camera_server.log"
    env = server_env(ADMAP_MODEL_DIR=camera_model, ADMAP_BACKEND="ts", ADMAP_API_TOKEN=API_TOKEN,
                     ADMAP_MAX_QUEUE=1, ADMAP_RETRY_AFTER_S=2)
    cmd = [sys.executable, "-m", "uvicorn", "serve.app:create_app", "--factory", "--host", "127.0.0.1",
           "--port", str(port), "--log-level", "warning"]
    with running(cmd, env, log, port) as srv:
        yield srv


def reference_outputs(model_dir: Path, files: dict) -> dict:
    """What the model says for this frame, without the service: admap.data + admap.deploy.runtime."""
    from admap.data import decode_frame, preprocess
    from admap.deploy.runtime import ModelDir, open_backend

    md = ModelDir.open(model_dir)
    cfg = md.manifest["config"]
    frame = decode_frame({k: v for k, v in files.items() if k != "gt.json"}, cfg["camera_names"])
    x = preprocess(frame, cfg["camera_names"], tuple(cfg["image_size"]), cfg["image_scale"],
                   cfg["img_mean"], cfg["img_std"])
    if cfg["modality"] != "fusion":
        x.pop("points")
    return open_backend(md, "ort", threads=2).run(x)


SCORE_ATOL = 1e-5
POINT_ATOL = 1e-3


def same_elements(got: list, want: list, score_atol: float = SCORE_ATOL, point_atol: float = POINT_ATOL) -> bool:
    """Equal answers up to float noise (another backend or thread count: ~1e-7 in scores,
    ~1e-5 m in points), where near-tied elements may swap places: match each element to one
    of the same class."""
    if len(got) != len(want):
        return False
    free = list(range(len(got)))
    for w in want:
        wp = np.asarray(w["points"])
        for j in free:
            g = got[j]
            if (g["class"], g["label"]) == (w["class"], w["label"]) and abs(g["score"] - w["score"]) <= score_atol \
                    and np.abs(np.asarray(g["points"]) - wp).max() <= point_atol:
                free.remove(j)
                break
        else:
            return False
    return True
