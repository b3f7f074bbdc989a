"""A graph every ONNX runtime runs: no integer in the exported tiny fusion graph needs more than
32 bits (checked on ONNX Runtime, every int64 tensor of the graph exposed, on awkward clouds),
and the OpenVINO backend gives ONNX Runtime's answers within the export's parity tolerance."""
from __future__ import annotations

import importlib.util

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from admap.config.presets import ADMapConfig
from admap.deploy.export import PARITY_TOL, parity_frames
from admap.deploy.runtime import BACKENDS, ModelDir, OrtBackend, geometry_planner, open_backend
from admap.deploy.sample_inputs import sample_inputs
from serve.settings import BACKENDS as SERVICE_BACKENDS
from serve.settings import Settings

HAVE_OPENVINO = importlib.util.find_spec("openvino") is not None


def _cfg(model_dir) -> ADMapConfig:
    return ADMapConfig.from_dict(ModelDir.open(model_dir).manifest["config"])


def _frames(model_dir, plan: bool = False) -> list[dict]:
    """A real synthetic frame (whole cloud) and the seeded awkward cloud (duplicate points,
    dense voxels, points out of range); ``plan``: with the LSS plan inputs the graph takes."""
    cfg = _cfg(model_dir)
    awkward = {k: v.numpy() for k, v in sample_inputs(cfg, num_points=30_000, seed=5).items()}
    frames = [*parity_frames(cfg, [0], seed=11), awkward]
    if plan:
        planner = geometry_planner(ModelDir.open(model_dir))
        frames = [planner.feeds(f) for f in frames]
    return frames


def int64_extremes(model: onnx.ModelProto, frames: list[dict]) -> dict[str, tuple[str, int]]:
    """tensor -> (op type of its producer, largest |value| over the frames) for every int64
    tensor of the graph, read through ``max(|x|)`` outputs added to a copy of the graph."""
    from onnx import TensorProto, helper

    inferred = onnx.shape_inference.infer_shapes(model)
    int64 = [v.name for v in inferred.graph.value_info if v.type.tensor_type.elem_type == TensorProto.INT64]
    producer = {o: n.op_type for n in model.graph.node for o in n.output}
    graph = onnx.ModelProto()
    graph.CopyFrom(model)
    g = graph.graph
    g.initializer.extend([helper.make_tensor("scan_flat", TensorProto.INT64, [1], [-1]),
                          helper.make_tensor("scan_zero", TensorProto.INT64, [1], [0])])
    for i, name in enumerate(int64):
        g.node.extend([helper.make_node("Abs", [name], [f"scan_abs{i}"]),
                       helper.make_node("Reshape", [f"scan_abs{i}", "scan_flat"], [f"scan_vec{i}"]),
                       helper.make_node("Concat", [f"scan_vec{i}", "scan_zero"], [f"scan_cat{i}"], axis=0),
                       helper.make_node("ReduceMax", [f"scan_cat{i}"], [f"scan_max{i}"], keepdims=0)])
        g.output.append(helper.make_tensor_value_info(f"scan_max{i}", TensorProto.INT64, []))
    session = ort.InferenceSession(graph.SerializeToString(), providers=["CPUExecutionProvider"])
    wanted = [f"scan_max{i}" for i in range(len(int64))]
    worst = dict.fromkeys(int64, 0)
    for frame in frames:
        for name, value in zip(int64, session.run(wanted, frame)):
            worst[name] = max(worst[name], int(value))
    return {k: (producer.get(k, "?"), v) for k, v in worst.items()}


def test_int64_values_stay_below_2_31(fusion_model):
    md = ModelDir.open(fusion_model)
    model = onnx.load(str(md.file("onnx")))
    ops = {n.op_type for n in model.graph.node}
    assert not ops & {"BitShift", "BitwiseOr", "BitwiseAnd"}, "packed int64 keys are back"
    worst = int64_extremes(model, _frames(fusion_model, plan=True))
    assert len(worst) > 50
    # constants such as INT64_MAX as a Slice end ("to the end") are clamped by every runtime
    slice_bounds = {i for n in model.graph.node if n.op_type == "Slice" for i in n.input[1:3]}
    over = {k: v for k, v in worst.items() if v[1] >= 2**31 and not (v[0] in ("?", "Constant") and k in slice_bounds)}
    assert not over, f"int64 values beyond 32 bits: {over}"
    assert max(v for _, v in worst.values()) > 10_000, "the scan saw the point and voxel indices"


def test_openvino_is_a_registered_backend():
    assert "openvino" in BACKENDS
    assert "openvino" in SERVICE_BACKENDS
    assert Settings(model_dir="x", backend="openvino").check().backend == "openvino"


@pytest.mark.skipif(not HAVE_OPENVINO, reason="openvino is not installed (pip install '.[openvino]')")
def test_openvino_matches_onnxruntime(fusion_model):
    ov_backend = open_backend(fusion_model, "openvino", threads=2)
    ref = OrtBackend(ModelDir.open(fusion_model), 2)
    assert ov_backend.input_names == ref.input_names
    for frame in _frames(fusion_model):
        want, got = ref.run(frame), ov_backend.run(frame)
        assert set(got) == set(want)
        np.testing.assert_array_equal(got["labels"], want["labels"])
        for name in ("cls_logits", "pts_norm", "scores", "pts"):
            err = float(np.abs(got[name].astype(np.float64) - want[name]).max())
            assert err <= (PARITY_TOL if name in ("cls_logits", "pts_norm") else 1e-3), f"{name}: {err}"
