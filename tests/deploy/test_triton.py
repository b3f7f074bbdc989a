"""admap.deploy.triton: the config.pbtxt and the checks of a Triton model-repository entry."""
import shutil

import pytest

from admap.config.presets import PRESETS
from admap.deploy.triton import check_triton_entry, model_config_pb2, parse_config, triton_config
from admap.structures.cell_plan import plan_specs
from admap.structures.specs import input_specs, output_specs

CONFIGS = ["tiny_fusion", "tiny_camera"]
TYPES = {"float32": "TYPE_FP32", "int64": "TYPE_INT64", "int32": "TYPE_INT32"}


def _entry(tmp_path, config: str, dirname: str | None = None, name: str | None = "=dir"):
    """A model-repository entry: ``<dirname>/config.pbtxt`` and a placeholder ``1/model.onnx``."""
    d = tmp_path / (dirname or f"admap_{config}")
    (d / "1").mkdir(parents=True)
    (d / "1" / "model.onnx").write_bytes(b"placeholder")
    (d / "config.pbtxt").write_text(triton_config(PRESETS[config], d.name if name == "=dir" else name))
    return d


@pytest.mark.parametrize("config", CONFIGS)
def test_entry_passes_and_matches_specs(tmp_path, config):
    cfg = PRESETS[config]
    d = _entry(tmp_path, config)
    assert check_triton_entry(d, admap_model=False) == []
    pb2 = model_config_pb2()
    parsed = parse_config((d / "config.pbtxt").read_text())
    assert parsed.name == d.name
    assert parsed.backend == "onnxruntime"
    assert parsed.platform == ""
    assert parsed.max_batch_size == 0
    assert parsed.default_model_filename == "model.onnx"
    assert [g.kind for g in parsed.instance_group] == [pb2.ModelInstanceGroup.KIND_CPU]
    # the graph's inputs: the sensors, then the LSS cell plan
    for got, specs in ((parsed.input, input_specs(cfg) + plan_specs(cfg)), (parsed.output, output_specs(cfg))):
        assert [t.name for t in got] == [s.name for s in specs]
        assert [pb2.DataType.Name(t.data_type) for t in got] == [TYPES[s.dtype] for s in specs]
        assert [list(t.dims) for t in got] == [[d if isinstance(d, int) else -1 for d in s.shape] for s in specs]
    names = [t.name for t in parsed.input]
    if cfg.fusion:
        assert list(parsed.input[names.index("points")].dims) == [-1, cfg.lidar_in_channels]
    else:
        assert "points" not in names


@pytest.mark.parametrize("config", CONFIGS)
def test_no_name_leaves_it_to_the_directory(tmp_path, config):
    text = triton_config(PRESETS[config], None)
    assert not any(line.startswith("name:") for line in text.splitlines())  # tensor names are indented
    assert parse_config(text).name == ""
    d = _entry(tmp_path, config, dirname="any_directory_name", name=None)
    assert check_triton_entry(d, admap_model=False) == []


def test_name_differing_from_directory(tmp_path):
    d = _entry(tmp_path, "tiny_fusion", dirname="served_as", name="admap_tiny_fusion")
    problems = check_triton_entry(d, admap_model=False)
    assert len(problems) == 1
    assert "admap_tiny_fusion" in problems[0]
    assert "served_as" in problems[0]
    assert "name" in problems[0]


def test_missing_model_file(tmp_path):
    d = _entry(tmp_path, "tiny_fusion")
    (d / "1" / "model.onnx").unlink()
    problems = check_triton_entry(d, admap_model=False)
    assert len(problems) == 1
    assert "1/model.onnx" in problems[0]
    assert "missing" in problems[0]


def test_non_numeric_version_dir_only(tmp_path):
    d = _entry(tmp_path, "tiny_fusion")
    shutil.move(str(d / "1"), str(d / "v1"))
    problems = check_triton_entry(d, admap_model=False)
    assert len(problems) == 1
    assert "version" in problems[0]
    assert "v1" in problems[0]


def test_leading_zero_version_dir_is_ignored(tmp_path):
    d = _entry(tmp_path, "tiny_camera")
    shutil.move(str(d / "1"), str(d / "01"))
    problems = check_triton_entry(d, admap_model=False)
    assert len(problems) == 1
    assert "version" in problems[0]
    assert "01" in problems[0]


def test_garbled_pbtxt(tmp_path):
    d = _entry(tmp_path, "tiny_fusion")
    text = (d / "config.pbtxt").read_text()
    garbled = text.replace("max_batch_size: 0", "max_batch_size 0 }{").replace("input [", "inptu [")
    (d / "config.pbtxt").write_text(garbled)
    problems = check_triton_entry(d, admap_model=False)
    assert len(problems) == 1
    assert "config.pbtxt" in problems[0]
    assert "parse" in problems[0]


def test_missing_config(tmp_path):
    d = _entry(tmp_path, "tiny_fusion")
    (d / "config.pbtxt").unlink()
    problems = check_triton_entry(d, admap_model=False)
    assert len(problems) == 1
    assert "config.pbtxt" in problems[0]
    assert "missing" in problems[0]


@pytest.mark.parametrize(("edit", "words"), [
    (lambda t: t.replace('backend: "onnxruntime"', 'backend: "onnx"'), ("backend", "onnx")),
    (lambda t: t.replace('backend: "onnxruntime"\n', ""), ("backend/platform", "neither")),
    (lambda t: t.replace('backend: "onnxruntime"', 'backend: "onnxruntime"\nplatform: "pytorch_libtorch"'),
     ("platform", "pytorch_libtorch")),
    (lambda t: t.replace("max_batch_size: 0", "max_batch_size: 4"), ("max_batch_size", "4")),
    (lambda t: t.replace("data_type: TYPE_INT64", "data_type: TYPE_INVALID"), ("labels", "data_type")),
    (lambda t: t.replace("dims: [ 1, 4, 4 ]", "dims: [ ]"), ("lidar2ego", "dims")),
    (lambda t: t.replace('name: "camera2ego"', 'name: "img"'), ("img", "more than one")),
    (lambda t: t.replace('default_model_filename: "model.onnx"', 'default_model_filename: "graph.onnx"'),
     ("1/graph.onnx", "missing")),
], ids=["unknown_backend", "no_backend", "platform_of_other_backend", "batching", "invalid_dtype", "no_dims",
        "duplicate_name", "other_filename"])
def test_config_rules(tmp_path, edit, words):
    d = _entry(tmp_path, "tiny_fusion")
    text = (d / "config.pbtxt").read_text()
    edited = edit(text)
    assert edited != text
    (d / "config.pbtxt").write_text(edited)
    problems = check_triton_entry(d, admap_model=False)
    assert len(problems) == 1, problems
    assert all(w in problems[0] for w in words), problems[0]
