"""Static int8 quantization of the tiny fusion export: what is quantized per stage, what stays
exact, the drift in the manifest, the directory as a Triton entry and as the service serves it."""
from __future__ import annotations

from collections import Counter

import numpy as np
import onnx
import pytest

from admap.data.synthetic import generate_frame
from admap.deploy.export import ExportError, check_precision
from admap.deploy.frame_inputs import frame_inputs
from admap.deploy.quantize import (QUANTIZED_STAGES, calibration_frames, node_stages, quantize_model_dir,
                                   reduce_range_needed, worst_drift)
from admap.deploy.runtime import ModelDir, OrtBackend
from admap.deploy.sample_inputs import sample_inputs
from admap.deploy.triton import check_triton_entry

EXACT_STAGES = ("voxelization", "sparse encoder", "LSS geometry+pooling")


@pytest.fixture(scope="module")
def int8_model(fusion_model, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "tiny_fusion_int8"
    manifest = quantize_model_dir(fusion_model, out, calibration_frames_count=2, drift_frames=1, threads=2)
    return out, manifest


def test_manifest_records_precision_calibration_stages_and_drift(fusion_model, int8_model):
    out, m = int8_model
    md = ModelDir.open(out)  # every listed file's sha256 checks
    assert md.manifest == m and m["precision"] == "int8" and "torchscript" not in m
    q = m["quantization"]
    assert q["format"] == "QDQ" and q["calibration"]["source"] == "synthetic" and q["calibration"]["count"] == 2
    assert q["fp32_model"]["model_id"] == ModelDir.open(fusion_model).manifest["model_id"]
    stages = q["nodes_per_stage"]
    for stage in ("image backbone+FPN", "DepthNet", "MPN", "fuser", "decoder"):
        assert stages[stage]["quantized"] == stages[stage]["selected"] > 0, stage
    assert stages["sparse encoder"]["quantized"] == 0 and stages["sparse encoder"]["weighted_nodes"] > 0
    assert all(stages.get(stage, {}).get("quantized", 0) == 0 for stage in EXACT_STAGES)
    assert q["reduce_range"] == reduce_range_needed()
    row = m["parity"]["frames"][0]
    assert 0 <= row["labels_agreement"] <= 1 and 0 <= row["elements_matched_0.5m"] <= 1
    # int8 moves the logits, but not far
    assert 1e-6 < row["cls_logits.max_abs_err"] < 0.5 and 1e-6 < row["pts_norm.max_abs_err"] < 0.2
    assert worst_drift(m)["cls_logits.max_abs_err"] == row["cls_logits.max_abs_err"]
    check_triton_entry(out)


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
    assert readers["image backbone+FPN"] > 0 and readers["decoder"] > 0
    assert {"image backbone+FPN", "decoder"} <= set(QUANTIZED_STAGES)
    assert not set(readers) & set(EXACT_STAGES), readers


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
        assert np.isfinite(got["pts"]).all() and got["labels"].shape == ref["labels"].shape
        assert np.abs(got["cls_logits"] - ref["cls_logits"]).max() < 0.5
        assert np.abs(got["pts_norm"] - ref["pts_norm"]).max() < 0.2
        assert 0.0 <= got["pts_norm"].min() and got["pts_norm"].max() <= 1.0


def test_calibration_from_a_frame_directory(fusion_model, tmp_path):
    cfg = ModelDir.open(fusion_model).manifest["config"]
    from admap.config.presets import ADMapConfig

    cfg = ADMapConfig.from_dict(cfg)
    for seed in (7, 8):
        generate_frame(seed).save(tmp_path / f"frame_{seed}", image_format="png")
    frames, desc = calibration_frames(cfg, 5, tmp_path)
    assert desc["source"] == "directory" and desc["frames"] == ["frame_7", "frame_8"] and len(frames) == 2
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
    assert len(elements) == p.cfg.max_num and all(e["class"] in p.class_names for e in elements)
    summary = p.summary()
    assert summary["precision"] == "int8" and summary["model_id"] == m["model_id"]
    assert summary["quantization"]["format"] == "QDQ"
    with pytest.raises(ModelDirError, match="int8 directory holds only its ONNX graph"):
        Predictor(Settings(model_dir=str(out), backend="ts", threads=1).check())


def test_fps_harness_times_int8_beside_fp32(fusion_model, int8_model, tmp_path):
    """``benchmarks/fps.py --backends ort,ort-int8``: both timed in one run, a stage table each."""
    from admap.benchmarks.fps import main

    out = tmp_path / "fps.json"
    assert main(["--model", str(fusion_model), "--int8-model", str(int8_model[0]), "--backends", "ort,ort-int8",
                 "--iters", "1", "--warmup", "0", "--threads", "2", "--no-rss-probe", "--json", str(out)]) == 0
    import json

    r = json.loads(out.read_text())
    assert set(r["backends"]) == set(r["ort_stages"]) == {"ort", "ort-int8"}
    for b in ("ort", "ort-int8"):
        stages = {s["stage"]: s["ms"] for s in r["ort_stages"][b]}
        assert stages["image backbone+FPN"] > 0 and stages["voxelization"] > 0, b
    assert r["int8_model"]["quantization"]["image backbone+FPN"]["quantized"] > 0
