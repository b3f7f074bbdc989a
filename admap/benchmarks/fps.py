"""Batch-size-1 FPS harness: backends side by side, interleaved, in one process.

    python benchmarks/fps.py [--model DIR | --config NAME] [--backends torch,ts,ort,official]
                             [--warmup W] [--iters N] [--threads T] [--json OUT] [--plot OUT.png] [--quick]
    python benchmarks/fps.py --model DIR --backends ort,ort-int8,openvino [--int8-model DIR_int8]

Method (printed with the results):
- one fixed realistic frame (a synthetic scene: six 1600x900 images, a 10-sweep lidar cloud);
- W untimed warm-up runs, then N timed runs per backend, backends interleaved round-robin so
  that machine drift hits all of them alike; the same thread count for every backend;
- "model" latency = the model call alone (voxelization and decoding are inside the graph);
  "end-to-end" = preprocessing of the raw frame + model + conversion to map elements;
  nothing is skipped or double counted: exactly N samples per backend;
- peak RSS per backend is measured in a fresh process that loads only that backend and runs
  the frame twice (the shared process holds every backend at once); the ONNX Runtime and
  OpenVINO processes do not load torch, as the service that runs them does not;
- the stage breakdown times the PyTorch eager deploy model with module hooks and counts each
  stage's FLOPs with torch's FLOP counter; the machine's fp32 GEMM rate is measured with a
  large matmul in the same run, and floor = total GFLOP / GEMM rate;
- the ONNX Runtime and OpenVINO backends get a stage table of their own from their runtime's
  profiler, on a separate session / compiled model (same settings and threads, profiling on):
  ONNX Runtime's per-node profile, OpenVINO's per-layer counters; runs after the first, each
  node or layer summed per stage by the module its ONNX node was exported from (by its name,
  the names of what it was made from, else its neighbours in the graph the runtime ran);
  "head+decode (rest)" is the head's own nodes, "unmapped nodes" the executed ones tied to no
  stage, "unattributed" the run time no node accounts for; the attributed share is the named
  stages' part of the run (admap.benchmarks.runtime_stages).
Backends: torch (eager, stripped deploy model), ts (exported TorchScript), ort (ONNX Runtime
CPU, all graph optimisations, no busy-waiting between runs, which would take the cores from the
backend timed next), ort-int8 (the same on the statically quantized graph of DIR_int8, from
export/to_onnx.py --precision int8), openvino (OpenVINO CPU plugin, fp32, on the same ONNX
graph), openvino-int8 (OpenVINO on the int8 QDQ graph of DIR_int8), official (full training
structure in eval mode, all decoder stacks run as the research code does at inference).
No ort-bf16: ONNX Runtime's CPU provider has no bf16 Conv / MatMul kernels.
The runtime backends keep the LSS cell plan per calibration (the frame's calibration is fixed,
so every timed run reuses it); ``--geometry-cache both`` adds a ``<backend>:nocache`` column
per runtime backend that makes the plan (geometry graph + planning) in every run, and each
runtime backend reports the time one plan takes.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

import admap
from admap.benchmarks.common import gemm_gflops, machine, summarize, vector_extensions
from admap.benchmarks.rss_probe import RUNTIME_BACKENDS, open_runtime
from admap.benchmarks.runtime_stages import (
    ATTRIBUTED_SHARE_TARGET,
    NOT_STAGES,
    PROFILED_BACKENDS,
    runtime_stage_breakdown,
)
from admap.config.resolve import resolve_config
from admap.deploy.elements import elements_for
from admap.deploy.frame_inputs import frame_inputs
from admap.deploy.memory import peak_rss_mb, rss_mb
from admap.deploy.runtime import MANIFEST, ModelDir, ModelDirError
from admap.deploy.strip import strip_for_deploy
from admap.deploy.torch_runtime import EagerBackend, OfficialBackend
from admap.modeling.stages import StageMeter, stage_flops

BACKEND_NAMES = ("torch", "ts", "ort", "ort-int8", "openvino", "openvino-int8", "official")
INT8_BACKENDS = ("ort-int8", "openvino-int8")      # run the int8 directory
NOCACHE = ":nocache"  # suffix of a runtime backend that makes the LSS plan every run
ONNX_BACKENDS = ("ort", "ort-int8", "openvino", "openvino-int8")  # those that take the plan (model.ts does not)


def base_backend(name: str) -> str:
    return name.removesuffix(NOCACHE)


class RssSampler:
    """Samples RSS every few ms and attributes the maximum to the active backend."""

    def __init__(self):
        self.active: str | None = None
        self.peak: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.wait(0.005):
            if self.active is not None:
                self.peak[self.active] = max(self.peak.get(self.active, 0.0), rss_mb())

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def synthetic_frame(seed: int):
    """The fixed realistic frame of a run: one synthetic scene (six 1600x900 images, a 10-sweep cloud)."""
    from admap.data.synthetic import generate_frame

    return generate_frame(seed)


def make_runner(backend: str, md: ModelDir, model, stripped, names, threads: int, int8: ModelDir | None = None):
    if backend == "torch":
        return EagerBackend(stripped, threads)
    if backend == "official":
        return OfficialBackend(model)
    base = base_backend(backend)
    return open_runtime(base, int8 if base in INT8_BACKENDS else md, threads,
                        geometry_cache=not backend.endswith(NOCACHE))


def int8_dir(md: ModelDir, given: str | None) -> ModelDir | None:
    """The int8 directory of a run: ``--int8-model``, else the one the fp32 manifest names,
    else ``<DIR>_int8`` beside it; None where there is none."""
    if given:
        return ModelDir.open(given)
    rel = md.manifest.get("variants", {}).get("int8", {}).get("dir")
    for cand in ([md.path / rel] if rel else []) + [md.path.with_name(md.path.name + "_int8")]:
        if (cand / MANIFEST).is_file():
            return ModelDir.open(cand)
    return None


def rss_probe(backend: str, model_dir: Path, threads: int, inputs_npz: Path,
              int8: ModelDir | None = None) -> float | None:
    """Peak RSS of a fresh process that loads only this backend and runs the frame twice: the
    runtime backends through :mod:`admap.benchmarks.rss_probe` (no torch where the backend
    needs none), the eager ones through this module (they build the model)."""
    if backend in RUNTIME_BACKENDS:
        model = int8.path if backend in INT8_BACKENDS else model_dir
        cmd = [sys.executable, "-m", "admap.benchmarks.rss_probe", "--backend", backend, "--model", str(model),
               "--inputs", str(inputs_npz), "--threads", str(threads)]
    else:
        cmd = [sys.executable, "-m", "admap.benchmarks.fps", "--model", str(model_dir), "--backends", backend,
               "--probe", backend, "--probe-inputs", str(inputs_npz), "--threads", str(threads)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    for line in reversed(res.stdout.splitlines()):
        if line.startswith("{"):
            return json.loads(line)["peak_rss_mb"]
    print(f"warning: RSS probe for {backend} failed: {res.stderr[-500:]}", file=sys.stderr)
    return None


def stage_breakdown(model, inputs: dict, iters: int) -> list[dict]:
    """Per-stage ms and GFLOP (torch FLOP counter) of the eager deploy model, by the one stage
    table (:mod:`admap.modeling.stages`); the first run is a warm-up."""
    args = {k: torch.from_numpy(v) for k, v in inputs.items()}
    with torch.inference_mode(), StageMeter(model, time.perf_counter) as meter:
        model.forward_deploy(**args)
        runs = [meter.measure(lambda: model.forward_deploy(**args)) for _ in range(iters)]
    with torch.inference_mode():
        flops = stage_flops(model, args)
    rows = []
    for stage in meter.stages:
        ms = sum(r[stage] for r in runs) / iters * 1e3
        gf = flops[stage] / 1e9
        rows.append({"stage": stage, "ms": ms, "gflop": gf, "gflops_per_s": gf / (ms / 1e3) if ms > 0 else 0.0})
    return rows


def main(argv=None, prog: str = "benchmarks/fps.py") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", help="exported model directory (from export/to_onnx.py)")
    ap.add_argument("--config", default=None, help="preset to export with random weights (default nuscenes_fusion)")
    ap.add_argument("--backends", default="torch,ts,ort,official",
                    help="comma-separated, of " + ", ".join(BACKEND_NAMES))
    ap.add_argument("--int8-model",
                    help="int8 directory for ort-int8 / openvino-int8 (default: the one beside --model)")
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--iters", type=int, default=None)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json", help="write every figure as JSON here")
    ap.add_argument("--plot", help="write latency distributions and the stage breakdown as PNG")
    ap.add_argument("--quick", action="store_true", help="tiny_fusion, few iterations (smoke test)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-rss-probe", action="store_true",
                    help="skip the per-backend peak-RSS probes (one fresh process per backend)")
    ap.add_argument("--no-eager-stages", action="store_true",
                    help="skip the PyTorch eager stage breakdown (the runtime stage tables still run)")
    ap.add_argument("--geometry-cache", choices=("on", "both"), default="on",
                    help="both: also time every runtime backend making the LSS plan in every run")
    ap.add_argument("--probe", help=argparse.SUPPRESS)
    ap.add_argument("--probe-inputs", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    from tqdm import tqdm

    config = args.config or ("tiny_fusion" if args.quick else "nuscenes_fusion")
    warmup = args.warmup if args.warmup is not None else (1 if args.quick else 2)
    iters = args.iters if args.iters is not None else (3 if args.quick else 8)
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    unknown = set(backends) - set(BACKEND_NAMES)
    if "ort-bf16" in unknown:
        ap.error("ort-bf16 is not offered: ONNX Runtime's CPU provider has no bf16 Conv/MatMul kernels "
                 f"(this CPU's vector extensions: {', '.join(vector_extensions()) or 'unknown'})")
    if unknown:
        ap.error(f"unknown backend(s) {sorted(unknown)}")
    if args.geometry_cache == "both":
        backends += [b + NOCACHE for b in backends if b in ONNX_BACKENDS]
    torch.set_num_threads(args.threads)
    tmp = None
    if args.model:
        try:
            md = ModelDir.open(args.model)
        except ModelDirError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        cfg = resolve_config(md.manifest["config"])
        weights = md.manifest.get("weights", {})
        if weights.get("init") != "random" and ({"torch", "official"} & set(backends)):
            print("note: eager backends need the checkpoint's weights; rebuilding with the manifest's "
                  "config and seed 0 random weights for them (timing is weight-independent)")
        seed = int(weights.get("seed", 0))
    else:
        cfg = resolve_config(config)
        seed = args.seed
        tmp = tempfile.TemporaryDirectory(prefix="admap_fps_")
        from admap.deploy.export import export_model

        print(f"exporting {cfg.name} with random weights (seed {seed}) ...", flush=True)
        export_model(config=cfg, init="random", seed=seed, out=Path(tmp.name) / cfg.name,
                     precision="int8" if set(INT8_BACKENDS) & set(backends) else "fp32")
        tmp_dir = Path(tmp.name) / cfg.name
        md = ModelDir.open(tmp_dir)
    model = stripped = None
    if not args.probe or args.probe in ("torch", "official"):
        model = admap.build_model(cfg, seed=seed).eval()
        stripped = strip_for_deploy(model)[0]
    names = [s["name"] for s in md.manifest["inputs"]]
    wants_int8 = sorted(set(INT8_BACKENDS) & set(backends))
    try:
        int8 = int8_dir(md, args.int8_model) if wants_int8 else None
    except ModelDirError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if wants_int8 and int8 is None:
        ap.error(f"{', '.join(wants_int8)}: no int8 directory beside {md.path} (export with --precision int8, "
                 "or --int8-model)")
    runners = {b: make_runner(b, md, model, stripped, names, args.threads, int8) for b in backends}

    if args.probe:
        with np.load(args.probe_inputs) as z:
            inputs = {k: z[k] for k in z.files}
        for _ in range(2):
            runners[args.probe].run(inputs)
        print(json.dumps({"peak_rss_mb": peak_rss_mb()}))
        return 0
    frame = synthetic_frame(args.seed)
    inputs = frame_inputs(frame, cfg).arrays
    print(f"threads: torch={torch.get_num_threads()} ort intra_op={args.threads} (same for all backends)")
    print(f"CPU vector extensions: {', '.join(vector_extensions()) or 'unknown'}")
    model_t = {b: [] for b in runners}
    e2e_t = {b: [] for b in runners}
    with RssSampler() as rss:
        for _ in range(warmup):
            for b, r in runners.items():
                rss.active = b
                r.run(inputs)
        for _ in tqdm(range(iters), desc="timed rounds", unit="round"):
            for b, r in runners.items():
                rss.active = b
                t0 = time.perf_counter()
                x = frame_inputs(frame, cfg).arrays
                t1 = time.perf_counter()
                out = r.run(x)
                t2 = time.perf_counter()
                elements_for(cfg, out)
                t3 = time.perf_counter()
                model_t[b].append(t2 - t1)
                e2e_t[b].append(t3 - t0)
        rss.active = None
    probes = {}
    if not args.no_rss_probe:
        with tempfile.TemporaryDirectory() as d:
            np.savez(Path(d) / "inputs.npz", **inputs)
            probes = {b: rss_probe(b, md.path, args.threads, Path(d) / "inputs.npz",
                                   int8 if b in INT8_BACKENDS else None) for b in runners if NOCACHE not in b}
    runtime_stages = {b: runtime_stage_breakdown(b, int8 if b in INT8_BACKENDS else md, inputs, args.threads,
                                                 max(1, iters // 2))
                      for b in backends if b in PROFILED_BACKENDS}
    gemm = gemm_gflops()
    stages = [] if args.no_eager_stages else stage_breakdown(stripped, inputs, max(1, iters // 2))
    total_gf = sum(r["gflop"] for r in stages)
    floor_ms = total_gf / gemm * 1e3
    res = {"config": cfg.name, "weights": "random (seeded)" if md.manifest["weights"].get("init") == "random"
           else md.manifest["weights"], "warmup": warmup, "iters": iters, "threads": args.threads,
           "method": __doc__.split("Method (printed with the results):")[1].split("Backends:")[0].strip(),
           "backends": {}, "gemm_gflops_per_s": gemm, "stages": stages, "runtime_stages": runtime_stages,
           "total_gflop": total_gf,
           "floor_ms": floor_ms,
           "machine": {**machine(), "onnxruntime": __import__("onnxruntime").__version__,
                       "admap": admap.__version__}}
    if int8 is not None:
        res["int8_model"] = {"path": str(int8.path), "quantization": int8.manifest.get("quantization", {}).get(
            "nodes_per_stage"), "drift": int8.manifest.get("parity", {}).get("frames")}
    if "openvino" in backends:
        import openvino

        res["machine"]["openvino"] = openvino.__version__
    base = summarize(model_t["torch"])["mean_ms"] if "torch" in model_t else None
    for b in runners:
        mdl, e2e = summarize(model_t[b]), summarize(e2e_t[b])
        res["backends"][b] = {"model": mdl, "end_to_end": e2e, "peak_rss_mb": probes.get(b),
                              "rss_while_running_mb": rss.peak.get(b, 0.0),
                              "model_ratio_to_torch": mdl["mean_ms"] / base if base else None,
                              "e2e_over_floor": e2e["mean_ms"] / floor_ms if floor_ms else None}
        planner = getattr(runners[b], "geometry", None)
        if planner is not None:
            res["backends"][b]["geometry"] = {"plan_ms": planner.last_plan_s * 1e3, "cache": planner.cache,
                                              "hits": planner.hits, "misses": planner.misses}
    print_table(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    if args.plot:
        plot(res, model_t, args.plot)
    if tmp is not None:
        tmp.cleanup()
    return 0


def print_table(res: dict) -> None:
    print(f"\nADMap FPS harness: {res['config']} ({res['weights']}), batch size 1, "
          f"{res['iters']} timed runs after {res['warmup']} warm-up, {res['threads']} threads")
    print(f"CPU: {res['machine']['cpu']}, vector extensions: {', '.join(res['machine']['vector_extensions'])}")
    print("Method: " + " ".join(res["method"].split()))
    hdr = (f"{'backend':<22}{'mean':>9}{'median':>9}{'p90':>9}{'p99':>9}{'FPS':>8}{'e2e mean':>10}"
           f"{'e2e FPS':>9}{'peak RSS':>10}{'x torch':>9}")
    print("\nlatency (ms)\n" + hdr)
    for b, r in res["backends"].items():
        m, e = r["model"], r["end_to_end"]
        ratio = f"{r['model_ratio_to_torch']:.2f}" if r["model_ratio_to_torch"] else "-"
        print(f"{b:<22}{m['mean_ms']:9.1f}{m['median_ms']:9.1f}{m['p90_ms']:9.1f}{m['p99_ms']:9.1f}"
              f"{m['fps']:8.2f}{e['mean_ms']:10.1f}{e['fps']:9.2f}{_mb(r['peak_rss_mb']):>10}{ratio:>9}")
    plans = {b: r["geometry"] for b, r in res["backends"].items() if r.get("geometry")}
    if plans:
        print("LSS cell plan (geometry graph + planning), ms per plan: "
              + ", ".join(f"{b} {g['plan_ms']:.1f} ({g['misses']} made, {g['hits']} reused)" for b, g in plans.items()))
    print(f"\nstage breakdown (PyTorch eager deploy model); GEMM rate {res['gemm_gflops_per_s']:.1f} GFLOP/s"
          + ("" if res["stages"] else ": skipped (--no-eager-stages)"))
    print(f"{'stage':<24}{'ms':>9}{'GFLOP':>9}{'GFLOP/s':>10}")
    for r in res["stages"]:
        print(f"{r['stage']:<24}{r['ms']:9.1f}{r['gflop']:9.2f}{r['gflops_per_s']:10.1f}")
    print(f"total {res['total_gflop']:.1f} GFLOP -> floor {res['floor_ms']:.1f} ms at the GEMM rate")
    for b, r in res["backends"].items():
        if r["e2e_over_floor"] is not None:
            print(f"  {b}: end-to-end / floor = {r['e2e_over_floor']:.2f}")
    print_runtime_stages(res.get("runtime_stages") or {})
    if "ort" in res["backends"]:
        base = res["backends"]["ort"]
        for b, r in res["backends"].items():
            if b != "ort":
                print(f"  {b} vs ort: model x{base['model']['mean_ms'] / r['model']['mean_ms']:.2f}, "
                      f"end-to-end x{base['end_to_end']['mean_ms'] / r['end_to_end']['mean_ms']:.2f}, "
                      f"peak RSS {_mb(r['peak_rss_mb'])} vs {_mb(base['peak_rss_mb'])}")
    if "official" in res["backends"] and "torch" in res["backends"]:
        o, t = res["backends"]["official"]["model"]["mean_ms"], res["backends"]["torch"]["model"]["mean_ms"]
        print(f"  stripped / official-style latency = {t / o:.2f}")


def print_runtime_stages(tables: dict) -> None:
    """The runtime backends' stage tables side by side (ms per run, speedup vs ort where it
    ran), the rows outside the stages and each table's attributed share below the stages."""
    if not tables:
        return
    names = list(tables)
    vs = [b for b in names if b != "ort"] if "ort" in tables else []
    ms = {b: {r["stage"]: r["ms"] for r in t["stages"]} for b, t in tables.items()}
    rows = list(dict.fromkeys(r for b in names for r in ms[b]))
    rows = [r for r in rows if r not in NOT_STAGES] + [r for r in NOT_STAGES if r in rows]
    profiles: dict[str, list[str]] = {}
    for b, t in tables.items():
        profiles.setdefault(t["profile"], []).append(b)
    print("\nstage breakdown (" + "; ".join(f"{', '.join(bs)}: {p}" for p, bs in profiles.items())
          + "; runs after the first), ms per run" + (", speedup vs ort" if vs else ""))
    print(f"{'stage':<24}" + "".join(f"{b:>14}" for b in names) + "".join(f"{'x ' + b:>16}" for b in vs))

    def line(label: str, values: dict) -> None:
        got = [values.get(b) for b in names]
        ratios = [values["ort"] / values[b] if values.get(b) and values.get("ort") else None for b in vs]
        print(f"{label:<24}" + "".join(f"{v:14.2f}" if v is not None else f"{'-':>14}" for v in got)
              + "".join(f"{v:16.2f}" if v else f"{'-':>16}" for v in ratios))

    for r in rows:
        line(r, {b: ms[b][r] for b in names if r in ms[b]})
    line("run (profiled)", {b: t["run_ms"] for b, t in tables.items()})
    print(f"{'attributed share':<24}" + "".join(f"{t['attributed_share']:13.1%} " for t in tables.values()))
    for b, t in tables.items():
        note = []
        if t["attributed_share"] < ATTRIBUTED_SHARE_TARGET:
            note.append(f"below {ATTRIBUTED_SHARE_TARGET:.0%} on named stages")
        if t["mapped_by_neighbour_ms"] > 0:
            note.append(f"{t['mapped_by_neighbour_ms']:.2f} ms of layers staged by their graph neighbours")
        if t["unmapped_top"]:
            note.append("unmapped: " + ", ".join(f"{u['node']} {u['ms']:.2f} ms" for u in t["unmapped_top"]))
        if note:
            print(f"  {b}: " + "; ".join(note))


def _mb(v) -> str:
    return f"{v:.0f}M" if v else "-"


def plot(res: dict, samples: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4.5))
    a.boxplot([np.array(v) * 1e3 for v in samples.values()], tick_labels=list(samples))
    a.set_ylabel("model latency (ms)")
    a.set_title(f"{res['config']}: batch-1 latency per backend")
    st = res["stages"]
    b.barh([r["stage"] for r in st], [r["ms"] for r in st])
    b.invert_yaxis()
    b.set_xlabel("ms (PyTorch eager)")
    b.set_title("stage breakdown")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
