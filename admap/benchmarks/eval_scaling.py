"""How dataset evaluation scales over Ray workers: frames/s of ``python -m admap.evaluate`` in one
process against ``--ray --workers 1`` and ``--workers 2`` (``--threads`` each), side by side.

One local Ray instance (127.0.0.1, no dashboard) is started for the whole run (or the one
this process is connected to is used); each
configuration runs as its own ``python -m admap.evaluate`` process (the Ray ones connect to
that instance), so every process's peak memory is its own. Rounds run the configurations
in rotated order so that a noisy machine's slow spells fall on all of them. Per
configuration: the frames/s after the first record came back (``steady``: sessions open,
workers started) and end to end, the mean time of each frame phase and the CPU time per
frame of each worker, the peak RSS of each worker and of the driver, the driver's own time
per record (journal, Ray calls; not waiting), its scoring time, and the start-up time.
Ratios are against the single process: best over best, and the median of the per-round ratios.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from admap.benchmarks.common import machine

CONFIGS = {"single": [], "ray1": ["--ray", "{address}", "--workers", "1"],
           "ray2": ["--ray", "{address}", "--workers", "2"]}


def run_config(name: str, model: Path, data_args: list[str], threads: int, address: str, out: Path) -> dict:
    """One ``python -m admap.evaluate`` process; its report JSON."""
    report = out / f"{name}.json"
    cmd = [sys.executable, "-m", "admap.evaluate", "--model", str(model), *data_args, "--threads", str(threads),
           "--no-progress", "--json", str(report), *(a.format(address=address) for a in CONFIGS[name])]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(report.read_text())


def summarize_config(reports: list[dict]) -> dict:
    steady = [r["speed"]["steady_frames_per_s"] for r in reports]
    if None in steady:
        raise RuntimeError("no steady frames/s: evaluate more frames than there are workers")
    total = [r["speed"]["frames_per_s"] for r in reports]
    last = reports[-1]
    workers = (last.get("workers") or {}).get("workers") or []
    return {"steady_fps": {"best": max(steady), "median": statistics.median(steady), "all": steady},
            "end_to_end_fps": {"best": max(total), "median": statistics.median(total)},
            "first_record_s": statistics.median(r["speed"]["first_record_s"] for r in reports),
            "score_s": statistics.median(r["speed"]["score_s"] for r in reports),
            "driver_ms_per_record": statistics.median(
                r["speed"]["driver_ms_per_record"] + 1e3 * (r.get("workers") or {}).get("driver_s", 0.0) / r["frames"]
                for r in reports),
            "driver_peak_rss_mb": max(r["speed"]["driver_peak_rss_mb"] for r in reports),
            "worker_peak_rss_mb": [w["peak_rss_mb"] for w in workers],
            "per_worker_stage_ms": list(last["speed"]["per_worker"].values())}


def benchmark(model: Path, data_args: list[str], threads: int = 1, repeat: int = 3,
              configs=("single", "ray1", "ray2"), object_store_mb: int = 256) -> dict:
    import ray

    from admap.evaluation.ray_pool import connect

    started = connect(None, object_store_mb=object_store_mb, log_to_driver=False)
    address = ray.get_runtime_context().gcs_address
    rounds: dict[str, list[dict]] = {c: [] for c in configs}
    load_before = os.getloadavg()
    try:
        with tempfile.TemporaryDirectory(prefix="admap_eval_scaling_") as tmp:
            for r in range(repeat):
                order = list(configs[r % len(configs):]) + list(configs[:r % len(configs)])
                for name in order:
                    rounds[name].append(run_config(name, model, data_args, threads, address, Path(tmp)))
                    s = rounds[name][-1]["speed"]
                    print(f"round {r} {name}: steady {s['steady_frames_per_s']:.2f} frames/s, "
                          f"end to end {s['frames_per_s']:.2f}", file=sys.stderr)
    finally:
        if started:
            ray.shutdown()
    result = {"machine": machine(), "load_average_1min": [load_before[0], os.getloadavg()[0]],
              "threads_per_worker": threads, "repeat": repeat,
              "frames": rounds[configs[0]][0]["frames"], "configs": {c: summarize_config(v) for c, v in rounds.items()}}
    if "single" in rounds:
        base = rounds["single"]
        for c, v in rounds.items():
            per_round = [a["speed"]["steady_frames_per_s"] / b["speed"]["steady_frames_per_s"]
                         for a, b in zip(v, base)]
            result["configs"][c]["ratio_vs_single"] = {
                "best_over_best": result["configs"][c]["steady_fps"]["best"] / result["configs"]["single"]
                ["steady_fps"]["best"], "median_of_rounds": statistics.median(per_round)}
    return result


def iter_table(result: dict):
    m = result["machine"]
    yield (f"# {m['cpu']}, {m['cores']} cores, vector extensions {' '.join(m['vector_extensions'])}; "
           f"{result['frames']} frames, {result['threads_per_worker']} thread(s) per worker, "
           f"{result['repeat']} rounds; 1-min load average {result['load_average_1min'][0]:.1f} before, "
           f"{result['load_average_1min'][1]:.1f} after")
    yield ("| run | steady frames/s best (median) | vs single best/best (median) | end to end frames/s | "
           "first record s | per worker: frames, read / preprocess / inference / decode ms, CPU ms per frame | "
           "peak RSS per worker MB | driver peak RSS MB | driver ms per record | driver scoring s |")
    yield "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
    for name, c in result["configs"].items():
        ratio = c.get("ratio_vs_single", {})
        workers = "; ".join(f"{w['frames']}: " + " / ".join(f"{w['stage_ms'][p]:.0f}" for p in
                                                           ("read", "preprocess", "inference", "decode"))
                            + f", CPU {w['cpu_ms']:.0f}" for w in c["per_worker_stage_ms"])
        rss = " / ".join(f"{v:.0f}" for v in c["worker_peak_rss_mb"]) or "(the driver)"
        nan = float("nan")
        yield (f"| {name} | {c['steady_fps']['best']:.2f} ({c['steady_fps']['median']:.2f}) | "
               f"{ratio.get('best_over_best', nan):.2f}x ({ratio.get('median_of_rounds', nan):.2f}) | "
               f"{c['end_to_end_fps']['best']:.2f} | {c['first_record_s']:.1f} | {workers} | {rss} | "
               f"{c['driver_peak_rss_mb']:.0f} | {c['driver_ms_per_record']:.2f} | {c['score_s']:.2f} |")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="benchmarks/eval_scaling.py", description=__doc__.split("\n")[0],
                                 epilog="example: python benchmarks/eval_scaling.py --model DIR --tiny 16 --repeat 3")
    ap.add_argument("--model", required=True, type=Path, help="exported model directory")
    data = ap.add_mutually_exclusive_group(required=True)
    data.add_argument("--nuscenes", type=Path, metavar="ROOT", help="nuScenes data root (with --info, --gt)")
    data.add_argument("--tiny", type=int, metavar="N", help="N synthetic frames written in the official nuScenes "
                                                            "layout (tests/data/tiny_datasets.py) to a temporary "
                                                            "directory")
    ap.add_argument("--info", type=Path)
    ap.add_argument("--gt", type=Path)
    ap.add_argument("--threads", type=int, default=1, help="threads per worker (and of the single process)")
    ap.add_argument("--repeat", type=int, default=3, help="rounds (default 3)")
    ap.add_argument("--configs", default="single,ray1,ray2", help="comma list of single, ray1, ray2")
    ap.add_argument("--json", type=Path, help="write the result here")
    return ap


def main(argv=None, write_tiny=None) -> int:
    """``write_tiny(root, n)`` -> (info, gt) writes the ``--tiny`` set (the script passes the
    writer of ``tests/data/tiny_datasets.py``; the library does not import the tests)."""
    ap = build_parser()
    args = ap.parse_args(argv)
    configs = tuple(c for c in args.configs.split(",") if c)
    unknown = [c for c in configs if c not in CONFIGS]
    if unknown:
        ap.error(f"--configs: expected names from {sorted(CONFIGS)}, got {unknown}")
    if args.nuscenes and (args.info is None or args.gt is None):
        ap.error("--nuscenes needs --info INFO.pkl and --gt ANNS.json")
    if args.tiny is not None and (write_tiny is None or args.tiny < 2):
        ap.error("--tiny N needs N >= 2 and the repository's tests/data (run benchmarks/eval_scaling.py)")
    with tempfile.TemporaryDirectory(prefix="admap_tiny_nuscenes_") as tmp:
        if args.tiny is not None:
            args.nuscenes = Path(tmp)
            args.info, args.gt = write_tiny(args.nuscenes, args.tiny)
        result = benchmark(args.model, ["--nuscenes", str(args.nuscenes), "--info", str(args.info), "--gt",
                                        str(args.gt)], threads=args.threads, repeat=args.repeat, configs=configs)
    for line in iter_table(result):
        print(line)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
    return 0
