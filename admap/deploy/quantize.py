"""Static int8 quantization of an exported model directory with ONNX Runtime's tooling.

:func:`quantize_model_dir` turns the fp32 graph of an exported directory into a QDQ graph
(``onnxruntime.quantization.quantize_static``: uint8 activations, int8 per-channel weights,
MinMax calibration one frame at a time: :func:`calibrate_min_max`) written as its own model
directory beside the fp32 one (``1/model.onnx``, ``config.pbtxt``, ``manifest.json``; no
TorchScript). Only the weighted Conv / MatMul / Gemm nodes of the stages that carry the FLOPs
are quantized (:data:`QUANTIZED_STAGES`); the voxelizer, the sparse encoder and its rule
books, the LSS geometry and pooling, attention products and the coder stay fp32, so
everything integer-valued or geometric is exact. Calibration frames go through the real
preprocessing (``frame_inputs``): synthetic scenes by default, or the user's frames on disk.
The manifest records the precision, the calibration set, the nodes quantized per stage and
the drift against the fp32 graph on held-out frames, which must stay within
:data:`INT8_GATE` for the directory to be written.
"""
from __future__ import annotations

import ast
import os
import re
import tempfile
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from admap.config.presets import ADMapConfig
from admap.deploy.geometry import GEOMETRY_FILE, graph_feeds
from admap.deploy.model_dir import BINDING_KEY, ONNX_FILE, ModelDir, binding, write_manifest
from admap.deploy.parity_frames import parity_frames
from admap.deploy.runtime import OrtBackend, cpu_flags, geometry_planner
from admap.deploy.triton import CONFIG_FILE as TRITON_CONFIG
from admap.deploy.triton import triton_config
from admap.modeling.stages import REST, ordered, stage_of

WEIGHTED_OPS = ("Conv", "MatMul", "Gemm")
CALIBRATION_SEED = 5000
DRIFT_SEED = 9000

QUANTIZED_STAGES = ("image backbone+FPN", "DepthNet", "LSS convs", "fuser", "MPN", "decoder")
# outputs in score order: they compare element by element only while the order holds
SCORE_ORDERED = ("scores", "labels", "pts")


class QuantizeError(RuntimeError):
    """The model could not be quantized, or the calibration frames are unusable."""


def node_stage(scopes: str | None) -> str:
    """The stage of a node (:func:`admap.modeling.stages.stage_of`) from its exporter name
    scopes (``pkg.torch.onnx.name_scopes``: module paths under the export wrapper's ``model.``)."""
    if scopes:
        try:
            deepest = [s for s in ast.literal_eval(scopes) if isinstance(s, str) and s.startswith("model.")]
        except (ValueError, SyntaxError):
            deepest = []
        if deepest:
            return stage_of(deepest[-1].removeprefix("model."))
    return REST


def node_stages(model) -> dict[str, str]:
    """Node name -> stage for every node of an ONNX model (``onnx.ModelProto``). Nodes without
    name scopes (the Q / DQ pairs the quantizer inserts) take the stage of the node that makes
    their input, else of the first node that reads their output."""
    out, producer, consumer = {}, {}, {}
    for node in model.graph.node:
        meta = {p.key: p.value for p in node.metadata_props}
        scopes = meta.get("pkg.torch.onnx.name_scopes")
        out[node.name] = node_stage(scopes) if scopes else None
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


def profile_stage(name: str, stages: dict[str, str]) -> str | None:
    """The stage of a node in a runtime profile (``stages`` from :func:`profile_stages`): its
    graph name, or the name of the node or tensor it was made from (ONNX Runtime prefixes
    ``fused `` and appends ``/FusionName``, ``_token_N`` or ``_nchwc``, OpenVINO appends
    ``/WithoutBiases`` and the like).
    None for a name that is none of these: the profile tables report such time apart from
    the stages instead of giving it to :data:`REST`, the head's own nodes."""
    base = name.split("/")[0].removeprefix("fused ")
    for candidate in (name, base, re.sub(r"_token_\d+$", "", base), re.sub(r"_nchwc$", "", base)):
        if candidate in stages:
            return stages[candidate]
    return None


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


def calibration_inputs(cfg: ADMapConfig, count: int, source: str | Path | None = None,
                       seed: int = CALIBRATION_SEED) -> tuple[Iterator[dict[str, np.ndarray]], dict]:
    """Deploy inputs of the calibration frames, prepared one at a time as they are read (so
    calibration holds one frame, whatever the count), and a description of the set: ``count``
    synthetic scenes (seeds ``seed``..), or the frames saved under ``source`` (one frame
    directory, or a directory of frame directories; the first ``count`` in name order)."""
    from admap.deploy.frame_inputs import frame_inputs

    if count < 1:
        raise QuantizeError(f"at least one calibration frame is needed, not {count}")
    if source is None:
        from admap.data.synthetic import generate_frame

        frames = (frame_inputs(generate_frame(seed + i), cfg).arrays for i in range(count))
        return frames, {"source": "synthetic", "generator": "admap.data.synthetic.generate_frame",
                        "seeds": [seed + i for i in range(count)], "count": count}
    from admap.data.frame import FrameError, SensorFrame

    root = Path(source)
    if not root.is_dir():
        raise QuantizeError(f"calibration directory not found: {root}")
    dirs = [root] if any(p.is_file() for p in root.iterdir()) else sorted(p for p in root.iterdir() if p.is_dir())
    dirs = dirs[:count]
    if not dirs:
        raise QuantizeError(f"no frame directories under {root}")

    def load(d: Path) -> dict[str, np.ndarray]:
        try:
            return frame_inputs(SensorFrame.load(d, cfg.camera_names), cfg).arrays
        except (FrameError, OSError, ValueError) as exc:
            raise QuantizeError(f"calibration frame {d}: {exc}") from None

    return (load(d) for d in dirs), {"source": "directory", "name": root.name, "frames": [d.name for d in dirs],
                                     "count": len(dirs)}


def calibration_frames(cfg: ADMapConfig, count: int, source: str | Path | None = None,
                       seed: int = CALIBRATION_SEED) -> tuple[list[dict[str, np.ndarray]], dict]:
    """:func:`calibration_inputs` as a list (every frame in memory at once)."""
    frames, desc = calibration_inputs(cfg, count, source, seed)
    return list(frames), desc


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
    from admap.eval.polylines import chamfer_distance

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


def stage_outputs(model) -> dict[str, list[str]]:
    """Stage -> the float tensors its nodes make that another stage's node reads, or that are
    per-query graph outputs (``model``: an fp32 ``onnx.ModelProto``): the values one stage
    hands on."""
    from onnx import TensorProto

    stages = node_stages(model)
    made_by = {t: stages[n.name] for n in model.graph.node for t in n.output}
    floats = {v.name for v in [*model.graph.value_info, *model.graph.output]
              if v.type.tensor_type.elem_type == TensorProto.FLOAT}
    out: dict[str, set[str]] = {}
    for node in model.graph.node:
        for t in node.input:
            if t in floats and made_by.get(t, stages[node.name]) != stages[node.name]:
                out.setdefault(made_by[t], set()).add(t)
    for v in model.graph.output:
        if v.name in floats and v.name in made_by and v.name not in SCORE_ORDERED:
            out.setdefault(made_by[v.name], set()).add(v.name)
    return {s: sorted(out[s]) for s in ordered(out)}


def _probe_session(model, names: list[str], threads: int | None):
    """An ONNX Runtime session over ``model`` (a ``ModelProto``, changed in place) that also
    outputs those of the tensors ``names`` that its nodes make."""
    import onnxruntime
    from onnx import TensorProto, helper

    present = {o.name for o in model.graph.output}
    made = {t for n in model.graph.node for t in n.output}
    model.graph.output.extend(helper.make_tensor_value_info(t, TensorProto.FLOAT, None)
                              for t in names if t not in present and t in made)
    so = onnxruntime.SessionOptions()
    so.enable_cpu_mem_arena = False
    if threads:
        so.intra_op_num_threads = int(threads)
    return onnxruntime.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def stage_drift(fp32_path: str | Path, int8_path: str | Path, feeds: Iterable[dict[str, np.ndarray]],
                threads: int | None = None) -> list[dict]:
    """Where the int8 error comes from: for each stage (in stage-table order), the error of
    what it hands on (:func:`stage_outputs`) in the int8 graph against the fp32 graph on
    ``feeds`` (main-graph inputs), over the frames: the relative RMS error
    (``||int8 - fp32|| / ||fp32||``) of its main output (its largest tensor, the map or
    features it hands on: smaller tensors of other scales, such as calibration vectors, would
    dilute a pooled figure) and the max abs error over all its tensors. The error is
    cumulative: a stage's row holds what the stages before it passed in, so the stage where
    it grows is where it is made (exact fp32 stages fed only by the inputs stay at 0)."""
    import onnx

    boundaries = stage_outputs(onnx.load(str(fp32_path), load_external_data=False))
    names = [t for ts in boundaries.values() for t in ts]
    feeds = list(feeds)

    def values(path) -> list[dict[str, np.ndarray]]:
        session = _probe_session(onnx.load(str(path)), names, threads)  # one graph in memory at a time
        inputs = [i.name for i in session.get_inputs()]
        outputs = [o.name for o in session.get_outputs()]
        return [{t: v for t, v in zip(outputs, session.run(None, {k: np.ascontiguousarray(f[k]) for k in inputs}),
                                      strict=True) if t in names} for f in feeds]

    reference = values(fp32_path)
    sums: dict[str, np.ndarray] = {}  # tensor -> squared error, squared value, max abs error, elements
    for a, b in zip(reference, values(int8_path), strict=True):
        for t in names:
            if t in a and t in b and a[t].size:
                x, y = a[t].astype(np.float64), b[t].astype(np.float64)
                row = sums.setdefault(t, np.zeros(4))
                row[:2] += (np.square(y - x).sum(), np.square(x).sum())
                row[2], row[3] = max(row[2], float(np.abs(y - x).max())), x.size
    worst = {}
    for stage, tensors in boundaries.items():
        seen = [t for t in tensors if t in sums]
        main = max(seen, key=lambda t: sums[t][3], default=None)
        e, v = (sums[main][0], sums[main][1]) if main else (0.0, 0.0)
        worst[stage] = {"rel_rms_err": float(np.sqrt(e / v)) if v else float(e > 0),
                        "max_abs_err": max((float(sums[t][2]) for t in seen), default=0.0),
                        "main_tensor": main}
    return [{"stage": s, "tensors": len(boundaries[s]), "quantized": s in QUANTIZED_STAGES,
             "main_tensor": worst[s]["main_tensor"],
             **{k: float(f"{worst[s][k]:.4g}") for k in ("rel_rms_err", "max_abs_err")}} for s in boundaries]


def calibration_session(augmented: str | Path):
    """The session over the calibrator's augmented graph: unoptimized as in
    ``onnxruntime.quantization`` (the reduced tensors are those of the fp32 graph), but in
    priority order. The default order keeps most activations alive until their ReduceMin /
    ReduceMax run, several times the memory of plain inference; priority order runs each
    reduction right after its tensor is made."""
    import onnxruntime

    so = onnxruntime.SessionOptions()
    so.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.execution_order = onnxruntime.ExecutionOrder.PRIORITY_BASED
    return onnxruntime.InferenceSession(str(augmented), sess_options=so, providers=["CPUExecutionProvider"])


def calibrate_min_max(model: str | Path, frames: Iterable[dict[str, np.ndarray]], input_names: list[str],
                      workdir: str | Path, op_types: tuple[str, ...] = WEIGHTED_OPS):
    """MinMax ranges (``onnxruntime.quantization.TensorsData``) of the float inputs and outputs
    of the ``op_types`` nodes over ``frames``, as ``quantize_static`` calibrates them, one frame
    at a time: each frame's ranges come from ONNX Runtime's ``MinMaxCalibrater`` and are merged
    with ``fmin`` / ``fmax`` (the ``nanmin`` / ``nanmax`` it takes over all frames at once), so
    memory does not grow with the number of frames. The augmented graph goes to ``workdir``."""
    from onnxruntime.quantization import CalibrationMethod, MinMaxCalibrater, TensorData, TensorsData

    frames = iter(frames)
    frame = next(frames, None)
    if frame is None:
        raise QuantizeError("no calibration frames")
    calibrator = MinMaxCalibrater(Path(model), list(op_types),
                                  augmented_model_path=str(Path(workdir) / "augmented.onnx"))
    calibrator.augment_graph()
    calibrator.infer_session = calibration_session(calibrator.augmented_model_path)
    merged: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    while frame is not None:
        calibrator.calibrate_tensors_range = None  # collect_data merges into it: keep this frame's ranges alone
        calibrator.collect_data(FrameReader([frame], input_names))
        frame = None  # released before the next one is prepared
        for name, data in calibrator.compute_data().items():
            low, high = data.range_value
            if name in merged:
                low, high = np.fmin(merged[name][0], low), np.fmax(merged[name][1], high)
            merged[name] = (low, high)
        frame = next(frames, None)
    return TensorsData(CalibrationMethod.MinMax,
                       {k: TensorData(lowest=lo, highest=hi) for k, (lo, hi) in merged.items()})


def quantize_onnx(src: Path, dst: Path, frames: Iterable[dict[str, np.ndarray]], input_names: list[str],
                  nodes: list[str], reduce_range: bool) -> None:
    """``quantize_static`` in QDQ format with per-channel weights over the given nodes, on the
    MinMax ranges of :func:`calibrate_min_max` (handed over as its calibration cache, so the
    calibration session is gone before the quantizer loads the model)."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static, save_tensors_data

    dst.parent.mkdir(parents=True, exist_ok=True)
    src = Path(src).resolve()
    with tempfile.TemporaryDirectory(prefix="admap_quant_") as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)  # nothing of ONNX Runtime's quantization tools lands in the caller's directory
        try:
            cache = Path(tmp) / "ranges.json"
            save_tensors_data(calibrate_min_max(src, frames, input_names, tmp), cache)
            quantize_static(str(src), str(Path(dst).resolve()), None,
                            quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                            weight_type=QuantType.QInt8, per_channel=True, reduce_range=reduce_range,
                            nodes_to_quantize=nodes, op_types_to_quantize=list(WEIGHTED_OPS),
                            calibrate_method=CalibrationMethod.MinMax,
                            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
                            calibration_cache_path=str(cache))
        finally:
            os.chdir(cwd)


# The int8 drift gate: the worst value over the held-out frames of each figure of :func:`drift`
# ("max": at most, "min": at least). The per-query maxima cover every query, low-scored ones
# too, so they bound gross breakage (a stage that lost its range) rather than accuracy: the
# shipped demo model keeps its mAP within the 0.01 budget while some low-scored queries move by
# a few tenths of a logit. Decoded elements must mostly stay where they were (a matched element
# is within 0.5 m with the same class).
INT8_GATE = {"cls_logits.max_abs_err": ("max", 0.5), "pts_norm.max_abs_err": ("max", 0.1),
             "elements_matched_0.5m": ("min", 0.7)}


def check_drift(rows: list[dict], gate: dict | None = None) -> list[str]:
    """The figures of ``rows`` (one :func:`drift` row per frame) beyond ``gate``
    (default :data:`INT8_GATE`), as one line each; empty when every figure holds."""
    gate = INT8_GATE if gate is None else gate
    failures = []
    for key, (kind, bound) in gate.items():
        values = [row[key] for row in rows if key in row]
        if not values:
            failures.append(f"{key}: not measured")
            continue
        worst = max(values) if kind == "max" else min(values)
        if (kind == "max" and not worst <= bound) or (kind == "min" and not worst >= bound):
            failures.append(f"{key} {worst:.4g} {'>' if kind == 'max' else '<'} {bound:g}")
    return failures


def quantize_model_dir(model_dir: str | Path, out: str | Path | None = None, calibration: str | Path | None = None,
                       calibration_frames_count: int = 8, drift_frames: int = 2, threads: int | None = None,
                       gate: dict | None = None, log=print) -> dict:
    """Quantize an exported fp32 model directory into ``out`` (default ``<dir>_int8`` beside
    it); returns the new directory's manifest. Built beside ``out`` and swapped in only when
    complete and within ``gate`` (:func:`check_drift`): a failure leaves an old ``out`` as it was."""
    from admap.deploy.staging import StagingError, check_target, clean_stale, commit, discard, stage

    md = ModelDir.open(model_dir)
    out = Path(out) if out is not None else md.path.with_name(md.path.name + "_int8")
    if out.resolve() == md.path.resolve():
        raise QuantizeError("the int8 directory must differ from the fp32 one")
    try:
        target = check_target(out)
    except StagingError as exc:
        raise QuantizeError(str(exc)) from None
    clean_stale(target)
    staged = stage(target)
    try:
        manifest = quantize_into(md, staged, target.name, calibration, calibration_frames_count, drift_frames,
                                 threads, gate, log)
        ModelDir.open(staged, building=True)
        commit(staged, target)
    except BaseException:
        discard(staged)
        raise
    log(f"int8 model -> {target}")
    return manifest


def quantize_into(md: ModelDir, out: Path, name: str, calibration: str | Path | None = None,
                  calibration_frames_count: int = 8, drift_frames: int = 2, threads: int | None = None,
                  gate: dict | None = None, log=print) -> dict:
    """Write the int8 directory of the fp32 directory ``md`` into ``out`` (a build directory
    that becomes the model directory ``name``); returns its manifest. Raises
    :class:`QuantizeError` when the drift on the held-out frames is beyond ``gate``."""
    import onnx
    import onnxruntime

    t0 = time.perf_counter()
    if md.manifest.get("precision", "fp32") != "fp32":
        raise QuantizeError(f"{md.path} is already {md.manifest['precision']}; quantize the fp32 directory")
    cfg = ADMapConfig.from_dict(md.manifest["config"])
    fp32 = onnx.load(str(md.file("onnx")))
    nodes = quantizable_nodes(fp32)
    all_weighted = weighted_node_counts(fp32)
    del fp32
    log(f"calibrating on {calibration or 'synthetic frames'} ({calibration_frames_count} frames)")
    frames, calib_desc = calibration_inputs(cfg, calibration_frames_count, calibration)
    reduce_range = reduce_range_needed()
    t = time.perf_counter()
    planner = geometry_planner(md, threads)
    graph_inputs = md.graph_input_names
    frames = (graph_feeds(planner, f) for f in frames)  # one frame at a time, with its (kept) plan
    quantize_onnx(md.file("onnx"), out / ONNX_FILE, frames, graph_inputs,
                  [n for names in nodes.values() for n in names], reduce_range)
    quant_s = time.perf_counter() - t
    manifest = {k: v for k, v in md.manifest.items()
                if k not in ("torchscript", "parity", "files", "export", "variants", "model_id")}
    manifest["precision"] = "int8"
    qmodel = onnx.load(str(out / ONNX_FILE))
    dequantized = {n.output[0] for n in qmodel.graph.node if n.op_type == "DequantizeLinear"}
    done = {n.name for n in qmodel.graph.node
            if n.op_type in WEIGHTED_OPS and all(i in dequantized for i in n.input[:2])}
    op_types = sorted({n.op_type for n in qmodel.graph.node})
    kept = [p for p in qmodel.metadata_props if p.key != BINDING_KEY]
    del qmodel.metadata_props[:]
    qmodel.metadata_props.extend(kept)
    qmodel.metadata_props.add(key=BINDING_KEY, value=binding(manifest))
    onnx.save(qmodel, str(out / ONNX_FILE))
    del qmodel
    files = [ONNX_FILE, TRITON_CONFIG]
    if planner is not None:
        # the same geometry graph, bound to the int8 manifest
        geo = onnx.load(str(md.file("geometry")))
        geo_props = [p for p in geo.metadata_props if p.key != BINDING_KEY]
        del geo.metadata_props[:]
        geo.metadata_props.extend(geo_props)
        geo.metadata_props.add(key=BINDING_KEY, value=binding(manifest))
        onnx.save(geo, str(out / GEOMETRY_FILE))
        files.insert(1, GEOMETRY_FILE)
    q_per_stage = {st: {"weighted_nodes": count, "selected": len(nodes.get(st, [])),
                        "quantized": sum(n in done for n in nodes.get(st, []))} for st, count in all_weighted.items()}
    log(f"quantized {sum(r['quantized'] for r in q_per_stage.values())} nodes in {quant_s:.1f} s; drift check")
    held_out = parity_frames(cfg, [0] * drift_frames, seed=DRIFT_SEED)
    ref_backend = OrtBackend(md, threads, spin=False, geometry=planner)
    q_backend = OrtBackend(out / ONNX_FILE, threads, spin=False, geometry=planner)
    rows = []
    for frame in held_out:
        ref = ref_backend.run(frame)
        got = q_backend.run(frame)
        if not all(np.isfinite(v).all() for v in got.values() if np.issubdtype(v.dtype, np.floating)):
            raise QuantizeError("the int8 graph gives non-finite outputs")
        rows.append({"num_points": int(frame["points"].shape[0]) if "points" in frame else None,
                     **drift(ref, got, cfg)})
    del ref_backend, q_backend
    per_stage = stage_drift(md.file("onnx"), out / ONNX_FILE,
                            (graph_feeds(planner, f) for f in held_out), threads)
    for row in per_stage:
        log(f"  drift after {row['stage']}: rel RMS {row['rel_rms_err']:.3g}, max abs {row['max_abs_err']:.3g}"
            f"{' (quantized)' if row['quantized'] else ''}")
    gate = INT8_GATE if gate is None else gate
    failures = check_drift(rows, gate)
    if failures:
        raise QuantizeError("int8 drift gate failed against the fp32 graph: " + "; ".join(failures))
    (out / TRITON_CONFIG).write_text(triton_config(cfg, name))
    manifest.update({
        "onnx": {**{k: v for k, v in md.manifest["onnx"].items() if k != "external_data"}, "file": ONNX_FILE,
                 "op_types": op_types},
        "triton": {**md.manifest.get("triton", {}), "file": TRITON_CONFIG, "model_name": name},
        "quantization": {
            "tool": f"onnxruntime.quantization.quantize_static (onnxruntime {onnxruntime.__version__}) on "
                    "MinMaxCalibrater ranges merged frame by frame",
            "format": "QDQ", "activations": "uint8, asymmetric, per tensor", "weights": "int8, symmetric, per channel",
            "reduce_range": reduce_range, "calibration_method": "MinMax", "calibration": calib_desc,
            "fp32_model": {"model_id": md.manifest.get("model_id"),
                           "sha256": md.manifest["files"][md.manifest["onnx"]["file"]]["sha256"]},
            "op_types": list(WEIGHTED_OPS), "quantized_stages": list(QUANTIZED_STAGES),
            "kept_fp32": "voxelization, sparse encoder (rules and matmuls), LSS geometry + pooling, attention "
                         "products, layer norms, the coder: everything without a constant weight or outside the "
                         "quantized stages",
            "nodes_per_stage": q_per_stage,
            "stage_drift": per_stage,
            "time_s": round(quant_s, 1)},
        "parity": {"reference": "the fp32 graph on ONNX Runtime (CPU)", "gated": True,
                   "gate": {k: {kind: bound} for k, (kind, bound) in gate.items()},
                   "frames": rows, "held_out": f"synthetic seeds {DRIFT_SEED}..{DRIFT_SEED + drift_frames - 1}"},
        "export": {"timings": {"total_s": round(time.perf_counter() - t0, 2)}},
    })
    base = str(md.manifest.get("model_id") or f"admap_{cfg.name}").rsplit("-", 1)[0]
    return write_manifest(out, manifest, files, f"{base}_int8")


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
