"""Start-up refusals: a model directory that is incomplete or does not match its manifest, or
bad settings, stop the service before it binds, with one line and a non-zero exit.

Most cases call ``serve.__main__.main`` in process (it returns before uvicorn when refusing);
the exit status and the single output line of real processes are checked on a few."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.serve.support import REPO, free_port, server_env

START_TIMEOUT_S = 90


def _model_copy(src: Path, dst: Path) -> Path:
    """A copy of the model directory to break (a symlinked file would itself be refused: it
    resolves outside the directory)."""
    shutil.copytree(src, dst)
    return dst


def _tamper(d: Path):
    cfg = d / "config.pbtxt"
    text = cfg.read_text()
    cfg.unlink()
    cfg.write_text(text + "# edited\n")


def _drop_ts(d: Path):
    (d / "model.ts").unlink()


def _no_manifest(d: Path):
    (d / "manifest.json").unlink()


def _bad_json(d: Path):
    (d / "manifest.json").write_text("{ not json")


def _wrong_format(d: Path):
    m = json.loads((d / "manifest.json").read_text())
    m["format"] = "something-else"
    (d / "manifest.json").write_text(json.dumps(m))


def _unlisted_hash(d: Path):
    m = json.loads((d / "manifest.json").read_text())
    m["files"]["1/model.onnx"]["sha256"] = "0" * 64
    (d / "manifest.json").write_text(json.dumps(m))


def _rehashed_garbage(d: Path):
    """A corrupt graph whose manifest was re-hashed to match: the hash check passes, reading the
    graph's header (its inputs, outputs and bound fields) fails."""
    import hashlib

    onnx = d / "1" / "model.onnx"
    onnx.unlink()
    onnx.write_bytes(b"not an onnx graph" * 100)
    m = json.loads((d / "manifest.json").read_text())
    m["files"]["1/model.onnx"]["sha256"] = hashlib.sha256(onnx.read_bytes()).hexdigest()
    (d / "manifest.json").write_text(json.dumps(m))


BROKEN = {
    "unloadable_graph": (_rehashed_garbage, "1/model.onnx is not a readable ONNX model"),
    "tampered_file": (_tamper, "config.pbtxt does not match its sha256"),
    "missing_file": (_drop_ts, "model.ts listed in the manifest is missing"),
    "no_manifest": (_no_manifest, "no manifest.json"),
    "manifest_not_json": (_bad_json, "not valid JSON"),
    "wrong_format": (_wrong_format, "is not 'admap-model'"),
    "onnx_hash_mismatch": (_unlisted_hash, "1/model.onnx does not match its sha256"),
}


def _run(cmd, env) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=START_TIMEOUT_S)


def _one_line(run: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in (run.stdout + run.stderr).splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return lines[0]


def _main(argv, capsys, monkeypatch, env=None) -> tuple[int, str]:
    from serve.__main__ import main

    for k in [k for k in os.environ if k.startswith("ADMAP_")]:
        monkeypatch.delenv(k)
    for k, v in (env or {}).items():
        monkeypatch.setenv(k, v)
    capsys.readouterr()
    code = main(argv)
    out = capsys.readouterr()
    lines = [ln for ln in (out.out + out.err).splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return code, lines[0]


@pytest.mark.parametrize("case", list(BROKEN))
def test_broken_model_dir_is_refused(fusion_model, tmp_path, case, capsys, monkeypatch):
    edit, message = BROKEN[case]
    d = _model_copy(fusion_model, tmp_path / "model")
    edit(d)
    code, line = _main(["--model", str(d), "--port", str(free_port())], capsys, monkeypatch)
    assert code == 2
    assert line.startswith("admap serve: error: "), line
    assert message in line, line


def test_refusal_as_a_process(fusion_model, tmp_path):
    d = _model_copy(fusion_model, tmp_path / "model")
    _tamper(d)
    run = _run([sys.executable, "-m", "serve", "--model", str(d), "--port", str(free_port())], server_env())
    assert run.returncode == 2, (run.returncode, run.stdout, run.stderr)
    line = _one_line(run)
    assert line.startswith("admap serve: error: "), line
    assert "config.pbtxt does not match its sha256" in line, line


def test_factory_refuses_too(fusion_model, tmp_path):
    d = _model_copy(fusion_model, tmp_path / "model")
    _tamper(d)
    env = server_env(ADMAP_MODEL_DIR=d)
    run = _run([sys.executable, "-m", "uvicorn", "serve.app:create_app", "--factory", "--port", str(free_port())], env)
    assert run.returncode != 0
    assert any("admap serve: error:" in ln and "does not match its sha256" in ln for ln in run.stderr.splitlines())
    assert "Uvicorn running" not in run.stderr


@pytest.mark.parametrize(("env", "cli", "message"), [
    ({}, [], "no model directory"),
    ({"ADMAP_MAX_QUEUE": "0"}, ["--model", "x"], "ADMAP_MAX_QUEUE must be >= 1"),
    ({"ADMAP_MAX_POINTS": "lots"}, ["--model", "x"], "ADMAP_MAX_POINTS='lots' is not a number"),
    ({"ADMAP_API_TOKEN": ""}, ["--model", "x"], "ADMAP_API_TOKEN is set but empty"),
    ({}, ["--model", "x", "--score-threshold", "2"], "ADMAP_SCORE_THRESHOLD must be in [0, 1]"),
    ({"ADMAP_HEADER_TIMEOUT_S": "0"}, ["--model", "x"], "ADMAP_HEADER_TIMEOUT_S must be > 0"),
    ({}, ["--model", "x", "--body-timeout-s", "inf"], "ADMAP_BODY_TIMEOUT_S must be > 0"),
    ({"ADMAP_MAX_REQUESTS": "4"}, ["--model", "x"], "ADMAP_MAX_REQUESTS (4) must be >= ADMAP_MAX_QUEUE (8)"),
    ({}, ["--model", "x", "--max-connections", "0"], "ADMAP_MAX_CONNECTIONS must be >= 1"),
])
def test_bad_settings_are_refused(env, cli, message, capsys, monkeypatch):
    code, line = _main(cli, capsys, monkeypatch, env)
    assert code == 2, line
    assert message in line, line


def test_bad_settings_as_a_process():
    run = _run([sys.executable, "-m", "serve", "--model", "x"], server_env(ADMAP_MAX_QUEUE="0"))
    assert run.returncode == 2
    assert "ADMAP_MAX_QUEUE must be >= 1" in _one_line(run)


def test_nonexistent_model_dir(tmp_path, capsys, monkeypatch):
    code, line = _main(["--model", str(tmp_path / "nope")], capsys, monkeypatch)
    assert code == 2
    assert "model directory not found" in line
