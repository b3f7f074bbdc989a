"""Turn an ADMap/MapTR checkpoint into a deployable model directory.

    python export/to_onnx.py CKPT [--config NAME|FILE] [--out DIR] [--opset N]
    python export/to_onnx.py --init random --seed 0 --config nuscenes_fusion --out DIR

The directory holds one standard-op ONNX graph from sensor inputs to decoded map elements
(``1/model.onnx``, voxelization and sparse encoder included, dynamic point count), a
TorchScript module (``model.ts``, runs with only torch installed), ``manifest.json``
(inputs, preprocessing, parity figures, hashes, what was stripped) and a Triton
``config.pbtxt`` (the directory is a Triton model-repository entry for its onnxruntime
backend). The export fails with a non-zero exit when PyTorch, TorchScript and ONNX Runtime
disagree beyond 1e-4 on ``cls_logits`` / ``pts_norm`` or on any label.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
import warnings
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch

import admap
from admap.modeling.checkpoint import CheckpointError, load_model
from admap.config.presets import PRESETS, ADMapConfig, get_config
from admap.deploy.strip import DeployModule, count_flops, strip_for_deploy
from admap.deploy.specs import input_specs, output_specs
from admap.config.official import UnsupportedConfigError, config_from_official
from admap.deploy.runtime import sha256_file

PARITY_TOL = 1e-4
ONNX_FILE = "1/model.onnx"
TS_FILE = "model.ts"
MANIFEST = "manifest.json"
TRITON_CONFIG = "config.pbtxt"
STANDARD_DOMAINS = ("", "ai.onnx")


class ExportError(RuntimeError):
    """The export could not be made or did not prove equal to PyTorch."""


def _log(msg: str) -> None:
    print(f"[export {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def resolve_config(config: str | None) -> ADMapConfig | None:
    if config is None:
        return None
    if config in PRESETS:
        return PRESETS[config]
    if Path(config).exists():
        return config_from_official(Path(config))
    raise ExportError(f"--config {config!r}: neither a preset ({', '.join(sorted(PRESETS))}) nor a file")


def load_for_export(checkpoint: str | None, config: str | None, init: str | None, seed: int):
    """(model in eval mode, load report or None, weights description)."""
    cfg = resolve_config(config)
    if init == "random":
        if checkpoint is not None:
            raise ExportError("give either a checkpoint or --init random, not both")
        cfg = cfg or PRESETS["nuscenes_fusion"]
        model = admap.build_model(cfg, seed=seed).eval()
        return model, None, {"init": "random", "seed": seed,
                             "note": "seeded random weights: the architecture, not a trained model"}
    if checkpoint is None:
        raise ExportError("no checkpoint given (pass CKPT, or --init random --seed S)")
    path = Path(checkpoint)
    if not path.is_file():
        raise ExportError(f"checkpoint not found: {path}")
    try:
        model, report = load_model(path, cfg)
    except (CheckpointError, UnsupportedConfigError, KeyError) as exc:
        raise ExportError(str(exc)) from None
    return model.eval(), report, {"checkpoint": path.name, "sha256": sha256_file(path)}


def parity_frames(cfg: ADMapConfig, counts: list[int], seed: int = 0) -> list[dict[str, torch.Tensor]]:
    """Realistic frames: synthetic scenes through the real preprocessing when available."""
    from admap.deploy.sample_inputs import sample_inputs

    frames = []
    for i, n in enumerate(counts):
        frame = None
        try:
            frame = synthetic_inputs(cfg, seed + i, n)
        except ImportError:
            pass
        frames.append(frame if frame is not None else sample_inputs(cfg, num_points=n or 30_000, seed=seed + i))
    return frames


def synthetic_inputs(cfg: ADMapConfig, seed: int, num_points: int) -> dict[str, torch.Tensor] | None:
    """Deploy inputs of one synthetic frame; its cloud resampled to ``num_points`` (0: kept whole)."""
    from admap.data import preprocess
    from admap.data.synthetic import generate_frame

    if cfg.num_cams != 6:
        return None
    frame = generate_frame(seed)
    arrays = preprocess(frame, cfg.camera_names, image_size=cfg.image_size, scale=cfg.image_scale,
                        mean=cfg.img_mean, std=cfg.img_std)
    out = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items() if k != "points"}
    if cfg.fusion:
        pts = arrays["points"][:, :cfg.lidar_in_channels]
        num_points = num_points or len(pts)
        rng = np.random.default_rng(seed)
        idx = rng.choice(len(pts), size=num_points, replace=len(pts) < num_points)
        out["points"] = torch.from_numpy(np.ascontiguousarray(pts[np.sort(idx)], dtype=np.float32))
    return out


def _args(wrapper: DeployModule, inputs: dict[str, torch.Tensor]) -> tuple:
    return tuple(inputs[k] for k in wrapper.input_names)


def export_onnx(wrapper: DeployModule, example: dict, path: Path, opset: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    dynamic = {k: None for k in wrapper.input_names}
    if "points" in dynamic:
        dynamic["points"] = {0: torch.export.Dim("num_points", min=2, max=4_000_000)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(wrapper, _args(wrapper, example), str(path), dynamo=True, opset_version=opset,
                          input_names=wrapper.input_names, output_names=wrapper.output_names,
                          dynamic_shapes=dynamic, optimize=True, external_data=False, verbose=False)


def export_torchscript(wrapper: DeployModule, example: dict, path: Path) -> None:
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(wrapper, _args(wrapper, example), check_trace=False, strict=False)
    traced.save(str(path))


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


def check_parity(wrapper: DeployModule, onnx_path: Path, ts_path: Path, frames: list[dict]) -> list[dict]:
    """Eager vs TorchScript vs ONNX Runtime on each frame; raises ExportError on a mismatch."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
    ts = torch.jit.load(str(ts_path))
    figures, failures = [], []
    for frame in frames:
        args = _args(wrapper, frame)
        with torch.no_grad():
            ref = dict(zip(wrapper.output_names, wrapper(*args)))
            got_ts = dict(zip(wrapper.output_names, ts(*args)))
        got_ort = dict(zip(wrapper.output_names, sess.run(None, {k: v.numpy() for k, v in zip(wrapper.input_names, args)})))
        row = {"num_points": int(frame["points"].shape[0]) if "points" in frame else None}
        for backend, got in (("torchscript", got_ts), ("onnxruntime", got_ort)):
            for name in ("cls_logits", "pts_norm", "scores", "pts"):
                g = np.asarray(got[name], dtype=np.float64)
                err = float(np.abs(ref[name].numpy().astype(np.float64) - g).max())
                row[f"{backend}.{name}.max_abs_err"] = err
                if name in ("cls_logits", "pts_norm") and not err <= PARITY_TOL:
                    failures.append(f"{backend} {name} max abs err {err:.3e} > {PARITY_TOL:g} "
                                    f"at {row['num_points']} points")
            same = bool(np.array_equal(ref["labels"].numpy(), np.asarray(got["labels"])))
            row[f"{backend}.labels_identical"] = same
            if not same:
                failures.append(f"{backend} labels differ at {row['num_points']} points")
        figures.append(row)
    if failures:
        raise ExportError("parity gate failed: " + "; ".join(failures))
    return figures


def triton_config(cfg: ADMapConfig, name: str) -> str:
    """Triton model configuration (text protobuf) for the onnxruntime backend."""
    def dims(shape):
        return ", ".join(str(d) if isinstance(d, int) else "-1" for d in shape)

    types = {"float32": "TYPE_FP32", "int64": "TYPE_INT64"}
    lines = [f'name: "{name}"', 'backend: "onnxruntime"', "max_batch_size: 0"]
    for kind, specs in (("input", input_specs(cfg)), ("output", output_specs(cfg))):
        lines.append(f"{kind} [")
        body = [f'  {{\n    name: "{s.name}"\n    data_type: {types[s.dtype]}\n    dims: [ {dims(s.shape)} ]\n  }}'
                for s in specs]
        lines.append(",\n".join(body))
        lines.append("]")
    lines += ["instance_group [", "  {", "    count: 1", "    kind: KIND_CPU", "  }", "]",
              'default_model_filename: "model.onnx"']
    return "\n".join(lines) + "\n"


def preprocessing_recipe(cfg: ADMapConfig) -> dict:
    h, w = cfg.image_size
    return {
        "camera_order": list(cfg.camera_names),
        "source_image_size_hw": list(cfg.source_image_size),
        "color": "RGB",
        "resize": {"scale": cfg.image_scale, "interpolation": "bilinear (cv2.INTER_LINEAR) on float32 pixels",
                   "size_rule": "(int(W * scale), int(H * scale))"},
        "normalize": {"mean": list(cfg.img_mean), "std": list(cfg.img_std), "order": "after resize",
                      "formula": "(pixel - mean) / std per RGB channel, float32",
                      "note": "the official pipeline normalises first; bilinear weights sum to 1, so the "
                              "two orders agree to float rounding (< 1e-6)"},
        "pad": {"to_hw": [h, w], "where": "bottom and right", "value": 0.0,
                "rule": "pad to the network size (a multiple of 32)"},
        "img_aug_matrix": "4x4 identity with [0,0] = [1,1] = the x/y resize factors actually applied; "
                          "no crop, so [:3,3] = 0",
        "camera_intrinsics": "K of the raw (unresized) image in the top-left 3x3 of a 4x4 identity",
        "points": f"float32 (N, {cfg.lidar_in_channels}) in the lidar frame, any N >= 2; points outside "
                  f"{list(cfg.lidar_range)} are ignored by the voxelizer" if cfg.fusion else None,
    }


def export_model(checkpoint: str | None = None, config: str | None = None, out: str | Path = "model",
                 opset: int = 18, init: str | None = None, seed: int = 0,
                 trace_points: int = 13_000, parity_points: tuple[int, ...] = (60_000, 0)) -> dict:
    """Export, prove parity and write the model directory; returns the manifest."""
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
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
        flops = count_flops(stripped, example)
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
    figures = check_parity(wrapper, out / ONNX_FILE, out / TS_FILE, frames)
    timings["parity_s"] = round(time.perf_counter() - t, 2)
    name = f"admap_{cfg.name}".replace("-", "_")
    (out / TRITON_CONFIG).write_text(triton_config(cfg, name))
    import onnx
    import onnxruntime

    files = {f: {"sha256": sha256_file(out / f), "bytes": (out / f).stat().st_size}
             for f in (ONNX_FILE, TS_FILE, TRITON_CONFIG)}
    n_params = sum(p.numel() for p in stripped.parameters())
    n_full = sum(p.numel() for p in model.parameters())
    timings["total_s"] = round(time.perf_counter() - t0, 2)
    manifest = {
        "format": "admap-model", "format_version": 1, "model_id": f"{name}-{files[ONNX_FILE]['sha256'][:12]}",
        "config_name": cfg.name, "config": cfg.to_dict(), "modality": cfg.modality,
        "class_names": list(cfg.class_names), "camera_names": list(cfg.camera_names),
        "inputs": [s.to_dict() for s in input_specs(cfg)], "outputs": [s.to_dict() for s in output_specs(cfg)],
        "preprocessing": preprocessing_recipe(cfg),
        "point_cloud_range": list(cfg.lidar_range) if cfg.fusion else None, "map_range": list(cfg.pc_range),
        "weights": weights,
        "onnx": {"file": ONNX_FILE, "opset": opset, "exporter": "torch.onnx.export(dynamo=True)",
                 "op_types": ops, "custom_op_libraries": []},
        "torchscript": {"file": TS_FILE, "method": "torch.jit.trace"},
        "triton": {"file": TRITON_CONFIG, "backend": "onnxruntime", "max_batch_size": 0},
        "files": files,
        "parity": {"tolerance": PARITY_TOL, "trace_points": trace_points if cfg.fusion else None, "frames": figures},
        "stripped": {"params_deploy": n_params, "params_training_structure": n_full,
                     "removed": removed, "removed_params_built": n_full - n_params},
        "params": n_params, "gflops": round(flops / 1e9, 3),
        "export": {"timings": timings, "peak_rss_mb": round(_peak_rss_mb(), 1)},
        "versions": {"admap": admap.__version__, "torch": torch.__version__, "onnx": onnx.__version__,
                     "onnxruntime": onnxruntime.__version__, "numpy": np.__version__,
                     "python": platform.python_version()},
    }
    if report is not None:
        manifest["checkpoint_report"] = report.summary()
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1))
    _log(f"done in {timings['total_s']} s, peak RSS {manifest['export']['peak_rss_mb']} MB -> {out}")
    return manifest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="export/to_onnx.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", nargs="?", help="official mmdet3d checkpoint or admap checkpoint (.pth)")
    ap.add_argument("--config", help="preset name (" + ", ".join(sorted(PRESETS)) + ") or an official config "
                    "file; default: the config embedded in the checkpoint (nuscenes_fusion with --init random)")
    ap.add_argument("--out", default="model", help="output model directory (default: ./model)")
    ap.add_argument("--opset", type=int, default=18, help="ONNX opset, >= 18 (default 18)")
    ap.add_argument("--init", choices=["random"], help="no checkpoint: seeded random weights (marked in the manifest)")
    ap.add_argument("--seed", type=int, default=0, help="seed for --init random and the parity frames")
    ap.add_argument("--trace-points", type=int, default=13_000, help="point count of the tracing frame")
    ap.add_argument("--parity-points", type=int, nargs="+", default=[60_000, 0],
                    help="point counts of the parity frames, 0 = the synthetic frame's whole cloud "
                         "(~260k points); must differ from --trace-points")
    args = ap.parse_args(argv)
    if args.opset < 18:
        print("error: --opset must be >= 18 (scatter reductions and the dynamo exporter need it)", file=sys.stderr)
        return 2
    try:
        m = export_model(args.checkpoint, args.config, args.out, args.opset, args.init, args.seed,
                         args.trace_points, tuple(args.parity_points))
    except ExportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    worst = max((v for row in m["parity"]["frames"] for k, v in row.items() if k.endswith("max_abs_err")
                 and ("cls_logits" in k or "pts_norm" in k)), default=0.0)
    print(json.dumps({"out": str(args.out), "model_id": m["model_id"], "params": m["params"],
                      "gflops": m["gflops"], "parity_worst_max_abs_err": worst,
                      "export": m["export"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
