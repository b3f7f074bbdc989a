"""Export library: a checkpoint (or seeded random weights) -> a deployable model directory.

The directory holds one standard-op ONNX graph from sensor inputs to decoded map elements
(``1/model.onnx``, voxelization and sparse encoder included, dynamic point count; its
weights in ``1/model.onnx.data``, so that ONNX Runtime holds them once), a
TorchScript module (``model.ts``, runs with only torch installed), ``manifest.json``
(inputs, preprocessing, parity figures, hashes, what was stripped) and a Triton
``config.pbtxt`` (the directory is a Triton model-repository entry for its onnxruntime
backend). :func:`export_model` fails with :class:`ExportError` when PyTorch, TorchScript
and ONNX Runtime disagree beyond :data:`PARITY_TOL` on ``cls_logits`` / ``pts_norm`` or on
any label; the check runs the runtime backends that the service runs.
``export/to_onnx.py`` is the command line over this module.
"""
from __future__ import annotations

import copy
import importlib.util
import json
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
from admap.deploy.frame_inputs import frame_inputs, resample_points
from admap.deploy.memory import peak_rss_mb
from admap.deploy.onnx_export import export_onnx_graph
from admap.deploy.runtime import (MANIFEST, ONNX_DATA_FILE, ONNX_FILE, TS_FILE, EagerBackend, OpenVinoBackend,
                                  OrtBackend, TorchScriptBackend, cpu_flags, sha256_file)
from admap.deploy.sample_inputs import sample_inputs
from admap.deploy.specs import input_specs, output_specs
from admap.deploy.strip import (DeployModule, count_flops, official_backend, one2many_drop_effect,
                                 removed_params, strip_for_deploy)
from admap.deploy.triton import CONFIG_FILE as TRITON_CONFIG
from admap.deploy.triton import triton_config
from admap.modeling.checkpoint import CheckpointError, load_model
from admap.modeling.model import build_model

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


def parity_frames(cfg: ADMapConfig, counts: list[int], seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Realistic deploy inputs: synthetic scenes through :func:`frame_inputs` (clouds resampled
    to ``counts``, 0 = the whole cloud), or the seeded sample rig where the synthetic scenes do
    not have the config's cameras."""
    from admap.data.synthetic import SYNTHETIC_CAMERAS, generate_frame

    frames = []
    for i, n in enumerate(counts):
        if set(cfg.camera_names) <= set(SYNTHETIC_CAMERAS):
            arrays = frame_inputs(generate_frame(seed + i), cfg).arrays
            if cfg.fusion and n:
                arrays = resample_points(arrays, n, seed + i)
        else:
            arrays = {k: v.numpy() for k, v in sample_inputs(cfg, num_points=n or 30_000, seed=seed + i).items()}
        frames.append(arrays)
    return frames


def _args(wrapper: DeployModule, inputs: dict[str, np.ndarray]) -> tuple:
    return tuple(torch.from_numpy(np.ascontiguousarray(inputs[k])) for k in wrapper.input_names)


def export_onnx(wrapper: DeployModule, example: dict, path: Path, opset: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    dynamic = {k: None for k in wrapper.input_names}
    if "points" in dynamic:
        dynamic["points"] = {0: torch.export.Dim("num_points", min=MIN_DEPLOY_POINTS, max=4_000_000)}
    export_onnx_graph(wrapper, _args(wrapper, example), path, opset=opset, input_names=wrapper.input_names,
                      output_names=wrapper.output_names, dynamic_shapes=dynamic, external_data=True)


def export_torchscript(wrapper: DeployModule, example: dict, path: Path) -> None:
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(wrapper, _args(wrapper, example), check_trace=False, strict=False)
    traced.save(str(path))


def graph_id(files: dict) -> str:
    """12 hex digits naming the graph and its weights (both files' hashes)."""
    import hashlib

    both = files[ONNX_FILE]["sha256"] + files[ONNX_DATA_FILE]["sha256"]
    return hashlib.sha256(both.encode()).hexdigest()[:12]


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
        self.backend, self._outputs = backend, {}

    def run(self, frame: dict) -> dict:
        key = id(frame)
        if key not in self._outputs:
            self._outputs[key] = (frame, self.backend.run(frame))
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


def export_model(checkpoint: str | Path | None = None, config=None, out: str | Path = "model",
                 opset: int = 18, init: str | None = None, seed: int = 0,
                 trace_points: int = 13_000, parity_points: tuple[int, ...] = (60_000, 0),
                 precision: str = "fp32", calibration: str | Path | None = None,
                 calibration_frames: int = 8) -> dict:
    """Export, prove parity and write the model directory; returns the manifest. With
    ``precision="int8"`` the quantized directory is written beside it (calibrated on
    ``calibration_frames`` synthetic frames or the frames under ``calibration``) and the
    fp32 manifest names it under ``variants``."""
    t0 = time.perf_counter()
    check_precision(precision)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if opset < 18:
        raise ExportError("opset must be >= 18 (scatter reductions and the dynamo exporter need it)")
    if trace_points in parity_points:
        raise ExportError("parity point counts must differ from the tracing point count")
    _log("loading model")
    model, report, weights = load_for_export(checkpoint, config, init, seed)
    cfg = model.cfg
    stripped, removed = strip_for_deploy(model, report)
    wrapper = DeployModule(stripped).eval()
    timings = {}
    example = parity_frames(cfg, [trace_points], seed=seed + 100)[0]
    with torch.no_grad():
        flops = count_flops(stripped, {k: torch.from_numpy(v) for k, v in example.items()})
    _log(f"ONNX export (dynamo, opset {opset})")
    t = time.perf_counter()
    export_onnx(wrapper, example, out / ONNX_FILE, opset)
    timings["onnx_export_s"] = round(time.perf_counter() - t, 2)
    _log("TorchScript trace")
    t = time.perf_counter()
    export_torchscript(wrapper, example, out / TS_FILE)
    timings["torchscript_s"] = round(time.perf_counter() - t, 2)
    ops, domains = onnx_op_types(out / ONNX_FILE)
    if domains:
        raise ExportError(f"graph uses non-standard op domains {domains}")
    _log(f"parity gate on frames with {list(parity_points) if cfg.fusion else [None]} points (0 = whole cloud)")
    t = time.perf_counter()
    frames = parity_frames(cfg, list(parity_points) if cfg.fusion else [trace_points], seed=seed + 200)
    if cfg.fusion and any(int(f["points"].shape[0]) == trace_points for f in frames):
        raise ExportError("a parity frame has the tracing point count; choose other --parity-points")
    reference = Recorded(EagerBackend(copy.deepcopy(stripped)))
    backends = {"torchscript": Recorded(TorchScriptBackend(out / TS_FILE, None, wrapper.input_names,
                                                           wrapper.output_names)),
                "onnxruntime": Recorded(OrtBackend(out / ONNX_FILE))}
    if openvino_available():
        backends["openvino"] = Recorded(OpenVinoBackend(out / ONNX_FILE))
    figures = check_parity(reference, backends, frames)
    timings["parity_s"] = round(time.perf_counter() - t, 2)
    _log("stripped model and exported graph against the official inference of the full model")
    t = time.perf_counter()
    try:
        # the first (smaller) parity frame: the full training structure runs every stack
        official = check_parity(official_backend(model), {"torch_stripped": reference, **backends}, frames[:1])
    except ExportError as exc:
        raise ExportError(f"stripping changed the official inference: {exc}") from None
    drop_effect = one2many_drop_effect(model, frames)
    timings["official_parity_s"] = round(time.perf_counter() - t, 2)
    (out / TRITON_CONFIG).write_text(triton_config(cfg, out.resolve().name))
    import onnx
    import onnxruntime

    files = {f: {"sha256": sha256_file(out / f), "bytes": (out / f).stat().st_size}
             for f in (ONNX_FILE, ONNX_DATA_FILE, TS_FILE, TRITON_CONFIG)}
    n_params = sum(p.numel() for p in stripped.parameters())
    n_full = sum(p.numel() for p in model.parameters())
    timings["total_s"] = round(time.perf_counter() - t0, 2)
    model_name = f"admap_{cfg.name}".replace("-", "_")
    manifest = {
        "format": "admap-model", "format_version": 1, "model_id": f"{model_name}-{graph_id(files)}",
        "config_name": cfg.name, "config": cfg.to_dict(), "modality": cfg.modality,
        "class_names": list(cfg.class_names), "camera_names": list(cfg.camera_names),
        "inputs": [s.to_dict() for s in input_specs(cfg)], "outputs": [s.to_dict() for s in output_specs(cfg)],
        "preprocessing": preprocessing_recipe(cfg),
        "point_cloud_range": list(cfg.lidar_range) if cfg.fusion else None, "map_range": list(cfg.pc_range),
        "weights": weights,
        "onnx": {"file": ONNX_FILE, "external_data": ONNX_DATA_FILE, "opset": opset,
                 "exporter": "torch.onnx.export(dynamo=True), admap.deploy.onnx_export.optimize_graph",
                 "op_types": ops, "custom_op_libraries": []},
        "torchscript": {"file": TS_FILE, "method": "torch.jit.trace"},
        "triton": {"file": TRITON_CONFIG, "backend": "onnxruntime", "max_batch_size": 0,
                   "model_name": out.resolve().name},
        "files": files,
        "parity": {"tolerance": PARITY_TOL, "reference": "eager PyTorch (admap.deploy.runtime.EagerBackend)",
                   "trace_points": trace_points if cfg.fusion else None, "frames": figures},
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
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1))
    _log(f"done in {timings['total_s']} s, peak RSS {manifest['export']['peak_rss_mb']} MB -> {out}")
    if precision == "int8":
        from admap.deploy.quantize import QuantizeError, quantize_model_dir, worst_drift

        del reference, backends, figures, official
        try:
            q = quantize_model_dir(out, calibration=calibration, calibration_frames_count=calibration_frames,
                                   log=_log)
        except QuantizeError as exc:
            raise ExportError(f"int8: {exc}") from None
        qdir = out.with_name(out.name + "_int8")
        manifest["variants"] = {"int8": {"dir": f"../{qdir.name}", "model_id": q["model_id"],
                                         "drift": worst_drift(q)}}
        (out / MANIFEST).write_text(json.dumps(manifest, indent=1))
    return manifest


def worst_parity_error(manifest: dict) -> float:
    """The largest gated error (``cls_logits`` / ``pts_norm``) over the manifest's parity frames."""
    return max((v for row in manifest["parity"]["frames"] for k, v in row.items() if k.endswith("max_abs_err")
                and ("cls_logits" in k or "pts_norm" in k)), default=0.0)
