"""Static int8 quantization of an exported model directory with ONNX Runtime's tooling.

:func:`quantize_model_dir` turns the fp32 graph of an exported directory into a QDQ graph
(``onnxruntime.quantization.quantize_static``: uint8 activations, int8 per-channel weights,
MinMax calibration) written as its own model directory beside the fp32 one (``1/model.onnx``,
``config.pbtxt``, ``manifest.json``; no TorchScript). Only the weighted Conv / MatMul / Gemm
nodes of the stages that carry the FLOPs are quantized (:data:`QUANTIZED_STAGES`); the
voxelizer, the sparse encoder and its rule books, the LSS geometry and pooling, attention
products and the coder stay fp32, so everything integer-valued or geometric is exact.
Calibration frames go through the real preprocessing (``frame_inputs``): synthetic scenes by
default, or the user's frames on disk. The manifest records the precision, the calibration
set, the nodes quantized per stage and the drift against the fp32 graph on held-out frames.
"""
from __future__ import annotations

import ast
import json
import os
import re
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from admap.config.presets import ADMapConfig
from admap.deploy.runtime import MANIFEST, ONNX_FILE, ModelDir, OrtBackend, cpu_flags, sha256_file
from admap.deploy.triton import CONFIG_FILE as TRITON_CONFIG
from admap.deploy.triton import triton_config

WEIGHTED_OPS = ("Conv", "MatMul", "Gemm")
CALIBRATION_SEED = 5000
DRIFT_SEED = 9000

# (stage, module-path prefixes as the exporter records them in each node's name scopes)
STAGES = [("image backbone+FPN", ("model.img_backbone", "model.img_neck")),
          ("DepthNet", ("model.pts_bbox_head.transformer.encoder.depth_net",)),
          ("LSS convs", ("model.pts_bbox_head.transformer.encoder.downsample",)),
          ("LSS geometry+pooling", ("model.pts_bbox_head.transformer.encoder",)),
          ("voxelization", ("model.lidar_modal_extractor.voxelize",)),
          ("sparse encoder", ("model.lidar_modal_extractor",)),
          ("fuser", ("model.pts_bbox_head.transformer.fuser",)),
          ("MPN", ("model.pts_bbox_head.neck",)),
          ("decoder", ("model.pts_bbox_head.transformer.decoder", "model.pts_bbox_head.cls_branches",
                       "model.pts_bbox_head.reg_branches", "model.pts_bbox_head.transformer.reference_points"))]
QUANTIZED_STAGES = ("image backbone+FPN", "DepthNet", "LSS convs", "fuser", "MPN", "decoder")
REST = "head+decode (rest)"
# the voxelizer runs as a function of the lidar branch (no module scope of its own): its nodes
# are told by the call in their stack trace
VOXELIZER_CALLS = ("modeling/lidar/voxelize.py", "self.voxel_features(")


class QuantizeError(RuntimeError):
    """The model could not be quantized, or the calibration frames are unusable."""


def node_stage(scopes: str | None) -> str:
    """The stage of a node from its exporter name scopes (``pkg.torch.onnx.name_scopes``)."""
    if scopes:
        try:
            deepest = [s for s in ast.literal_eval(scopes) if isinstance(s, str) and s.startswith("model.")]
        except (ValueError, SyntaxError):
            deepest = []
        path = deepest[-1] if deepest else ""
        for stage, prefixes in STAGES:
            if any(path == p or path.startswith(p + ".") for p in prefixes):
                return stage
    return REST


def node_stages(model) -> dict[str, str]:
    """Node name -> stage for every node of an ONNX model (``onnx.ModelProto``). Nodes without
    name scopes (the Q / DQ pairs the quantizer inserts) take the stage of the node that makes
    their input, else of the first node that reads their output."""
    out, producer, consumer = {}, {}, {}
    for node in model.graph.node:
        meta = {p.key: p.value for p in node.metadata_props}
        scopes = meta.get("pkg.torch.onnx.name_scopes")
        trace = meta.get("pkg.torch.onnx.stack_trace", "")
        out[node.name] = None if not scopes else \
            "voxelization" if any(c in trace for c in VOXELIZER_CALLS) else node_stage(scopes)
        for t in node.output:
            producer[t] = node.name
        for t in node.input:
            consumer.setdefault(t, node.name)
    for _ in range(4):  # Q -> DQ chains: a few passes settle them
        for node in model.graph.node:
            if out[node.name] is None:
                near = [producer.get(node.input[0]) if node.input else None,
                        consumer.get(node.output[0]) if node.output else None]
                out[node.name] = next((out[n] for n in near if n is not None and out.get(n)), None)
    return {k: v or REST for k, v in out.items()}


def profile_stages(model) -> dict[str, str]:
    """:func:`node_stages` plus tensor name -> stage of the node that makes it: ONNX Runtime
    names some nodes it rewrites after their output (``<tensor>_nchwc``)."""
    stages = node_stages(model)
    return {**{t: stages[n.name] for n in model.graph.node for t in n.output}, **stages}


def profile_stage(name: str, stages: dict[str, str]) -> str:
    """The stage of a node in an ONNX Runtime profile (``stages`` from :func:`profile_stages`):
    its graph name, or the name of the node or tensor it was made from (ORT appends
    ``/FusionName``, ``_token_N`` or ``_nchwc``)."""
    base = name.split("/")[0]
    for candidate in (name, base, re.sub(r"_token_\d+$", "", base), re.sub(r"_nchwc$", "", base)):
        if candidate in stages:
            return stages[candidate]
    return REST


def quantizable_nodes(model) -> dict[str, list[str]]:
    """Stage -> names of the weighted Conv / MatMul / Gemm nodes (weight an initializer) of the
    stages in :data:`QUANTIZED_STAGES`."""
    inits = {i.name for i in model.graph.initializer}
    stages = node_stages(model)
    picked: dict[str, list[str]] = {s: [] for s in QUANTIZED_STAGES}
    for node in model.graph.node:
        stage = stages[node.name]
        if node.op_type in WEIGHTED_OPS and stage in picked and len(node.input) > 1 and node.input[1] in inits:
            picked[stage].append(node.name)
    return picked


def weighted_node_counts(model) -> dict[str, int]:
    """Stage -> number of weighted Conv / MatMul / Gemm nodes (any stage)."""
    inits = {i.name for i in model.graph.initializer}
    stages = node_stages(model)
    return dict(Counter(stages[n.name] for n in model.graph.node
                        if n.op_type in WEIGHTED_OPS and len(n.input) > 1 and n.input[1] in inits))


def calibration_frames(cfg: ADMapConfig, count: int, source: str | Path | None = None,
                       seed: int = CALIBRATION_SEED) -> tuple[list[dict[str, np.ndarray]], dict]:
    """Deploy inputs of the calibration frames and a description of the set: ``count``
    synthetic scenes (seeds ``seed``..), or the frames saved under ``source`` (one frame
    directory, or a directory of frame directories; the first ``count`` in name order)."""
    from admap.deploy.frame_inputs import frame_inputs

    if source is None:
        from admap.data.synthetic import generate_frame

        frames = [frame_inputs(generate_frame(seed + i), cfg).arrays for i in range(count)]
        return frames, {"source": "synthetic", "generator": "admap.data.synthetic.generate_frame",
                        "seeds": [seed + i for i in range(count)], "count": count}
    from admap.data.frame import FrameError, SensorFrame

    root = Path(source)
    if not root.is_dir():
        raise QuantizeError(f"calibration directory not found: {root}")
    dirs = [root] if any(p.is_file() for p in root.iterdir()) else sorted(p for p in root.iterdir() if p.is_dir())
    frames, names = [], []
    for d in dirs[:count]:
        try:
            frames.append(frame_inputs(SensorFrame.load(d, cfg.camera_names), cfg).arrays)
        except (FrameError, OSError, ValueError) as exc:
            raise QuantizeError(f"calibration frame {d}: {exc}") from None
        names.append(d.name)
    if not frames:
        raise QuantizeError(f"no frame directories under {root}")
    return frames, {"source": "directory", "path": str(root.resolve()), "frames": names, "count": len(frames)}


class FrameReader:
    """``CalibrationDataReader`` over prepared deploy inputs (the input names of the graph)."""

    def __init__(self, frames: list[dict[str, np.ndarray]], input_names: list[str]):
        self._frames: Iterator = iter(frames)
        self.input_names = input_names

    def get_next(self) -> dict[str, np.ndarray] | None:
        frame = next(self._frames, None)
        return None if frame is None else {k: np.ascontiguousarray(frame[k]) for k in self.input_names}

    def rewind(self) -> None:
        raise NotImplementedError("calibration frames are read once")


def reduce_range_needed(flags: set[str] | None = None) -> bool:
    """7-bit weights where the CPU lacks VNNI: its u8 x s8 dot product (``vpmaddubsw``)
    saturates int16 with full-range weights."""
    flags = cpu_flags() if flags is None else flags
    return not ({"avx512_vnni", "avx_vnni", "amx_int8"} & flags)


def element_agreement(cfg: ADMapConfig, reference: dict, got: dict, max_chamfer_m: float = 0.5) -> float:
    """Share of the reference's decoded elements that have a partner among the other run's
    elements (one to one, greedy by chamfer distance) with the same label and a chamfer
    distance of at most ``max_chamfer_m`` metres."""
    from admap.deploy.elements import elements_for
    from admap.eval.chamfer_ap import chamfer_distance

    ref, other = elements_for(cfg, reference), elements_for(cfg, got)
    if not ref:
        return 1.0
    pairs = sorted((chamfer_distance(a.points, b.points), i, j) for i, a in enumerate(ref)
                   for j, b in enumerate(other) if a.cls == b.cls)
    used_a, used_b = set(), set()
    for d, i, j in pairs:
        if d > max_chamfer_m:
            break
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
    return len(used_a) / len(ref)


def drift(reference: dict, got: dict, cfg: ADMapConfig | None = None) -> dict:
    """Per-output max abs error, the share of equal labels and (with ``cfg``) the share of
    matching decoded elements (:func:`element_agreement`) of one frame. ``scores`` /
    ``labels`` / ``pts`` are in score order, so they compare element by element only while
    the order holds; ``cls_logits`` / ``pts_norm`` are per query."""
    row = {}
    for name, ref in reference.items():
        if name == "labels":
            row["labels_agreement"] = float(np.mean(np.asarray(got[name]) == ref)) if ref.size else 1.0
        elif np.issubdtype(ref.dtype, np.floating):
            row[f"{name}.max_abs_err"] = float(np.abs(got[name].astype(np.float64) - ref).max()) if ref.size else 0.0
    if cfg is not None:
        row["elements_matched_0.5m"] = element_agreement(cfg, reference, got)
    return row


def quantize_onnx(src: Path, dst: Path, reader: FrameReader, nodes: list[str], reduce_range: bool) -> None:
    """``quantize_static`` in QDQ format with per-channel weights over the given nodes."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    dst.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="admap_quant_") as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)  # the calibrator writes its augmented model to the working directory
        try:
            quantize_static(str(Path(src).resolve()), str(Path(dst).resolve()), reader,
                            quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                            weight_type=QuantType.QInt8, per_channel=True, reduce_range=reduce_range,
                            nodes_to_quantize=nodes, op_types_to_quantize=list(WEIGHTED_OPS),
                            calibrate_method=CalibrationMethod.MinMax,
                            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
                            calibration_providers=["CPUExecutionProvider"])
        finally:
            os.chdir(cwd)


def quantize_model_dir(model_dir: str | Path, out: str | Path | None = None, calibration: str | Path | None = None,
                       calibration_frames_count: int = 8, drift_frames: int = 2, threads: int | None = None,
                       log=print) -> dict:
    """Quantize an exported fp32 model directory into ``out`` (default ``<dir>_int8`` beside
    it); returns the new directory's manifest."""
    import onnx
    import onnxruntime

    t0 = time.perf_counter()
    md = ModelDir.open(model_dir)
    if md.manifest.get("precision", "fp32") != "fp32":
        raise QuantizeError(f"{md.path} is already {md.manifest['precision']}; quantize the fp32 directory")
    cfg = ADMapConfig.from_dict(md.manifest["config"])
    out = Path(out) if out is not None else md.path.with_name(md.path.name + "_int8")
    if out.resolve() == md.path.resolve():
        raise QuantizeError("the int8 directory must differ from the fp32 one")
    if out.exists():
        shutil.rmtree(out)
    fp32 = onnx.load(str(md.file("onnx")))
    nodes = quantizable_nodes(fp32)
    all_weighted = weighted_node_counts(fp32)
    del fp32
    log(f"calibrating on {calibration or 'synthetic frames'} ({calibration_frames_count} frames)")
    frames, calib_desc = calibration_frames(cfg, calibration_frames_count, calibration)
    reduce_range = reduce_range_needed()
    t = time.perf_counter()
    quantize_onnx(md.file("onnx"), out / ONNX_FILE, FrameReader(frames, md.input_names),
                  [n for names in nodes.values() for n in names], reduce_range)
    quant_s = time.perf_counter() - t
    del frames
    qmodel = onnx.load(str(out / ONNX_FILE))
    dequantized = {n.output[0] for n in qmodel.graph.node if n.op_type == "DequantizeLinear"}
    done = {n.name for n in qmodel.graph.node
            if n.op_type in WEIGHTED_OPS and all(i in dequantized for i in n.input[:2])}
    op_types = sorted({n.op_type for n in qmodel.graph.node})
    del qmodel
    q_per_stage = {st: {"weighted_nodes": count, "selected": len(nodes.get(st, [])),
                        "quantized": sum(n in done for n in nodes.get(st, []))} for st, count in all_weighted.items()}
    log(f"quantized {sum(r['quantized'] for r in q_per_stage.values())} nodes in {quant_s:.1f} s; drift check")
    from admap.deploy.export import parity_frames

    held_out = parity_frames(cfg, [0] * drift_frames, seed=DRIFT_SEED)
    ref_backend = OrtBackend(md, threads, spin=False)
    q_backend = OrtBackend(out / ONNX_FILE, threads, spin=False)
    rows = []
    for frame in held_out:
        ref = ref_backend.run(frame)
        got = q_backend.run(frame)
        if not all(np.isfinite(v).all() for v in got.values() if np.issubdtype(v.dtype, np.floating)):
            raise QuantizeError("the int8 graph gives non-finite outputs")
        rows.append({"num_points": int(frame["points"].shape[0]) if "points" in frame else None,
                     **drift(ref, got, cfg)})
    del ref_backend, q_backend
    (out / TRITON_CONFIG).write_text(triton_config(cfg, out.resolve().name))
    files = {f: {"sha256": sha256_file(out / f), "bytes": (out / f).stat().st_size} for f in (ONNX_FILE, TRITON_CONFIG)}
    manifest = {k: v for k, v in md.manifest.items() if k not in ("torchscript", "parity", "files", "export")}
    manifest.update({
        "precision": "int8",
        "model_id": f"{md.manifest.get('model_id', 'admap').rsplit('-', 1)[0]}_int8-{files[ONNX_FILE]['sha256'][:12]}",
        "files": files,
        "onnx": {**{k: v for k, v in md.manifest["onnx"].items() if k != "external_data"}, "file": ONNX_FILE,
                 "op_types": op_types},
        "triton": {**md.manifest.get("triton", {}), "file": TRITON_CONFIG, "model_name": out.resolve().name},
        "quantization": {
            "tool": f"onnxruntime.quantization.quantize_static (onnxruntime {onnxruntime.__version__})",
            "format": "QDQ", "activations": "uint8, asymmetric, per tensor", "weights": "int8, symmetric, per channel",
            "reduce_range": reduce_range, "calibration_method": "MinMax", "calibration": calib_desc,
            "fp32_model": {"path": str(md.path.resolve()), "model_id": md.manifest.get("model_id"),
                           "sha256": md.manifest["files"][md.manifest["onnx"]["file"]]["sha256"]},
            "op_types": list(WEIGHTED_OPS), "quantized_stages": list(QUANTIZED_STAGES),
            "kept_fp32": "voxelization, sparse encoder (rules and matmuls), LSS geometry + pooling, attention "
                         "products, layer norms, the coder: everything without a constant weight or outside the "
                         "quantized stages",
            "nodes_per_stage": q_per_stage,
            "time_s": round(quant_s, 1)},
        "parity": {"reference": "the fp32 graph on ONNX Runtime (CPU)", "gated": False,
                   "frames": rows, "held_out": f"synthetic seeds {DRIFT_SEED}..{DRIFT_SEED + drift_frames - 1}"},
        "export": {"timings": {"total_s": round(time.perf_counter() - t0, 2)}},
    })
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1))
    log(f"int8 model -> {out}")
    return manifest


def worst_drift(manifest: dict) -> dict:
    """Worst per-output error and lowest label agreement over the manifest's drift frames."""
    worst: dict[str, float] = {}
    for row in manifest.get("parity", {}).get("frames", []):
        for k, v in row.items():
            if k.endswith("max_abs_err"):
                worst[k] = max(worst.get(k, 0.0), v)
            elif k in ("labels_agreement", "elements_matched_0.5m"):
                worst[k] = min(worst.get(k, 1.0), v)
    return worst
