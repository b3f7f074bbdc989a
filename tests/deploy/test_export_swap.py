"""An export never destroys a good model: export/to_onnx.py SIGKILLed once its graph is written,
or failing after it (int8), leaves the old directory byte for byte as it was; its build
directory is refused as a model and cleaned by the next export; bad --out and checkpoints
give one line."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from admap.deploy.model_dir import ModelDir, ModelDirError
from admap.deploy.staging import clean_stale, commit, discard, stage
from tests import REPO

TO_ONNX = str(REPO / "export" / "to_onnx.py")


def _snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _builds(target: Path) -> list[Path]:
    return sorted(target.parent.glob(f".{target.name}.export-*"))


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _export(*args, timeout=1200) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, TO_ONNX, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


def _one_line(res: subprocess.CompletedProcess, *words: str) -> None:
    assert res.returncode == 1, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, res.stderr[-2000:]
    assert all(w in errors[0] for w in words), res.stderr[-2000:]


def test_killed_then_failed_export_leave_the_old_model(fusion_model, tmp_path):
    target = tmp_path / "served" / "tiny_fusion"
    shutil.copytree(fusion_model, target)
    before = _snapshot(target)
    proc = subprocess.Popen([sys.executable, TO_ONNX, "--init", "random", "--seed", "3", "--config", "tiny_fusion",
                             "--out", str(target)], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 900
        while not any((b / "1" / "model.onnx").is_file() for b in _builds(target)):
            assert proc.poll() is None, "the export ended before writing its graph"
            assert time.monotonic() < deadline, "no graph written within 900 s"
            time.sleep(0.05)
        children = _children(proc.pid)
        assert children, "the PyTorch references run in a child process while the graph is exported"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(30)
    assert proc.returncode == -signal.SIGKILL
    deadline = time.monotonic() + 30
    while any(_alive(c) for c in children):  # the reference process dies with the export
        assert time.monotonic() < deadline, f"reference processes {children} outlived the killed export"
        time.sleep(0.05)
    assert _snapshot(target) == before  # every file, byte for byte
    ModelDir.open(target)
    (stale,) = _builds(target)
    with pytest.raises(ModelDirError, match="unfinished export"):
        ModelDir.open(stale)
    assert set(os.listdir(target.parent)) == {target.name, stale.name}

    # a later export that fails after its graph (int8 calibration frames missing) cleans the
    # killed one's directory, removes its own and leaves the old model again
    res = _export("--init", "random", "--seed", "3", "--config", "tiny_fusion", "--out", str(target),
                  "--parity-points", "3000", "--precision", "int8", "--calibration", str(tmp_path / "no_frames_here"))
    _one_line(res, "int8", "calibration directory not found")
    assert "ONNX export" in res.stdout  # it did get past the graph
    assert _snapshot(target) == before
    assert os.listdir(target.parent) == [target.name]
    ModelDir.open(target)


def test_commit_swaps_the_whole_directory(tmp_path):
    target = tmp_path / "m"
    (target / "1").mkdir(parents=True)
    (target / "manifest.json").write_text("old")
    (target / "1" / "only_in_old").write_text("old")
    new = stage(target)
    with pytest.raises(ModelDirError, match="unfinished export"):
        ModelDir.open(new)
    (new / "manifest.json").write_text("new")
    commit(new, target)
    assert _snapshot(target) == {"manifest.json": b"new"}
    assert os.listdir(tmp_path) == ["m"]
    discarded = stage(target)
    discard(discarded)
    assert os.listdir(tmp_path) == ["m"]


def test_stale_build_of_a_live_export_is_kept(tmp_path):
    target = tmp_path / "m"
    live = tmp_path / f".m.export-{os.getpid()}-abcd"
    dead_pid = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout.strip()
    dead = tmp_path / f".m.export-{dead_pid}-abcd"
    other = tmp_path / f".other.export-{dead_pid}-abcd"
    for d in (live, dead, other):
        d.mkdir()
    assert clean_stale(target) == [dead]
    assert live.is_dir()
    assert other.is_dir()
    assert not dead.exists()


def test_bad_out_and_checkpoints_give_one_line(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a directory")
    stranger = tmp_path / "home"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    cases = [((str(a_file),), ("--out", "exists and is not a directory")),
             ((str(a_file / "sub"),), ("--out", "cannot")),
             (("/proc/admap_cannot_write_here",), ("--out", "cannot")),
             ((str(stranger),), ("--out", "not an admap model directory"))]
    for out, words in cases:
        _one_line(_export("--init", "random", "--config", "tiny_camera", "--out", *out), *words)
    assert a_file.read_text() == "not a directory"
    assert (stranger / "notes.txt").read_text() == "mine"
    assert os.listdir(stranger) == ["notes.txt"]

    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    _one_line(_export(str(empty), "--config", "tiny_camera", "--out", str(tmp_path / "o")), "empty", "0 bytes")

    marker = tmp_path / "code_ran"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "evil.pth"
    torch.save({"state_dict": {}, "meta": Payload()}, evil)
    res = _export(str(evil), "--config", "tiny_camera", "--out", str(tmp_path / "o"))
    _one_line(res, "system", "refuses")
    assert "weights_only=False" not in res.stderr
    assert "weights_only` set to `False" not in res.stderr
    assert "arbitrary code" not in res.stderr
    assert not marker.exists()
    assert sorted(os.listdir(tmp_path)) == sorted(["a_file", "home", "empty.pth", "evil.pth"])
