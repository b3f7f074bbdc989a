"""Static int8 quantization of the tiny fusion export: what is quantized per stage, what stays
exact, the drift in the manifest, the directory as a Triton entry and as the service serves it."""
from __future__ import annotations

import subprocess
import sys
import weakref
from collections import Counter

import numpy as np
import onnx
import pytest

from admap.data.synthetic import generate_frame
from admap.deploy.export import ExportError, check_precision
from admap.deploy.frame_inputs import frame_inputs
from admap.deploy.quantize import (
    INT8_GATE,
    QUANTIZED_STAGES,
    SCORE_ORDERED,
    WEIGHTED_OPS,
    FrameReader,
    QuantizeError,
    calibrate_min_max,
    calibration_frames,
    check_drift,
    node_stages,
    quantizable_nodes,
    quantize_model_dir,
    reduce_range_needed,
    stage_outputs,
    worst_drift,
)
from admap.deploy.runtime import ModelDir, OrtBackend
from admap.deploy.sample_inputs import sample_inputs
from admap.deploy.triton import check_triton_entry
from admap.modeling.stages import ordered
from tests import REPO

EXACT_STAGES = ("voxelization", "sparse encoder", "LSS geometry+pooling")


@pytest.fixture(scope="module")
def int8_model(fusion_model, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "tiny_fusion_int8"
    manifest = quantize_model_dir(fusion_model, out, calibration_frames_count=2, drift_frames=1, threads=2)
    return out, manifest


def test_manifest_records_precision_calibration_stages_and_drift(fusion_model, int8_model):
    out, m = int8_model
    md = ModelDir.open(out)  # every listed file's sha256 checks
    assert md.manifest == m
    assert m["precision"] == "int8"
    assert "torchscript" not in m
    q = m["quantization"]
    assert q["format"] == "QDQ"
    assert q["calibration"]["source"] == "synthetic"
    assert q["calibration"]["count"] == 2
    assert q["fp32_model"]["model_id"] == ModelDir.open(fusion_model).manifest["model_id"]
    assert q["fp32_model"]["sha256"] == ModelDir.open(fusion_model).manifest["files"]["1/model.onnx"]["sha256"]
    stages = q["nodes_per_stage"]
    for stage in ("image backbone+FPN", "DepthNet", "MPN", "fuser", "decoder"):
        assert stages[stage]["quantized"] == stages[stage]["selected"] > 0, stage
    assert stages["sparse encoder"]["quantized"] == 0
    assert stages["sparse encoder"]["weighted_nodes"] > 0
    assert all(stages.get(stage, {}).get("quantized", 0) == 0 for stage in EXACT_STAGES)
    assert q["reduce_range"] == reduce_range_needed()
    # the drift is gated: every held-out frame within INT8_GATE, recorded with the gate
    assert m["parity"]["gated"] is True
    assert m["parity"]["gate"] == {k: {kind: bound} for k, (kind, bound) in INT8_GATE.items()}
    row = m["parity"]["frames"][0]
    assert 1e-6 < row["cls_logits.max_abs_err"] <= INT8_GATE["cls_logits.max_abs_err"][1]
    assert 1e-6 < row["pts_norm.max_abs_err"] <= INT8_GATE["pts_norm.max_abs_err"][1]
    assert row["elements_matched_0.5m"] >= INT8_GATE["elements_matched_0.5m"][1]
    assert check_drift(m["parity"]["frames"]) == []
    # a gate tighter than the measured drift fails on the same figures
    tight = {"pts_norm.max_abs_err": ("max", row["pts_norm.max_abs_err"] / 2),
             "elements_matched_0.5m": ("min", 1.01)}
    assert [f.split()[0] for f in check_drift(m["parity"]["frames"], tight)] == list(tight)
    assert worst_drift(m)["cls_logits.max_abs_err"] == row["cls_logits.max_abs_err"]
    # no path of the machine that built it
    strings = []

    def walk(v):
        if isinstance(v, dict):
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)
        elif isinstance(v, str):
            strings.append(v)
    walk(m)
    assert not [v for v in strings if v.startswith("/") or str(fusion_model) in v or str(out.parent) in v]
    assert check_triton_entry(out) == []


def test_exact_stages_are_untouched(fusion_model, int8_model):
    """Voxelization, sparse encoder and geometry keep their fp32 nodes, and none of them reads
    a dequantized tensor; the backbone does."""
    fp32 = onnx.load(str(ModelDir.open(fusion_model).file("onnx")))
    int8 = onnx.load(str(ModelDir.open(int8_model[0]).file("onnx")))
    qdq = {"QuantizeLinear", "DequantizeLinear"}

    def ops(model, stage):
        stages = node_stages(model)
        return Counter(n.op_type for n in model.graph.node if stages[n.name] == stage and n.op_type not in qdq)

    for stage in EXACT_STAGES:
        assert ops(int8, stage) == ops(fp32, stage), stage
    stages = node_stages(int8)
    dequantized = {n.output[0] for n in int8.graph.node if n.op_type == "DequantizeLinear"}
    readers = Counter(stages[n.name] for n in int8.graph.node
                      if n.op_type not in qdq and set(n.input) & dequantized)
    assert readers["image backbone+FPN"] > 0
    assert readers["decoder"] > 0
    assert {"image backbone+FPN", "decoder"} <= set(QUANTIZED_STAGES)
    assert not set(readers) & set(EXACT_STAGES), readers


def test_stage_drift_says_where_the_int8_error_is_made(fusion_model, int8_model):
    """The manifest's per-stage drift: every stage that hands values on, in pipeline order;
    the lidar stages (fp32, fed only by the points) carry no error, the first quantized stage
    does, and the head's outputs carry what the parity rows measured."""
    fp32 = onnx.load(str(ModelDir.open(fusion_model).file("onnx")), load_external_data=False)
    boundaries = stage_outputs(fp32)
    assert list(boundaries) == ordered(boundaries)
    assert {"image backbone+FPN", "voxelization", "sparse encoder", "fuser", "MPN", "decoder"} <= set(boundaries)
    outputs = {o.name for o in fp32.graph.output}
    assert outputs & {"cls_logits", "pts_norm"} <= {t for ts in boundaries.values() for t in ts}
    rows = int8_model[1]["quantization"]["stage_drift"]
    assert [r["stage"] for r in rows] == list(boundaries)
    by = {r["stage"]: r for r in rows}
    for stage in ("voxelization", "sparse encoder"):
        assert by[stage]["rel_rms_err"] < 1e-6, by[stage]
        assert not by[stage]["quantized"]
    assert by["image backbone+FPN"]["quantized"]
    assert 1e-4 < by["image backbone+FPN"]["rel_rms_err"] < 0.5, by["image backbone+FPN"]
    assert not set(SCORE_ORDERED) & {t for ts in boundaries.values() for t in ts}
    made_by = {t: stage for stage, ts in boundaries.items() for t in ts}
    worst = worst_drift(int8_model[1])
    for name in ("cls_logits", "pts_norm"):
        assert by[made_by[name]]["max_abs_err"] >= 0.99 * worst[f"{name}.max_abs_err"], name


def test_int8_runs_awkward_clouds_close_to_fp32(fusion_model, int8_model):
    """Duplicate voxels, points out of range, an empty cloud: the int8 graph's decoded
    points stay in the map range and close to fp32 on the per-query outputs."""
    fp32, int8 = OrtBackend(ModelDir.open(fusion_model), 2), OrtBackend(ModelDir.open(int8_model[0]), 2)
    cfg_dict = ModelDir.open(fusion_model).manifest["config"]
    from admap.config.presets import ADMapConfig

    cfg = ADMapConfig.from_dict(cfg_dict)
    awkward = {k: v.numpy() for k, v in sample_inputs(cfg, num_points=20_000, seed=3).items()}
    empty = dict(awkward, points=np.zeros((2, cfg.lidar_in_channels), np.float32) + 500.0)
    for inputs in (awkward, empty):
        ref, got = fp32.run(inputs), int8.run(inputs)
        assert np.isfinite(got["pts"]).all()
        assert got["labels"].shape == ref["labels"].shape
        assert np.abs(got["cls_logits"] - ref["cls_logits"]).max() < 0.5
        assert np.abs(got["pts_norm"] - ref["pts_norm"]).max() < 0.2
        assert 0.0 <= got["pts_norm"].min()
        assert got["pts_norm"].max() <= 1.0


def test_calibration_from_a_frame_directory(fusion_model, tmp_path):
    cfg = ModelDir.open(fusion_model).manifest["config"]
    from admap.config.presets import ADMapConfig

    cfg = ADMapConfig.from_dict(cfg)
    for seed in (7, 8):
        generate_frame(seed).save(tmp_path / f"frame_{seed}", image_format="png")
    frames, desc = calibration_frames(cfg, 5, tmp_path)
    assert desc["source"] == "directory"
    assert desc["frames"] == ["frame_7", "frame_8"]
    assert len(frames) == 2
    want = frame_inputs(generate_frame(8), cfg).arrays
    for k, v in want.items():
        assert frames[1][k].shape == v.shape, k
        np.testing.assert_allclose(frames[1][k], v, atol=1e-5, err_msg=k)


def test_bf16_is_refused_with_the_reason():
    with pytest.raises(ExportError, match="no AVX-512 BF16"):
        check_precision("bf16", flags={"avx", "avx2"})
    with pytest.raises(ExportError, match="openvino"):
        check_precision("bf16", flags={"avx512f", "avx512_bf16"})
    check_precision("int8")


def test_service_serves_the_int8_directory(int8_model, frames):
    from admap.deploy.runtime import ModelDirError
    from serve.predictor import Predictor
    from serve.settings import Settings

    out, m = int8_model
    p = Predictor(Settings(model_dir=str(out), threads=1).check())
    assert p.warm_up() > 0
    files = {k: v for k, v in frames[0].items() if k != "gt.json"}
    outputs, _ = p.infer(p.prepare(files).inputs)
    elements = p.elements(outputs, 0.0)
    assert len(elements) == p.cfg.max_num
    assert all(e["class"] in p.class_names for e in elements)
    summary = p.summary()
    assert summary["precision"] == "int8"
    assert summary["model_id"] == m["model_id"]
    assert summary["quantization"]["format"] == "QDQ"
    with pytest.raises(ModelDirError, match="int8 directory holds only its ONNX graph"):
        Predictor(Settings(model_dir=str(out), backend="ts", threads=1).check())
    ov = Predictor(Settings(model_dir=str(out), backend="openvino-int8", threads=1).check())   # --backend openvino-int8
    assert ov.warm_up() > 0
    ov_out, _ = ov.infer(ov.prepare(files).inputs)
    # OpenVINO and ORT run the same QDQ graph: int8 kernels of two runtimes, within the fp32 gate of each other
    assert np.abs(ov_out["cls_logits"] - outputs["cls_logits"]).max() <= INT8_GATE["cls_logits.max_abs_err"][1]


def test_fps_harness_times_int8_beside_fp32(fusion_model, int8_model, tmp_path):
    """``benchmarks/fps.py --backends ort,ort-int8,openvino-int8``: all timed in one run, a stage
    table for each runtime backend."""
    from admap.benchmarks.fps import main

    out = tmp_path / "fps.json"
    assert main(["--model", str(fusion_model), "--int8-model", str(int8_model[0]),
                 "--backends", "ort,ort-int8,openvino-int8", "--iters", "1", "--warmup", "0", "--threads", "2",
                 "--no-rss-probe", "--json", str(out)]) == 0
    import json

    r = json.loads(out.read_text())
    assert set(r["backends"]) == {"ort", "ort-int8", "openvino-int8"}
    assert set(r["runtime_stages"]) == {"ort", "ort-int8", "openvino-int8"}
    for b, table in r["runtime_stages"].items():
        stages = {s["stage"]: s["ms"] for s in table["stages"]}
        assert stages["image backbone+FPN"] > 0, b
        assert stages["voxelization"] > 0, b
        assert 0.0 <= table["attributed_share"] <= 1.0, b
    assert r["int8_model"]["quantization"]["image backbone+FPN"]["quantized"] > 0


def test_a_failed_drift_gate_leaves_the_old_int8_directory(fusion_model, int8_model):
    out = int8_model[0]
    before = {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    with pytest.raises(QuantizeError, match=r"drift gate failed.*pts_norm\.max_abs_err"):
        quantize_model_dir(fusion_model, out, calibration_frames_count=1, drift_frames=1, threads=2,
                           gate={"pts_norm.max_abs_err": ("max", 1e-9)}, log=lambda msg: None)
    assert {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()} == before
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name]
    ModelDir.open(out)


def test_openvino_runs_the_int8_directory(fusion_model, int8_model):
    """``openvino-int8``: OpenVINO over the QDQ directory, within the int8 gate of fp32 like ORT int8."""
    pytest.importorskip("openvino")
    from admap.config.presets import ADMapConfig
    from admap.deploy.parity_frames import parity_frames
    from admap.deploy.quantize import drift
    from admap.deploy.runtime import BACKENDS, ModelDirError, int8_variant, open_backend

    assert "openvino-int8" in BACKENDS
    fp32_dir = ModelDir.open(fusion_model)
    with pytest.raises(ModelDirError, match="no int8 directory"):
        int8_variant(fp32_dir)
    cfg = ADMapConfig.from_dict(fp32_dir.manifest["config"])
    frame = parity_frames(cfg, [0], seed=9100)[0]
    ov = open_backend(int8_model[0], "openvino-int8", threads=2)
    row = drift(OrtBackend(fp32_dir, 2).run(frame), ov.run(frame), cfg)
    assert check_drift([row]) == [], row


def qdq_contents(path) -> tuple[list[bytes], dict[str, np.ndarray]]:
    """The nodes (serialized) and initializers (scales, zero points, quantized weights) of a
    graph, without its metadata."""
    graph = onnx.load(str(path)).graph
    return ([n.SerializeToString() for n in graph.node],
            {i.name: onnx.numpy_helper.to_array(i) for i in graph.initializer})


def tiny_cfg(fusion_model):
    from admap.config.presets import ADMapConfig

    return ADMapConfig.from_dict(ModelDir.open(fusion_model).manifest["config"])


def graph_frames(md: ModelDir, frames: list[dict]) -> tuple[list[dict], list[str]]:
    """The frames as the fp32 graph takes them (with the LSS plan), and the graph's input names."""
    from admap.deploy.runtime import geometry_planner

    planner = geometry_planner(md)
    return [planner.feeds(f) for f in frames], md.graph_input_names


def test_frame_by_frame_ranges_equal_one_shot_calibration(fusion_model, tmp_path):
    """:func:`calibrate_min_max` gives exactly the ranges of ONNX Runtime's calibrator fed all
    frames at once, and lets each frame go before it asks for the next."""
    from onnxruntime.quantization import CalibrationMethod, create_calibrator

    md = ModelDir.open(fusion_model)
    frames, names = graph_frames(md, calibration_frames(tiny_cfg(fusion_model), 2)[0])
    one_shot = create_calibrator(md.file("onnx"), list(WEIGHTED_OPS), str(tmp_path / "one_shot.onnx"),
                                 calibrate_method=CalibrationMethod.MinMax)
    one_shot.collect_data(FrameReader(frames, names))
    want = one_shot.compute_data()
    one_shot.calibrate_tensors_range = None
    one_shot.collect_data(FrameReader(frames[:1], names))
    first = one_shot.compute_data()
    del one_shot
    # the second frame widens some ranges: the merge is exercised
    assert any(not np.array_equal(first[n].range_value[i], want[n].range_value[i]) for n in want for i in (0, 1))
    alive: list[weakref.ref] = []

    def fed():
        for frame in frames:
            assert all(r() is None for r in alive), "the previous frame is still held"
            given = {k: v.copy() for k, v in frame.items()}
            alive[:] = [weakref.ref(v) for v in given.values()]
            yield given
            del given

    got = calibrate_min_max(md.file("onnx"), fed(), names, tmp_path)
    assert sorted(got.keys()) == sorted(want.keys())
    for name, data in want.items():
        for mine, theirs in zip(got[name].range_value, data.range_value, strict=True):
            assert mine.dtype == theirs.dtype, name
            np.testing.assert_array_equal(mine, theirs, err_msg=name)
    with pytest.raises(QuantizeError, match="no calibration frames"):
        calibrate_min_max(md.file("onnx"), iter([]), names, tmp_path)


def test_int8_scales_equal_one_shot_quantize_static(fusion_model, int8_model, tmp_path):
    """The int8 graph is the one ``quantize_static`` gives when it calibrates on the same frames
    itself: the same nodes, scales, zero points and quantized weights."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    md = ModelDir.open(fusion_model)
    calib = int8_model[1]["quantization"]
    frames, desc = calibration_frames(tiny_cfg(fusion_model), calib["calibration"]["count"])
    assert desc == calib["calibration"]
    frames, names = graph_frames(md, frames)
    nodes = [n for names in quantizable_nodes(onnx.load(str(md.file("onnx")))).values() for n in names]
    quantize_static(str(md.file("onnx")), str(tmp_path / "one_shot.onnx"), FrameReader(frames, names),
                    quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    per_channel=True, reduce_range=calib["reduce_range"], nodes_to_quantize=nodes,
                    op_types_to_quantize=list(WEIGHTED_OPS), calibrate_method=CalibrationMethod.MinMax,
                    extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
                    calibration_providers=["CPUExecutionProvider"])
    (want_nodes, want), (got_nodes, got) = (qdq_contents(tmp_path / "one_shot.onnx"),
                                            qdq_contents(ModelDir.open(int8_model[0]).file("onnx")))
    assert got_nodes == want_nodes
    assert sum(n.op_type == "QuantizeLinear" for n in onnx.load(str(tmp_path / "one_shot.onnx")).graph.node) > 50
    assert sorted(got) == sorted(want)
    for name, value in want.items():
        assert got[name].dtype == value.dtype, name
        np.testing.assert_array_equal(got[name], value, err_msg=name)


RUN_PEAK = """
import sys
import numpy as np
import onnxruntime as ort
from admap.deploy.memory import PeakRSS
from admap.deploy.quantize import calibration_session
if sys.argv[2] == "calibration":
    session = calibration_session(sys.argv[1])
else:
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    session = ort.InferenceSession(sys.argv[1], so, providers=["CPUExecutionProvider"])
with np.load(sys.argv[3]) as z:
    feeds = dict(z)
with PeakRSS() as peak:
    session.run(None, feeds)
print(peak.mib)
"""


def test_calibration_session_stays_near_plain_inference(fusion_model, tmp_path):
    """Run in default order, the augmented graph keeps its activations alive for their
    reductions; :func:`calibration_session` runs it in far less memory (fresh processes)."""
    from onnxruntime.quantization import MinMaxCalibrater

    md = ModelDir.open(fusion_model)
    frames, names = graph_frames(md, calibration_frames(tiny_cfg(fusion_model), 1)[0])
    np.savez(tmp_path / "frame.npz", **{k: frames[0][k] for k in names})
    augmenter = MinMaxCalibrater(md.file("onnx"), list(WEIGHTED_OPS), str(tmp_path / "augmented.onnx"))
    augmenter.augment_graph()
    del augmenter

    def peak_mib(order: str) -> float:
        out = subprocess.run([sys.executable, "-c", RUN_PEAK, str(tmp_path / "augmented.onnx"), order,
                              str(tmp_path / "frame.npz")], cwd=REPO, capture_output=True, text=True, check=True)
        value = out.stdout.strip().splitlines()[-1]
        if value == "None":
            pytest.skip("no /proc/self/clear_refs here")
        return float(value)

    calibration, default = peak_mib("calibration"), peak_mib("default")
    assert calibration < 0.6 * default, (calibration, default)
