"""Export library: a checkpoint (or seeded random weights) -> a deployable model directory.

The directory holds one standard-op ONNX graph from sensor inputs to decoded map elements
(``1/model.onnx``, voxelization and sparse encoder included, dynamic point count; its
weights in ``1/model.onnx.data``, so that ONNX Runtime holds them once) with the LSS cell
plan of the frame's calibration as further inputs, the geometry graph that plan is made from
(``1/geometry.onnx``, calibration only: the runtimes run it once per calibration,
:mod:`admap.deploy.geometry`), a TorchScript module (``model.ts``, runs with only torch installed), ``manifest.json``
(inputs, preprocessing, parity figures, hashes, what was stripped) and a Triton
``config.pbtxt`` (the directory is a Triton model-repository entry for its onnxruntime
backend). :func:`export_model` fails with :class:`ExportError` when PyTorch, TorchScript
and ONNX Runtime disagree beyond :data:`PARITY_TOL` on ``cls_logits`` / ``pts_norm`` or on
any label; the check runs the runtime backends that the service runs. The manifest fields
that give inputs and outputs their meaning are written into the graph and ``model.ts`` too
(:mod:`admap.deploy.model_dir`), and the directory is built beside its target and swapped in
only when complete (:mod:`admap.deploy.staging`).
``export/to_onnx.py`` is the command line over this module.
"""
from __future__ import annotations

import copy
import importlib.util
import platform
import time
import warnings
from pathlib import Path

import numpy as np
import torch

import admap
from admap.config.constants import MIN_DEPLOY_POINTS
from admap.config.official import UnsupportedConfigError
from admap.config.presets import PRESETS, ADMapConfig
from admap.config.resolve import ConfigError, resolve_config
from admap.deploy.beside import Beside, BesideError
from admap.deploy.geometry import GEOMETRY_FILE, GeometryPlanner, ort_cell_index
from admap.deploy.memory import peak_rss_mb
from admap.deploy.model_dir import (
    BINDING_KEY,
    ONNX_DATA_FILE,
    ONNX_FILE,
    TS_BINDING_FILE,
    TS_FILE,
    ModelDir,
    ModelDirError,
    binding,
    sha256_file,
    write_manifest,
)
from admap.deploy.onnx_export import export_onnx_graph
from admap.deploy.parity_frames import parity_frames
from admap.deploy.runtime import OpenVinoBackend, OrtBackend, cpu_flags
from admap.deploy.staging import StagingError, check_target, clean_stale, commit, discard, stage
from admap.deploy.strip import (
    DeployModule,
    GeometryModule,
    one2many_drop_effect,
    removed_params,
    strip_for_deploy,
)
from admap.deploy.torch_runtime import EagerBackend, OfficialBackend, TorchScriptBackend
from admap.deploy.triton import CONFIG_FILE as TRITON_CONFIG
from admap.deploy.triton import triton_config
from admap.modeling.checkpoint import CheckpointError, load_model
from admap.modeling.model import build_model
from admap.structures.cell_plan import GEOMETRY_INPUTS, geometry_specs, plan_from_layout, plan_layout, plan_specs
from admap.structures.specs import input_specs, output_specs

__all__ = ["PARITY_TOL", "PRECISIONS", "ExportError", "check_parity", "check_precision", "export_model",
           "parity_frames", "worst_parity_error"]

PARITY_TOL = 1e-4
STANDARD_DOMAINS = ("", "ai.onnx")
DEFAULT_RANDOM_CONFIG = "nuscenes_fusion"
PRECISIONS = ("fp32", "int8", "bf16")


class ExportError(RuntimeError):
    """The export could not be made or did not prove equal to PyTorch."""


def openvino_available() -> bool:
    return importlib.util.find_spec("openvino") is not None


def check_precision(precision: str, flags: set[str] | None = None) -> None:
    """Raise :class:`ExportError` for a precision this export cannot make here.

    bf16 is not a graph of its own: ONNX Runtime's CPU provider has no bf16 Conv / MatMul
    kernels, so bf16 would be a runtime setting of the OpenVINO backend, and only on CPUs with
    AVX-512 BF16 or AMX, where the fp32 graph is what to ship."""
    if precision not in PRECISIONS:
        raise ExportError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    if precision == "bf16":
        flags = cpu_flags() if flags is None else flags
        have = sorted({"avx512_bf16", "amx_bf16"} & flags)
        vec = sorted(f for f in flags if f.startswith(("avx", "amx")))
        raise ExportError("bf16 is not offered: ONNX Runtime's CPU provider has no bf16 Conv/MatMul kernels "
                          "and the graph stays fp32; " + (f"this CPU has {have}: serve the fp32 export with "
                          "--backend openvino, which may run it in bf16" if have else
                          f"this CPU has no AVX-512 BF16 / AMX (vector extensions: {vec or 'unknown'})"))


def _log(msg: str) -> None:
    print(f"[export {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def load_for_export(checkpoint: str | Path | None, config=None, init: str | None = None,
                    seed: int = 0) -> tuple[torch.nn.Module, object, dict]:
    """(model in eval mode, load report or None, weights description)."""
    try:
        cfg = None if config is None else resolve_config(config)
    except (ConfigError, UnsupportedConfigError, FileNotFoundError) as exc:
        raise ExportError(f"--config: {exc}") from None
    if init == "random":
        if checkpoint is not None:
            raise ExportError("give either a checkpoint or --init random, not both")
        model = build_model(cfg or PRESETS[DEFAULT_RANDOM_CONFIG], seed=seed).eval()
        return model, None, {"init": "random", "seed": seed,
                             "note": "seeded random weights: the architecture, not a trained model"}
    if checkpoint is None:
        raise ExportError("no checkpoint given (pass CKPT, or --init random --seed S)")
    path = Path(checkpoint)
    if not path.is_file():
        raise ExportError(f"checkpoint not found: {path}")
    try:
        model, report = load_model(path, cfg)
    except (CheckpointError, UnsupportedConfigError, ConfigError, KeyError) as exc:
        raise ExportError(str(exc)) from None
    return model.eval(), report, {"checkpoint": path.name, "sha256": sha256_file(path)}


def _args(wrapper: DeployModule, inputs: dict[str, np.ndarray]) -> tuple:
    return tuple(torch.from_numpy(np.ascontiguousarray(inputs[k])) for k in wrapper.input_names)


def _dynamic_shapes(wrapper: DeployModule) -> tuple:
    """The graph's dynamic axes, positional: the point count and the plan's sizes (every
    string dimension of :func:`plan_specs`, bounded by what a plan can hold)."""
    dims: dict[str, torch.export.Dim] = {}

    def dim(name: str, lo: int, hi: int) -> torch.export.Dim:
        return dims.setdefault(name, torch.export.Dim(name, min=lo, max=hi))

    specs = {s.name: s for s in plan_specs(wrapper.model.cfg)}
    out = []
    for name in wrapper.input_names:
        if name == "points":
            out.append({0: dim("num_points", MIN_DEPLOY_POINTS, 4_000_000)})
        elif name in specs:
            out.append({a: dim(d, 2, 1 << 28) for a, d in enumerate(specs[name].shape) if isinstance(d, str)} or None)
        else:
            out.append(None)
    return (tuple(out),)  # one entry: DeployModule.forward's *args


def export_onnx(wrapper: DeployModule, example: dict, path: Path, opset: int, metadata: dict[str, str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    export_onnx_graph(wrapper, _args(wrapper, example), path, opset=opset, input_names=wrapper.input_names,
                      output_names=wrapper.output_names, dynamic_shapes=_dynamic_shapes(wrapper), external_data=True,
                      metadata=metadata)


def export_geometry(wrapper: DeployModule, example: dict, path: Path, opset: int, metadata: dict[str, str]) -> None:
    """The geometry graph: calibration inputs -> ``lss_cell_index``."""
    module = GeometryModule(wrapper).eval()
    export_onnx_graph(module, tuple(torch.from_numpy(example[k]) for k in GEOMETRY_INPUTS), path, opset=opset,
                      input_names=module.input_names, output_names=module.output_names, metadata=metadata)


def plan_example(wrapper: DeployModule, frame: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``frame`` with its plan inputs, made by the eager geometry of ``wrapper``."""
    with torch.no_grad():
        index = wrapper.cell_index(*(torch.from_numpy(frame[k]) for k in GEOMETRY_INPUTS)).numpy()
    return {**frame, **plan_from_layout(index, plan_layout(wrapper.model.cfg))}


def export_torchscript(wrapper: DeployModule, example: dict, path: Path, extra_files: dict[str, str]) -> None:
    """``model.ts``: the sensor inputs alone (its LSS computes the geometry and plan inside,
    so that it runs with only torch)."""
    module = DeployModule(wrapper.model).eval()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(module, _args(module, example), check_trace=False, strict=False)
    traced.save(str(path), _extra_files=extra_files)


def onnx_op_types(path: Path) -> tuple[list[str], list[str]]:
    """(sorted op types, non-standard domains found)."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    ops, domains = set(), set()

    def walk(graph):
        for node in graph.node:
            ops.add(node.op_type if node.domain in STANDARD_DOMAINS else f"{node.domain}::{node.op_type}")
            if node.domain not in STANDARD_DOMAINS:
                domains.add(node.domain)
            for attr in node.attribute:
                if attr.g is not None and attr.g.node:
                    walk(attr.g)
    walk(model.graph)
    return sorted(ops), sorted(domains)


class Recorded:
    """A backend whose answers are kept per frame object, so that one export compares each
    backend's outputs against several references without running it again."""

    def __init__(self, backend):
        self.backend, self._outputs, self.run_s = backend, {}, []

    def run(self, frame: dict) -> dict:
        key = id(frame)
        if key not in self._outputs:
            t = time.perf_counter()
            self._outputs[key] = (frame, self.backend.run(frame))
            self.run_s.append(round(time.perf_counter() - t, 2))
        return self._outputs[key][1]


def check_parity(reference, backends: dict, frames: list[dict]) -> list[dict]:
    """The reference backend against each of ``backends`` (name -> backend) on each frame;
    raises :class:`ExportError` on a mismatch."""
    figures, failures = [], []
    for frame in frames:
        ref = reference.run(frame)
        row = {"num_points": int(frame["points"].shape[0]) if "points" in frame else None}
        for backend, runner in backends.items():
            got = runner.run(frame)
            for name in ("cls_logits", "pts_norm", "scores", "pts"):
                err = float(np.abs(ref[name].astype(np.float64) - np.asarray(got[name], np.float64)).max())
                row[f"{backend}.{name}.max_abs_err"] = err
                if name in ("cls_logits", "pts_norm") and not err <= PARITY_TOL:
                    failures.append(f"{backend} {name} max abs err {err:.3e} > {PARITY_TOL:g} "
                                    f"at {row['num_points']} points")
            same = bool(np.array_equal(ref["labels"], np.asarray(got["labels"])))
            row[f"{backend}.labels_identical"] = same
            if not same:
                failures.append(f"{backend} labels differ at {row['num_points']} points")
        figures.append(row)
    if failures:
        raise ExportError("parity gate failed: " + "; ".join(failures))
    return figures


class Answers:
    """A reference whose answers were computed elsewhere (:func:`torch_references`), one per
    frame of ``frames`` in order."""

    def __init__(self, frames: list[dict], outputs: list[dict]):
        self._outputs = {id(f): o for f, o in zip(frames, outputs, strict=True)}

    def run(self, frame: dict) -> dict:
        return self._outputs[id(frame)]


def torch_references(model, stripped, frames: list[dict], torchscript: TorchScriptBackend | None = None) -> dict:
    """The PyTorch side of the parity gate: the stripped model's eager outputs on each of
    ``frames`` (its FLOPs counted on the first), the official inference of the full ``model``
    on the first frame, the effect of dropping one-to-many queries, and the ``torchscript``
    backend's outputs on each frame; with the seconds each took. Runs in :class:`Beside`'s
    child, on the threads it has."""
    from torch.utils.flop_counter import FlopCounterMode

    threads = torch.get_num_threads()
    seconds: dict[str, object] = {"threads": threads}
    eager = EagerBackend(copy.deepcopy(stripped), threads=threads)
    outputs, runs = [], []
    for i, frame in enumerate(frames):
        t = time.perf_counter()
        if i == 0:  # the counter only watches the ops go by: the same outputs
            with FlopCounterMode(display=False) as counter:
                outputs.append(eager.run(frame))
            flops = float(counter.get_total_flops())
        else:
            outputs.append(eager.run(frame))
        runs.append(round(time.perf_counter() - t, 2))
    seconds["eager_runs_s"] = runs
    t = time.perf_counter()
    official = OfficialBackend(model).run(frames[0])
    seconds["official_run_s"] = round(time.perf_counter() - t, 2)
    t = time.perf_counter()
    drop_effect = one2many_drop_effect(model, frames)
    seconds["one2many_drop_effect_s"] = round(time.perf_counter() - t, 2)
    ts_outputs = []
    if torchscript is not None:
        ts_runs = []
        for frame in frames:
            t = time.perf_counter()
            ts_outputs.append(torchscript.run(frame))
            ts_runs.append(round(time.perf_counter() - t, 2))
        seconds["torchscript_runs_s"] = ts_runs
    return {"flops": flops, "reference": outputs, "official": official, "drop_effect": drop_effect,
            "torchscript": ts_outputs, "seconds": seconds}


def preprocessing_recipe(cfg: ADMapConfig) -> dict:
    h, w = cfg.image_size
    return {
        "camera_order": list(cfg.camera_names),
        "source_image_size_hw": list(cfg.source_image_size),
        "color": "RGB",
        "resize": {"scale": cfg.image_scale, "interpolation": "bilinear (cv2.INTER_LINEAR) on float32 pixels",
                   "size_rule": "(int(W * scale), int(H * scale))",
                   "other_sizes": "an H x W image is resized by scale * min(H0 / H, W0 / W) (aspect kept)"},
        "normalize": {"mean": list(cfg.img_mean), "std": list(cfg.img_std), "order": "after resize",
                      "formula": "(pixel - mean) / std per RGB channel, float32",
                      "note": "the official pipeline normalises first; bilinear weights sum to 1, so the "
                              "two orders agree to float rounding"},
        "pad": {"to_hw": [h, w], "where": "bottom and right", "value": 0.0,
                "rule": "pad to the network size (a multiple of 32)"},
        "img_aug_matrix": "4x4 identity with [0,0] = [1,1] = the x/y resize factors actually applied; "
                          "no crop, so [:3,3] = 0",
        "camera_intrinsics": "K of the raw (unresized) image in the top-left 3x3 of a 4x4 identity",
        "points": f"float32 (N, {cfg.lidar_in_channels}) in the lidar frame, any N >= 2; points outside "
                  f"{list(cfg.lidar_range)} are ignored by the voxelizer" if cfg.fusion else None,
        "implementation": "admap.deploy.frame_inputs.frame_inputs",
    }


def bound_fields(cfg: ADMapConfig, precision: str = "fp32") -> dict:
    """The manifest fields that give inputs and outputs their meaning
    (:data:`admap.deploy.model_dir.BOUND_FIELDS`), written into the graph and ``model.ts``."""
    geo_in, geo_out = geometry_specs(cfg)
    geometry = {"file": GEOMETRY_FILE, "inputs": [s.to_dict() for s in geo_in],
                "outputs": [s.to_dict() for s in geo_out], "plan": plan_layout(cfg),
                "plan_inputs": [s.to_dict() for s in plan_specs(cfg)]}
    return {"format": "admap-model", "precision": precision, "config_name": cfg.name, "config": cfg.to_dict(),
            "modality": cfg.modality, "class_names": list(cfg.class_names), "camera_names": list(cfg.camera_names),
            "inputs": [s.to_dict() for s in input_specs(cfg)], "outputs": [s.to_dict() for s in output_specs(cfg)],
            "preprocessing": preprocessing_recipe(cfg),
            "point_cloud_range": list(cfg.lidar_range) if cfg.fusion else None, "map_range": list(cfg.pc_range),
            "geometry": geometry}


def _targets(out: str | Path, precision: str) -> tuple[Path, Path | None]:
    try:
        target = check_target(out)
        int8 = check_target(target.with_name(target.name + "_int8")) if precision == "int8" else None
    except StagingError as exc:
        raise ExportError(str(exc)) from None
    return target, int8


def export_model(checkpoint: str | Path | None = None, config=None, out: str | Path = "model",
                 opset: int = 18, init: str | None = None, seed: int = 0,
                 trace_points: int = 13_000, parity_points: tuple[int, ...] = (60_000, 0),
                 precision: str = "fp32", calibration: str | Path | None = None,
                 calibration_frames: int = 8) -> dict:
    """Export, prove parity and write the model directory; returns the manifest. With
    ``precision="int8"`` the quantized directory is written beside it (calibrated on
    ``calibration_frames`` synthetic frames or the frames under ``calibration``) and the
    fp32 manifest names it under ``variants``.

    Everything is built in directories beside the targets (:mod:`admap.deploy.staging`) and
    swapped in only once every check (parity gate, official inference, int8 drift gate, the
    directory's own verification) has passed: a failed or killed export leaves the old
    directories as they were."""
    check_precision(precision)
    if opset < 18:
        raise ExportError("opset must be >= 18 (scatter reductions and the dynamo exporter need it)")
    if trace_points in parity_points:
        raise ExportError("parity point counts must differ from the tracing point count")
    target, int8_target = _targets(out, precision)
    for t in (target, int8_target):
        if t is not None:
            clean_stale(t)
    staged = staged_int8 = None
    try:
        staged = stage(target)
        manifest = build_model_dir(staged, target.name, checkpoint, config, opset, init, seed, trace_points,
                                   parity_points)
        if precision == "int8":
            from admap.deploy.quantize import QuantizeError, quantize_into, worst_drift

            staged_int8 = stage(int8_target)
            try:
                q = quantize_into(ModelDir.open(staged, building=True), staged_int8, int8_target.name,
                                  calibration=calibration, calibration_frames_count=calibration_frames, log=_log)
            except QuantizeError as exc:
                raise ExportError(f"int8: {exc}") from None
            manifest["variants"] = {"int8": {"dir": f"../{int8_target.name}", "model_id": q["model_id"],
                                             "drift": worst_drift(q)}}
            manifest = write_manifest(staged, manifest, list(manifest["files"]), manifest["model_id"].rsplit("-", 1)[0])
        for d in (staged, staged_int8):
            if d is not None:
                try:
                    ModelDir.open(d, building=True)
                except ModelDirError as exc:
                    raise ExportError(f"the exported directory fails its own check: {exc}") from None
        if staged_int8 is not None:
            commit(staged_int8, int8_target)
            staged_int8 = None
        commit(staged, target)
        staged = None
    finally:
        for d in (staged, staged_int8):
            if d is not None:
                discard(d)
    _log(f"done in {manifest['export']['timings']['total_s']} s, peak RSS {manifest['export']['peak_rss_mb']} MB "
         f"-> {target}" + (f" and {int8_target}" if int8_target is not None else ""))
    return manifest


def build_model_dir(out: Path, name: str, checkpoint=None, config=None, opset: int = 18, init: str | None = None,
                    seed: int = 0, trace_points: int = 13_000, parity_points: tuple[int, ...] = (60_000, 0)) -> dict:
    """Write the fp32 model directory into ``out`` (a build directory that becomes the model
    directory ``name``); returns its manifest. Raises :class:`ExportError` on any failed check."""
    t0 = time.perf_counter()
    _log("loading model")
    model, report, weights = load_for_export(checkpoint, config, init, seed)
    cfg = model.cfg
    stripped, removed = strip_for_deploy(model, report)
    wrapper = DeployModule(stripped, planned=True).eval()
    bound = bound_fields(cfg)
    bound_json = binding(bound)
    timings = {}
    example = parity_frames(cfg, [trace_points], seed=seed + 100)[0]
    frames = parity_frames(cfg, list(parity_points) if cfg.fusion else [trace_points], seed=seed + 200)
    if cfg.fusion and any(int(f["points"].shape[0]) == trace_points for f in frames):
        raise ExportError("a parity frame has the tracing point count; choose other --parity-points")
    example = plan_example(wrapper, example)
    _log("TorchScript trace")
    t = time.perf_counter()
    export_torchscript(wrapper, example, out / TS_FILE, {TS_BINDING_FILE: bound_json})
    torchscript = TorchScriptBackend(out / TS_FILE, None, wrapper.sensor_names, wrapper.output_names)
    timings["torchscript_s"] = round(time.perf_counter() - t, 2)
    # the PyTorch side of the parity gate runs in a child process while this one traces the
    # ONNX graph (Python on one core) and runs the ONNX backends
    references = Beside(lambda: torch_references(model, stripped, frames, torchscript))
    try:
        _log(f"ONNX export (dynamo, opset {opset}); PyTorch and TorchScript parity runs beside it")
        t = time.perf_counter()
        export_onnx(wrapper, example, out / ONNX_FILE, opset, {BINDING_KEY: bound_json})
        export_geometry(wrapper, example, out / GEOMETRY_FILE, opset, {BINDING_KEY: bound_json})
        timings["onnx_export_s"] = round(time.perf_counter() - t, 2)
        ops, domains = onnx_op_types(out / ONNX_FILE)
        geometry_ops, geometry_domains = onnx_op_types(out / GEOMETRY_FILE)
        if domains or geometry_domains:
            raise ExportError(f"graph uses non-standard op domains {sorted(set(domains) | set(geometry_domains))}")
        _log(f"parity gate on frames with {list(parity_points) if cfg.fusion else [None]} points (0 = whole cloud)")
        t = time.perf_counter()
        layout = bound["geometry"]["plan"]

        def planner() -> GeometryPlanner:
            return GeometryPlanner(ort_cell_index(out / GEOMETRY_FILE), layout)

        opened = {"onnxruntime": lambda: OrtBackend(out / ONNX_FILE, geometry=planner())}
        if openvino_available():
            opened["openvino"] = lambda: OpenVinoBackend(out / ONNX_FILE, geometry=planner())
        backends, open_s = {}, {}
        for key, make in opened.items():
            t_open = time.perf_counter()
            backends[key] = Recorded(make())
            open_s[key] = round(time.perf_counter() - t_open, 2)
            for frame in frames:
                backends[key].run(frame)
        t_wait = time.perf_counter()
        try:
            ref = references.result()
        except BesideError as exc:
            raise ExportError(f"the PyTorch reference failed: {str(exc).splitlines()[0]}") from None
    except BaseException:
        references.cancel()
        raise
    timings["reference_wait_s"] = round(time.perf_counter() - t_wait, 2)
    reference = Answers(frames, ref["reference"])
    backends = {"torchscript": Answers(frames, ref["torchscript"]), **backends}
    figures = check_parity(reference, backends, frames)
    timings["parity_s"] = round(time.perf_counter() - t, 2)
    timings["parity_open_s"] = open_s
    timings["parity_runs_s"] = {k: b.run_s for k, b in backends.items() if isinstance(b, Recorded)}
    timings["references_s"] = {**ref["seconds"], "process_peak_rss_mb": round(references.peak_rss_mb, 1),
                               "in_a_child_process": references.forked}
    try:
        # the first (smaller) parity frame: the full training structure runs every stack
        official = check_parity(Answers(frames[:1], [ref["official"]]), {"torch_stripped": reference, **backends},
                                frames[:1])
    except ExportError as exc:
        raise ExportError(f"stripping changed the official inference: {exc}") from None
    flops, drop_effect = ref["flops"], ref["drop_effect"]
    del reference, backends
    (out / TRITON_CONFIG).write_text(triton_config(cfg, name))
    import onnx
    import onnxruntime

    n_params = sum(p.numel() for p in stripped.parameters())
    n_full = sum(p.numel() for p in model.parameters())
    timings["total_s"] = round(time.perf_counter() - t0, 2)
    # loading, stripping, planning the example, the manifest
    timings["other_s"] = round(timings["total_s"] - sum(timings[k] for k in (
        "onnx_export_s", "torchscript_s", "parity_s")), 2)
    manifest = {
        "format": "admap-model", "format_version": 2, "model_id": None, **bound,
        "weights": weights,
        "onnx": {"file": ONNX_FILE, "external_data": ONNX_DATA_FILE, "opset": opset,
                 "exporter": "torch.onnx.export(dynamo=True), admap.deploy.onnx_export.optimize_graph",
                 "op_types": ops, "custom_op_libraries": [], "metadata_props": [BINDING_KEY],
                 "geometry_op_types": geometry_ops},
        "torchscript": {"file": TS_FILE, "method": "torch.jit.trace", "extra_files": [TS_BINDING_FILE]},
        "triton": {"file": TRITON_CONFIG, "backend": "onnxruntime", "max_batch_size": 0, "model_name": name},
        "parity": {"tolerance": PARITY_TOL, "reference": "eager PyTorch (admap.deploy.torch_runtime.EagerBackend)",
                   "gated": True, "trace_points": trace_points if cfg.fusion else None, "frames": figures},
        "stripped": {"params_deploy": n_params, "params_training_structure": n_full,
                     "removed": [r for r in removed if not r.get("kept")],
                     "kept": [r for r in removed if r.get("kept")],
                     "removed_params_built": n_full - n_params,
                     "removed_params_listed": removed_params(removed),
                     "official_inference_parity": {
                         "tolerance": PARITY_TOL,
                         "reference": "the unstripped model in eval mode as the official test code runs "
                                      "it (forward_full: every MPN map and stack, all queries, aux heads; "
                                      "final one-to-one outputs decoded), admap.deploy.strip.OfficialInference",
                         "frames": official},
                     **({"one2many_drop_effect": drop_effect} if drop_effect is not None else {})},
        "params": n_params, "gflops": round(flops / 1e9, 3),
        "gflops_counted_on": "the eager deploy forward of the first parity frame (torch's FLOP counter)",
        "export": {"timings": timings, "peak_rss_mb": round(peak_rss_mb(), 1)},
        "versions": {"admap": admap.__version__, "torch": torch.__version__, "onnx": onnx.__version__,
                     "onnxruntime": onnxruntime.__version__, "numpy": np.__version__,
                     "python": platform.python_version()},
    }
    if report is not None:
        manifest["checkpoint_report"] = report.summary()
    if openvino_available():
        import openvino

        manifest["versions"]["openvino"] = openvino.__version__
    return write_manifest(out, manifest, [ONNX_FILE, ONNX_DATA_FILE, GEOMETRY_FILE, TS_FILE, TRITON_CONFIG],
                          f"admap_{cfg.name}".replace("-", "_"))


def worst_parity_error(manifest: dict) -> float:
    """The largest gated error (``cls_logits`` / ``pts_norm``) over the manifest's parity frames."""
    return max((v for row in manifest["parity"]["frames"] for k, v in row.items() if k.endswith("max_abs_err")
                and ("cls_logits" in k or "pts_norm" in k)), default=0.0)
