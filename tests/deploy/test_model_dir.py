"""A model directory is trusted as a unit: files of a real tiny export edited on disk (weights
bytes, manifest fields, paths, symlinks) are refused in one line naming the file or field, by
ModelDir.open and by every consumer (service, admap.evaluate, the FPS harness, the Triton check)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from admap.deploy.model_dir import (
    BINDING_KEY,
    INCOMPLETE_MARKER,
    TS_BINDING_FILE,
    ModelDir,
    ModelDirError,
    binding,
    sha256_file,
)
from admap.deploy.onnx_header import read_onnx_header
from admap.deploy.triton import check_triton_entry
from tests import REPO
from tests.serve.support import free_port


@pytest.fixture
def model(fusion_model, tmp_path) -> Path:
    """A private copy of the tiny fusion export (real files, no links)."""
    d = tmp_path / "tiny_fusion"
    shutil.copytree(fusion_model, d)
    return d


def _edit_manifest(d: Path, edit) -> None:
    m = json.loads((d / "manifest.json").read_text())
    edit(m)
    (d / "manifest.json").write_text(json.dumps(m, indent=1))


def _refused(d: Path, *words: str) -> str:
    with pytest.raises(ModelDirError) as info:
        ModelDir.open(d)
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert all(w in msg for w in words), msg
    return msg


def test_the_export_binds_its_fields_into_both_artifacts(fusion_model):
    md = ModelDir.open(fusion_model)
    want = binding(md.manifest)
    assert read_onnx_header(md.file("onnx")).metadata[BINDING_KEY] == want
    import torch

    extra = {TS_BINDING_FILE: ""}
    torch.jit.load(str(md.file("torchscript")), _extra_files=extra)
    assert extra[TS_BINDING_FILE].decode() == want
    bound = json.loads(want)
    assert bound["camera_names"] == md.manifest["camera_names"]
    assert bound["preprocessing"]["normalize"]["mean"]


def test_changed_weights_are_refused(model):
    data = model / "1" / "model.onnx.data"
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    data.write_bytes(bytes(raw))
    _refused(model, "1/model.onnx.data", "sha256")


@pytest.mark.parametrize("case", ["empty_files", "no_data_entry", "no_data_entry_nor_field"])
def test_unlisted_files_are_refused(model, case):
    def edit(m):
        if case == "empty_files":
            m["files"] = {}
        else:
            del m["files"]["1/model.onnx.data"]
            if case == "no_data_entry_nor_field":
                del m["onnx"]["external_data"]
    _edit_manifest(model, edit)
    _refused(model, "'files' is empty" if case == "empty_files" else "1/model.onnx.data")


def test_paths_out_of_the_directory_are_refused(model, tmp_path):
    outside = tmp_path / "elsewhere"
    shutil.copytree(model / "1", outside / "1")
    for ref, words in ((str(outside / "1" / "model.onnx"), ("relative path", "no absolute path")),
                       ("../elsewhere/1/model.onnx", ("relative path", "'../elsewhere/1/model.onnx'"))):
        def edit(m, ref=ref):
            m["onnx"]["file"] = ref
            m["files"][ref] = m["files"]["1/model.onnx"]
        _edit_manifest(model, edit)
        _refused(model, *words)
        _edit_manifest(model, lambda m, ref=ref: (m["onnx"].update(file="1/model.onnx"), m["files"].pop(ref)))
    ModelDir.open(model)  # restored: opens again


def test_a_symlink_out_of_the_directory_is_refused(model, tmp_path):
    data = model / "1" / "model.onnx.data"
    outside = tmp_path / "weights.data"
    shutil.copyfile(data, outside)  # the same bytes: the hash alone would pass
    data.unlink()
    data.symlink_to(outside)
    _refused(model, "1/model.onnx.data", "outside the model directory")


def test_specs_are_compared_with_the_graph(model):
    def edit(m):
        points = next(s for s in m["inputs"] if s["name"] == "points")
        points["shape"] = ["num_points", 4]
    _edit_manifest(model, edit)
    _refused(model, "points", "['num_points', 4]", "['num_points', 5]")
    _edit_manifest(model, lambda m: next(s for s in m["inputs"] if s["name"] == "points").update(
        shape=["num_points", 5], dtype="int64"))
    _refused(model, "points", "int64", "float32")


@pytest.mark.parametrize(("edit", "field"), [
    (lambda m: m["camera_names"].reverse(), "camera_names[0]"),
    (lambda m: m["preprocessing"]["normalize"]["mean"].__setitem__(0, 0.0), "preprocessing.normalize.mean[0]"),
    (lambda m: m["config"].__setitem__("img_std", [1.0, 1.0, 1.0]), "config.img_std"),
    (lambda m: m["class_names"].reverse(), "class_names[0]"),
    (lambda m: m.__setitem__("map_range", [-30, -15, -2, 30, 15, 2]), "map_range"),
    (lambda m: m.__setitem__("precision", "int8"), "precision"),
], ids=["camera_order", "image_mean", "config", "class_names", "pc_range", "precision"])
def test_edited_meaning_is_refused(model, edit, field):
    _edit_manifest(model, edit)
    _refused(model, "manifest.json", f"field '{field}", "1/model.onnx")


def test_a_torchscript_module_with_other_fields_is_refused(model):
    """model.ts rewritten with another binding and its hash updated: the graph agrees with
    the manifest, the TorchScript module does not."""
    ts = model / "model.ts"
    rewritten = model / "model.ts.new"
    with zipfile.ZipFile(ts) as src, zipfile.ZipFile(rewritten, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename.endswith(f"/extra/{TS_BINDING_FILE}"):
                bound = json.loads(data)
                bound["camera_names"] = bound["camera_names"][::-1]
                data = json.dumps(bound).encode()
            dst.writestr(info, data)
    rewritten.replace(ts)
    _edit_manifest(model, lambda m: m["files"]["model.ts"].update(sha256=sha256_file(ts)))
    _refused(model, "field 'camera_names[0]'", "model.ts")


def test_an_unfinished_export_is_not_a_model(model):
    (model / INCOMPLETE_MARKER).write_text("x")
    _refused(model, "unfinished export")
    assert ModelDir.open(model, building=True).manifest["format"] == "admap-model"


def _one_line_error(res: subprocess.CompletedProcess, *words: str) -> str:
    assert res.returncode != 0, res.stdout[-2000:]
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    lines = [ln for ln in res.stderr.splitlines() if "error" in ln.lower()]
    assert len(lines) == 1, res.stderr[-3000:]
    assert all(w in lines[0] for w in words), lines[0]
    return lines[0]


def test_every_consumer_refuses_changed_weights(model):
    data = model / "1" / "model.onnx.data"
    raw = bytearray(data.read_bytes())
    raw[-5] ^= 0x01
    data.write_bytes(bytes(raw))
    words = ("1/model.onnx.data", "sha256")
    run = dict(cwd=REPO, capture_output=True, text=True, timeout=180)
    serve = subprocess.run([sys.executable, "-m", "serve", "--model", str(model), "--port", str(free_port())], **run)
    _one_line_error(serve, *words)
    evaluate = subprocess.run([sys.executable, "-m", "admap.evaluate", "--model", str(model), "--synthetic",
                               "--count", "1", "--no-progress"], **run)
    assert evaluate.returncode == 2
    _one_line_error(evaluate, *words)
    fps = subprocess.run([sys.executable, str(REPO / "benchmarks" / "fps.py"), "--model", str(model), "--backends",
                          "ort", "--iters", "1", "--warmup", "0", "--no-rss-probe"], **run)
    _one_line_error(fps, *words)
    problems = check_triton_entry(model)
    assert len(problems) == 1, problems
    assert all(w in problems[0] for w in words), problems


def test_every_consumer_refuses_an_edited_camera_order(model):
    _edit_manifest(model, lambda m: m["camera_names"].reverse())
    words = ("camera_names[0]",)
    run = dict(cwd=REPO, capture_output=True, text=True, timeout=180)
    serve = [sys.executable, "-m", "serve", "--model", str(model), "--port", str(free_port())]
    _one_line_error(subprocess.run(serve, **run), *words)
    _one_line_error(subprocess.run([sys.executable, "-m", "admap.evaluate", "--model", str(model), "--synthetic",
                                    "--count", "1", "--no-progress"], **run), *words)
    problems = check_triton_entry(model)
    assert len(problems) == 1, problems
    assert "camera_names[0]" in problems[0], problems
