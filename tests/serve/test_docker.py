"""The Dockerfile, replayed without a Docker engine: its pip steps in a fresh virtualenv, then
the service started as its CMD starts it, probed with its HEALTHCHECK.

In the replay torch==2.13.0+cpu comes from this machine's wheels (pip's configured find-links)
instead of the PyTorch CPU index, and pip's wheel cache is kept; everything else is the
Dockerfile's own commands, run in order in a copy of what its COPY steps bring in. Set
``ADMAP_SKIP_DOCKER_REPLAY=1`` only where pip has no network at all.
"""
from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import httpx
import pytest

from tests.serve.support import REPO, Server, free_port, parts_of

DOCKERFILE = REPO / "Dockerfile"
TORCH_INDEX = "https://download.pytorch.org/whl/cpu"
STEP_TIMEOUT_S = 240

pytestmark = pytest.mark.skipif(os.environ.get("ADMAP_SKIP_DOCKER_REPLAY") == "1",
                                reason="ADMAP_SKIP_DOCKER_REPLAY=1: pip has no network here")


def instructions(path: Path = DOCKERFILE) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) in order, continuation lines joined, comments dropped."""
    out, buf = [], ""
    for line in path.read_text().splitlines():
        if not buf and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.rstrip().endswith("\\"):
            buf += line.rstrip()[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def exec_form(args: str) -> list[str]:
    assert args.startswith("["), f"use the exec form (JSON array), got {args!r}"
    return json.loads(args)


def env_of(args: str) -> dict:
    return dict(tok.split("=", 1) for tok in shlex.split(args))


def _name(req: str) -> str:
    return re.split(r"[<>=!~;\[ ]", req, maxsplit=1)[0].strip().lower().replace("_", "-")


def pinned_requirements() -> dict[str, str]:
    """The constraints.txt pin of every requirement of the image (the package and its [serve] extra)."""
    py = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    pins = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        name, _, version = line.split("#")[0].strip().partition("==")
        if name:
            pins[_name(name)] = version.strip()
    reqs = [_name(r) for r in py["dependencies"] + py["optional-dependencies"]["serve"]]
    missing = [r for r in reqs if r not in pins]
    assert not missing, f"not pinned in constraints.txt: {missing}"
    return {r: pins[r] for r in reqs}


def test_dockerfile_shape():
    ins = instructions()
    kinds = [k for k, _ in ins]
    assert ins[0] == ("FROM", "python:3.11-slim")
    user = [a for k, a in ins if k == "USER"]
    assert user, "the image must not run as root"
    assert user[-1] not in ("root", "0"), "the image must not run as root"
    assert kinds.index("USER") < kinds.index("CMD")
    health = next(a for k, a in ins if k == "HEALTHCHECK")
    assert "CMD" in health
    assert "serve.healthcheck" in health
    runs = [a for k, a in ins if k == "RUN"]
    torch_step = [r for r in runs if "torch" in shlex.split(r)]
    assert len(torch_step) == 1
    assert f"--index-url {TORCH_INDEX}" in torch_step[0]
    assert all("-c constraints.txt" in r for r in runs if "pip install" in r)  # the one list of exact pins
    assert runs.index(torch_step[0]) < next(i for i, r in enumerate(runs) if ".[serve]" in r)
    env = {}
    for k, a in ins:
        if k == "ENV":
            env.update(env_of(a))
    assert env["ADMAP_MODEL_DIR"] == "/models/admap"
    ignore = (REPO / ".dockerignore").read_text().split()
    assert "*" in ignore
    assert "!serve/" in ignore
    assert "!admap/" in ignore


def _replay_env(venv: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ADMAP_", "PYTHON", "VIRTUAL_ENV"))}
    env["PATH"] = f"{venv / 'bin'}:{env.get('PATH', '')}"
    env["VIRTUAL_ENV"] = str(venv)
    return env


def _pip_steps(run_args: str) -> list[list[str]]:
    """The shell commands of one RUN, split on ``&&``, each as argv."""
    return [shlex.split(cmd) for cmd in re.split(r"\s*&&\s*", run_args) if cmd.strip()]


def test_dockerfile_replay(fusion_model, frames, tmp_path):
    ins = instructions()
    ctx = tmp_path / "image"
    ctx.mkdir()
    for kind, args in ins:
        if kind == "COPY" and not args.startswith("--"):
            src, dst = args.split()
            target = ctx / dst
            if (REPO / src).is_dir():
                shutil.copytree(REPO / src, target, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
            else:
                shutil.copy(REPO / src, target)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    env = _replay_env(venv)
    docker_env = {}
    for kind, args in ins:
        if kind == "ENV":
            docker_env.update(env_of(args))
        if kind != "RUN":
            continue
        for argv in _pip_steps(args):
            if argv[0] in ("useradd", "groupadd", "chown", "mkdir"):
                continue
            assert argv[:3] == ["python", "-m", "pip"] or argv[0] == "python", argv
            argv = [str(venv / "bin" / "python"), *argv[1:]]
            if TORCH_INDEX in argv:
                # this machine's CPU wheel instead of the PyTorch index; "+cpu" so that no
                # other index can ever hand over a CUDA build
                i = argv.index("--index-url")
                del argv[i:i + 2]
                argv = [f"torch=={pinned_requirements()['torch']}+cpu" if a == "torch" else a for a in argv]
            t0 = time.monotonic()
            run = subprocess.run(argv, cwd=ctx, env=env, capture_output=True, text=True, timeout=STEP_TIMEOUT_S)
            assert run.returncode == 0, (argv, run.stdout[-3000:], run.stderr[-3000:])
            print(f"replayed {' '.join(argv[1:6])} ... in {time.monotonic() - t0:.0f} s")
    freeze = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "list", "--format=json"], env=env,
                            capture_output=True, text=True, check=True, timeout=60).stdout
    installed = {p["name"].lower().replace("_", "-"): p["version"] for p in json.loads(freeze)}
    for name, version in pinned_requirements().items():
        assert installed.get(name, "").split("+")[0] == version, (name, installed.get(name), version)
    assert installed["torch"] == pinned_requirements()["torch"] + "+cpu"
    port = free_port()
    docker_env.pop("PIP_NO_CACHE_DIR", None)
    run_env = {**env, **docker_env, "ADMAP_MODEL_DIR": str(fusion_model), "ADMAP_HOST": "127.0.0.1",
               "ADMAP_PORT": str(port), "ADMAP_THREADS": "2"}
    cmd = exec_form([a for k, a in ins if k == "CMD"][-1])
    assert cmd[0] == "python"
    workdir = tmp_path / "cwd"
    workdir.mkdir()
    log = tmp_path / "server.log"
    # from a folder without sources: the installed package alone must serve
    srv = Server([str(venv / "bin" / "python"), *cmd[1:]], run_env, log, port, cwd=workdir)
    try:
        srv.wait_ready(120)
        health = next(a for k, a in ins if k == "HEALTHCHECK")
        hc = exec_form(health[health.index("CMD") + 3:].strip())
        probe = subprocess.run([str(venv / "bin" / "python"), *hc[1:]], cwd=workdir, env=run_env,
                               capture_output=True, text=True, timeout=30)
        assert probe.returncode == 0, probe.stderr
        assert httpx.get(srv.url + "/healthz", timeout=10).json() == {"status": "alive"}
        r = httpx.post(srv.url + "/predict", files=parts_of(frames[0]), params={"score_threshold": 0}, timeout=60)
        assert r.status_code == 200, r.text[:300]
        assert r.json()["num_elements"] > 0, r.text[:300]
    finally:
        srv.stop()
    down = subprocess.run([str(venv / "bin" / "python"), *hc[1:]], cwd=workdir, env=run_env,
                          capture_output=True, text=True, timeout=30)
    assert down.returncode == 1
