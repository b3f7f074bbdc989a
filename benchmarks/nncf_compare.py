"""OpenVINO int8: NNCF post-training quantization next to the shipped QDQ graph (an optional
comparison; CI does not run it, and nncf is not a dependency of the project).

    pip install --no-deps --target /tmp/nncf_site nncf ninja psutil pydot safetensors \\
        scikit-learn joblib threadpoolctl tabulate          # nncf beside the venv, not in it
    python export/to_onnx.py admap/assets/demo_fusion.pth --out /tmp/nncf_cmp/demo --precision int8
    PYTHONPATH=/tmp/nncf_site:. python benchmarks/nncf_compare.py --model /tmp/nncf_cmp/demo \\
        [--out /tmp/nncf_cmp/nncf] [--variants default,scoped-overflow,...] \\
        [--threads 2] [--rounds 10 --warmup 2] [--seed 1000 --count 40] [--json REPORT.json] \\
        [--no-eval] [--reuse]

What it compares, all on OpenVINO's CPU plugin with OpenVinoBackend's config (threads, one
stream, latency hint, f32 inference precision):

* ``openvino``: the fp32 graph ``DIR/1/model.onnx`` (the baseline);
* ``openvino-int8``: what ships, the ONNX Runtime QDQ graph of ``DIR_int8``
  (``admap.deploy.quantize``: quantize_static, MinMax, int8 per-channel weights, uint8
  asymmetric activations, the weighted nodes of QUANTIZED_STAGES only);
* ``nncf-<variant>``: ``nncf.quantize`` on ``openvino.Core().read_model(DIR/1/model.onnx)``
  with the same 8 calibration frames (``calibration_frames(cfg, 8)`` plus the LSS cell plan of
  the geometry planner), saved as IR under ``--out``. Variants:

  - ``default``: NNCF's defaults (it picks what to quantize; performance preset, activation
    ranges the mean of the per-frame min / max, fast bias correction, overflow fix on the
    first layer only);
  - ``scoped``: only the Conv / MatMul nodes the QDQ graph quantizes (every other op in the
    ignored scope), NNCF's defaults otherwise;
  - ``scoped-mixed``: that, with the MIXED preset (asymmetric activations, as ours);
  - ``scoped-minmax``: that, with activation ranges the min / max over all frames (ours);
  - ``scoped-overflow``: ``scoped-mixed`` with the overflow fix in every layer where the CPU
    has no VNNI (half-range, 7-bit weights: our ``reduce_range``);
  - ``scoped-ours`` / ``default-ours``: our settings throughout (MIXED, min / max ranges, no
    bias correction, the overflow fix everywhere without VNNI) in our scope / NNCF's scope.

Each quantization (ours and NNCF's) runs in a fresh child process that first loads the
calibration frames: its time is the quantize call alone, its RSS the process's peak and the
resident set just before the call. Accuracy: chamfer mAP of ``admap.evaluation.evaluate_source``
on the synthetic held-out frames (seed 1000, 40 frames), the NNCF models registered as extra
backends of the same runner. Speed: the backends' ``run`` on one fixed frame (the first
evaluation frame), interleaved rounds in rotated order after warm-ups; medians, spread and
the per-round ratios to fp32 and to the shipped int8.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

_OFF = {"scope": False, "mixed": False, "minmax": False, "no_bias_correction": False, "overflow_fix": False}
_OURS = {"mixed": True, "minmax": True, "no_bias_correction": True, "overflow_fix": True}
# variant -> settings (see the module docstring); NNCF's defaults where a setting is False
VARIANTS = {
    "default": _OFF,
    "default-ours": {**_OFF, **_OURS},
    "scoped": {**_OFF, "scope": True},
    "scoped-mixed": {**_OFF, "scope": True, "mixed": True},
    "scoped-minmax": {**_OFF, "scope": True, "mixed": True, "minmax": True},
    "scoped-overflow": {**_OFF, "scope": True, "mixed": True, "overflow_fix": True},
    "scoped-ours": {**_OFF, "scope": True, **_OURS},
}
CALIBRATION_COUNT = 8


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _calibration(md, threads):
    """The shipped quantizer's calibration frames, each with its LSS cell plan."""
    from admap.config.presets import ADMapConfig
    from admap.deploy.geometry import graph_feeds
    from admap.deploy.quantize import calibration_frames
    from admap.deploy.runtime import geometry_planner

    cfg = ADMapConfig.from_dict(md.manifest["config"])
    frames, _ = calibration_frames(cfg, CALIBRATION_COUNT)
    planner = geometry_planner(md, threads)
    return [graph_feeds(planner, f) for f in frames], planner


def _child_ort(md, out: Path, threads) -> dict:
    """The shipped quantization (quantize_into's quantize_onnx call) into ``out``."""
    import onnx

    from admap.deploy.quantize import FrameReader, quantizable_nodes, quantize_onnx, reduce_range_needed

    nodes = [n for v in quantizable_nodes(onnx.load(str(md.file("onnx")), load_external_data=False)).values()
             for n in v]
    frames, _ = _calibration(md, threads)
    names = md.graph_input_names
    rss0 = _rss_mb()
    t = time.perf_counter()
    quantize_onnx(md.file("onnx"), out / "model.onnx", FrameReader(frames, names), nodes, reduce_range_needed())
    return {"time_s": time.perf_counter() - t, "rss_before_mb": rss0, "nodes": len(nodes),
            "reduce_range": reduce_range_needed()}


def _scope(md, ov_model):
    """ignored_scope of the ``scoped`` variants: every op but the Conv / MatMul nodes the QDQ
    graph quantizes (OpenVINO names them after the ONNX node, plus ``/WithoutBiases``)."""
    import nncf
    import onnx

    from admap.deploy.quantize import quantizable_nodes

    picked = {n for v in quantizable_nodes(onnx.load(str(md.file("onnx")), load_external_data=False)).values()
              for n in v}
    keep_types = {"Convolution", "GroupConvolution", "MatMul"}
    ops = ov_model.get_ordered_ops()
    kept = [o for o in ops if o.get_type_name() in keep_types and o.get_friendly_name().split("/")[0] in picked]
    found = {o.get_friendly_name().split("/")[0] for o in kept}
    if found != picked:
        raise SystemExit(f"{len(picked - found)} quantized ONNX nodes not found in the OpenVINO model: "
                         f"{sorted(picked - found)[:5]}")
    kept_names = {o.get_friendly_name() for o in kept}
    names = [o.get_friendly_name() for o in ops if o.get_type_name() in keep_types
             and o.get_friendly_name() not in kept_names]
    types = sorted({o.get_type_name() for o in ops} - keep_types - {"Parameter", "Result", "Constant"})
    return nncf.IgnoredScope(names=names, types=types, validate=False), len(kept)


def _nncf_kwargs(md, variant: str, model) -> tuple[dict, int | None]:
    """nncf.quantize keyword arguments of ``variant`` (:data:`VARIANTS`) and the number of
    nodes its scope keeps (None: NNCF's own choice)."""
    import nncf
    from nncf.quantization.range_estimator import RangeEstimatorParametersSet

    from admap.deploy.quantize import reduce_range_needed

    settings = VARIANTS[variant]
    kwargs, advanced, selected = {}, {}, None
    if settings["scope"]:
        kwargs["ignored_scope"], selected = _scope(md, model)
    if settings["mixed"]:
        kwargs["preset"] = nncf.QuantizationPreset.MIXED
    if settings["minmax"]:
        advanced["activations_range_estimator_params"] = RangeEstimatorParametersSet.MINMAX
    if settings["no_bias_correction"]:
        advanced["disable_bias_correction"] = True
    if settings["overflow_fix"]:
        # half-range (7-bit) weights in every layer where the CPU has no VNNI, as reduce_range in ours
        advanced["overflow_fix"] = nncf.OverflowFix.ENABLE if reduce_range_needed() else nncf.OverflowFix.DISABLE
    if advanced:
        kwargs["advanced_parameters"] = nncf.AdvancedQuantizationParameters(**advanced)
    return kwargs, selected


def _child_nncf(md, variant: str, out: Path, threads) -> dict:
    """nncf.quantize of the fp32 graph as OpenVINO reads it; the IR saved to ``out/model.xml``."""
    import nncf
    import openvino as ov

    frames, _ = _calibration(md, threads)
    model = ov.Core().read_model(str(md.file("onnx")))
    kwargs, selected = _nncf_kwargs(md, variant, model)
    rss0 = _rss_mb()
    t = time.perf_counter()
    q = nncf.quantize(model, nncf.Dataset(frames), subset_size=len(frames), **kwargs)
    took = time.perf_counter() - t
    ov.save_model(q, str(out / "model.xml"), compress_to_fp16=False)
    return {"time_s": took, "rss_before_mb": rss0, "nncf": nncf.__version__, "selected_nodes": selected,
            "settings": VARIANTS[variant]}


def _child(args) -> int:
    from admap.deploy.memory import peak_rss_mb
    from admap.deploy.runtime import ModelDir

    md = ModelDir.open(args.model)
    out = Path(args.child_out)
    out.mkdir(parents=True, exist_ok=True)
    row = _child_ort(md, out, args.threads) if args.child == "ort" else _child_nncf(md, args.child, out, args.threads)
    row["peak_rss_mb"] = peak_rss_mb()
    print("RESULT " + json.dumps(row), flush=True)
    return 0


def _run_child(args, which: str, out: Path) -> dict:
    cmd = [sys.executable, __file__, "--model", str(args.model), "--child", which, "--child-out", str(out)]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    print("$", " ".join(cmd), flush=True)
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-4000:])
        raise SystemExit(f"quantization child {which} failed ({proc.returncode})")
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return dict(json.loads(line[7:]), process_s=time.perf_counter() - t)


def _int8_layers(backend) -> dict:
    """Runtime layer counts by precision of the compiled model's convolutions and matmuls."""
    counts: dict[str, int] = {}
    for op in backend.compiled.get_runtime_model().get_ordered_ops():
        info = op.get_rt_info()
        kind = info["layerType"].astype(str) if "layerType" in info else op.get_type_name()
        if kind in ("Convolution", "GroupConvolution", "Deconvolution", "FullyConnected", "MatMul"):
            prec = info["runtimePrecision"].astype(str) if "runtimePrecision" in info else "?"
            counts[f"{kind}:{prec}"] = counts.get(f"{kind}:{prec}", 0) + 1
    return dict(sorted(counts.items()))


def _fake_quantize(path) -> int:
    import openvino as ov

    return sum(o.get_type_name() == "FakeQuantize" for o in ov.Core().read_model(str(path)).get_ordered_ops())


def _spread(ms: list[float]) -> dict:
    s = sorted(ms)
    return {"median_ms": statistics.median(s), "min_ms": s[0], "max_ms": s[-1],
            "iqr_ms": (s[(3 * len(s)) // 4] - s[len(s) // 4]) if len(s) > 3 else None, "n": len(s)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, type=Path, help="fp32 model directory exported with --precision int8")
    ap.add_argument("--out", type=Path, default=Path("/tmp/nncf_cmp/nncf"), help="where the NNCF IRs go")
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help=f"NNCF variants, of {','.join(VARIANTS)} (default: all)")
    ap.add_argument("--threads", type=int, default=2, help="inference threads (default 2)")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1000, help="synthetic evaluation seed (default 1000)")
    ap.add_argument("--count", type=int, default=40, help="synthetic evaluation frames (default 40)")
    ap.add_argument("--no-eval", action="store_true", help="skip the mAP evaluation")
    ap.add_argument("--reuse", action="store_true", help="reuse the NNCF IRs already under --out (no quantization)")
    ap.add_argument("--json", type=Path, help="write the report here")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--child-out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _child(args)
    variants = [v for v in args.variants.split(",") if v]
    if set(variants) - set(VARIANTS):
        ap.error(f"unknown variants {sorted(set(variants) - set(VARIANTS))}")

    from admap.benchmarks.common import vector_extensions
    from admap.deploy.runtime import BACKENDS, ModelDir, OpenVinoBackend, geometry_planner, int8_variant

    md = ModelDir.open(args.model)
    int8 = int8_variant(md)
    report: dict = {"vector_extensions": vector_extensions(), "threads": args.threads,
                    "cpu_count": os.cpu_count(), "quantization": {}, "map": {}, "latency": {}}
    print("vector extensions:", " ".join(report["vector_extensions"]), flush=True)

    # 1. quantization, each in a fresh process: ours (again, to time it alone) and NNCF's
    q = report["quantization"]
    irs = {f"nncf-{v}": args.out / v / "model.xml" for v in variants}
    if args.reuse:
        missing = [str(p) for p in irs.values() if not p.is_file()]
        if missing:
            ap.error(f"--reuse: no IR at {missing}")
    else:
        q["qdq (onnxruntime)"] = _run_child(args, "ort", args.out / "qdq")
        for v in variants:
            q[f"nncf-{v}"] = _run_child(args, v, args.out / v)
    for name, row in q.items():
        print(f"quantize {name}: {row['time_s']:.1f} s (process {row['process_s']:.1f} s), peak RSS "
              f"{row['peak_rss_mb']:.0f} MB (before the call {row['rss_before_mb']:.0f} MB)", flush=True)

    def nncf_backend(xml):
        return lambda model, threads=None, geometry_cache=True: OpenVinoBackend(
            xml, threads, geometry=geometry_planner(model, threads, geometry_cache))

    for name, xml in irs.items():
        BACKENDS[name] = nncf_backend(xml)   # this process only: the evaluation runner opens it by name
    names = ["openvino", "openvino-int8", *irs]

    # 2. accuracy: the evaluation runner of python -m admap.evaluate, per backend
    if not args.no_eval:
        from admap.evaluation.dataset_eval import evaluate_source
        from admap.evaluation.sources import synthetic_source

        for name in names:
            t = time.perf_counter()
            out = evaluate_source(md, synthetic_source(args.seed, args.count), backend=name, threads=args.threads,
                                  progress=False)
            r = out["report"]
            report["map"][name] = {"mAP": r["mAP"], "AP_class": r["AP_class"], "ACD": r["ACD"],
                                   "inference_ms_mean": out["speed"]["stage_ms"]["inference"],
                                   "eval_s": time.perf_counter() - t}
            print(f"mAP {name}: {r['mAP']:.4f}", flush=True)
        base = report["map"]["openvino"]["mAP"]
        for name in names:
            report["map"][name]["drop_vs_fp32"] = base - report["map"][name]["mAP"]

    # 3. speed: one fixed frame, interleaved rounds in rotated order
    from admap.config.presets import ADMapConfig
    from admap.deploy.frame_inputs import frame_inputs
    from admap.evaluation.sources import synthetic_ids, synthetic_source

    cfg = ADMapConfig.from_dict(md.manifest["config"])
    src = synthetic_source(args.seed, 1)
    inputs = frame_inputs(src.load(synthetic_ids(args.seed, 1)[0]), cfg).arrays
    backends = {n: BACKENDS[n](md, args.threads) for n in names}
    report["runtime_layers"] = {n: _int8_layers(b) for n, b in backends.items()}
    samples: dict[str, list[float]] = {n: [] for n in names}
    for r in range(args.warmup + args.rounds):
        order = names[r % len(names):] + names[:r % len(names)]
        for n in order:
            t = time.perf_counter()
            backends[n].run(inputs)
            if r >= args.warmup:
                samples[n].append((time.perf_counter() - t) * 1e3)
    lat = report["latency"]
    for n in names:
        lat[n] = _spread(samples[n])
    for n in names:
        lat[n]["ratio_to_fp32_median_of_rounds"] = statistics.median(
            a / b for a, b in zip(samples[n], samples["openvino"]))
        lat[n]["ratio_to_qdq_median_of_rounds"] = statistics.median(
            a / b for a, b in zip(samples[n], samples["openvino-int8"]))
        lat[n]["ratio_to_fp32_of_medians"] = lat[n]["median_ms"] / lat["openvino"]["median_ms"]
    print(f"\nlatency, {args.rounds} interleaved rounds after {args.warmup} warm-ups, {args.threads} threads "
          f"(vector extensions: {' '.join(report['vector_extensions'])})")
    report["fake_quantize"] = {"openvino-int8": _fake_quantize(int8.file("onnx")),
                               **{n: _fake_quantize(p) for n, p in irs.items()}}
    print("FakeQuantize ops as OpenVINO reads each int8 model:",
          ", ".join(f"{n} {c}" for n, c in report["fake_quantize"].items()))
    print(f"{'backend':<20} {'median ms':>10} {'min':>8} {'max':>8} {'IQR':>7} {'x fp32':>7} {'x qdq':>7}   mAP")
    for n in names:
        s, m = lat[n], report["map"].get(n, {})
        print(f"{n:<20} {s['median_ms']:>10.1f} {s['min_ms']:>8.1f} {s['max_ms']:>8.1f} {s['iqr_ms'] or 0:>7.1f} "
              f"{s['ratio_to_fp32_median_of_rounds']:>7.3f} {s['ratio_to_qdq_median_of_rounds']:>7.3f}   "
              + (f"{m['mAP']:.4f} (drop {m['drop_vs_fp32']:+.4f})" if m else "-"))
    for n, layers in report["runtime_layers"].items():
        print(f"runtime layers {n}: {layers}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
