"""``python -m admap.evaluate``: chamfer AP / ACD of an exported model on synthetic, nuScenes or Argoverse 2 data.

    python -m admap.evaluate --model DIR --synthetic [--seed 1000] [--count 40]
    python -m admap.evaluate --model DIR --nuscenes ROOT --info INFO.pkl --gt ANNS.json
    python -m admap.evaluate --model DIR --av2 ROOT --info INFO.pkl --gt ANNS.json
        [--backend {backends}] [--limit N] [--threads N] [--results OUT.json] [--json REPORT.json]
        [--ray [ADDRESS] [--workers N]] [--shard I/N]
    python -m admap.evaluate merge --model DIR --results OUT.json [--json REPORT.json] SLICE.json ...

``--results`` writes the official submission JSON and keeps a journal beside it
(``OUT.json.frames.jsonl``) so that an interrupted run resumes where it stopped. ``--ray``
runs the frames on a Ray actor pool (``--workers`` actors, ``--threads`` each; no address: a
local instance on this machine); the dataset root and the model directory must be readable at
the same paths by every worker. ``--shard I/N`` runs slice I (0-based) of N and ``merge``
combines the slices' journals. The runner lives in :mod:`admap.evaluation`. Exit status: 0
ok, 2 unusable model, data or arguments, or a run that stopped (rerun it to resume).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from admap.data.frame import FrameError
from admap.deploy.runtime import BACKENDS, ModelDirError

__doc__ = (__doc__ or "").replace("{backends}", "|".join(BACKENDS))   # the usage line names every backend


def _shard(text: str):
    from admap.evaluation.shard import Shard

    try:
        return Shard.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def build_parser(prog: str = "python -m admap.evaluate") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0],
                                 epilog="Data: exactly one of --synthetic, --nuscenes ROOT, --av2 ROOT. "
                                        f"Merging slices: {prog} merge --help.")
    ap.add_argument("--model", required=True, type=Path, help="exported model directory (manifest.json)")
    data = ap.add_mutually_exclusive_group(required=True)
    data.add_argument("--synthetic", action="store_true", help="synthetic frames (admap.data.synthetic)")
    data.add_argument("--nuscenes", type=Path, metavar="ROOT", help="nuScenes data root")
    data.add_argument("--av2", type=Path, metavar="ROOT", help="Argoverse 2 (sensor) data root")
    ap.add_argument("--seed", type=int, default=1000, help="synthetic seed (default 1000)")
    ap.add_argument("--count", type=int, default=40, help="synthetic frame count (default 40)")
    ap.add_argument("--info", type=Path, help="official info pickle (nuScenes / av2)")
    ap.add_argument("--gt", type=Path, help="official GT annotations JSON (e.g. nuscenes_map_anns_val.json)")
    ap.add_argument("--sweeps", type=int, default=None, help="nuScenes lidar sweeps besides the key frame "
                                                              "(default 9, the ADMap configs)")
    ap.add_argument("--sweep-choice", choices=("first", "random"), default="first",
                    help="nuScenes sweeps: the first 9 (default, deterministic) or the official configs' random "
                         "draw (np.random.choice, test_mode=False; what the published numbers used, unseeded)")
    ap.add_argument("--sweep-seed", type=int, help="seed of --sweep-choice random (sample k: seed + k)")
    ap.add_argument("--camera2ego", choices=["sensor2ego", "sensor2lidar"], default="sensor2ego",
                    help="nuScenes camera extrinsics (admap.data.nuscenes; default the official LSS input)")
    ap.add_argument("--backend", choices=sorted(BACKENDS), default="ort")
    ap.add_argument("--limit", type=int, help="evaluate only the first N frames (the results file then lists "
                                               "only those; the official evaluator wants every GT sample)")
    ap.add_argument("--threads", type=_positive, help="backend threads (default: all cores or ADMAP_THREADS; "
                                                      "with --ray: per worker, default 1)")
    ap.add_argument("--results", type=Path, help="write the official submission JSON here (and resume from "
                                                  "its journal)")
    ap.add_argument("--json", type=Path, help="write the report (metrics + speed) as JSON here")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--shard", type=_shard, metavar="I/N", help="run only slice I (0-based) of N of the frames "
                                                                "(contiguous blocks); merge the slices' journals "
                                                                "with `python -m admap.evaluate merge`")
    dist = ap.add_argument_group("Ray (pip install 'admap[ray]')")
    dist.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                      help="run the frames on Ray workers: the cluster at ADDRESS (auto, HOST:PORT, "
                           "ray://HOST:PORT), or without one a local instance on 127.0.0.1")
    dist.add_argument("--workers", type=_positive, help="Ray workers (default: the cluster's CPUs / --threads)")
    dist.add_argument("--worker-restarts", type=int, default=2,
                      help="replacement workers started when workers die (default 2)")
    dist.add_argument("--object-store-mb", type=_positive, default=512,
                      help="object store of the local Ray instance (default 512 MB)")
    return ap


def build_merge_parser(prog: str = "python -m admap.evaluate merge") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog,
                                 description="Combine the journals of --shard I/N slices into the official "
                                             "results file and the report.",
                                 epilog=f"example: {prog} --model DIR --results "
                                        "val.json s0.json s1.json (each slice run with --shard K/2 --results sK.json)")
    ap.add_argument("slices", nargs="+", type=Path, metavar="SLICE",
                    help="each slice's --results path (or its .frames.jsonl journal)")
    ap.add_argument("--model", required=True, type=Path, help="the exported model directory the slices ran")
    ap.add_argument("--results", required=True, type=Path, help="write the merged submission JSON here")
    ap.add_argument("--gt", type=Path, help="the GT annotations JSON, when it moved since the slices ran")
    ap.add_argument("--json", type=Path, help="write the report as JSON here")
    return ap


def _print_report(out: dict, args) -> None:
    from admap.eval.io import iter_table
    from admap.evaluation.dataset_eval import iter_speed

    for line in iter_table(out["report"]):
        print(line)
    if out.get("slices"):
        print(f"# {out['frames']} frames merged from {len(out['slices'])} slices, model {out['model_id']}, "
              f"backend {out['backend']}")
    else:
        resumed = f" ({out['resumed']} resumed from {out['journal']})" if out["journal"] else ""
        shard = f", slice {out['shard']}" if out.get("shard") else ""
        print(f"# {out['frames']} frames{resumed}{shard}, model {out['model_id']}, backend {out['backend']}")
        for line in iter_speed(out["speed"]):
            print(line)
    workers = out.get("workers")
    if workers:
        for w in workers["workers"]:
            print(f"# ray worker {w['worker']}: {w['frames']} frames, peak RSS {w['peak_rss_mb']:.0f} MB")
        for d in workers["deaths"]:
            print(f"# ray worker {d['worker']} died; its frames {d['frames_lost']} ran again elsewhere")
    if out.get("results"):
        print(f"# official results: {out['results']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({k: v for k, v in out.items() if k != "predictions"}, indent=1))


def merge_main(argv, prog: str = "python -m admap.evaluate merge") -> int:
    args = build_merge_parser(prog).parse_args(argv)
    from admap.evaluation.merge import MergeError, merge_slices

    try:
        out = merge_slices(args.model, args.slices, args.results, gt_path=args.gt)
    except (MergeError, FrameError, ModelDirError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    _print_report(out, args)
    return 0


def main(argv=None, prog: str = "python -m admap.evaluate") -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["merge"]:
        return merge_main(argv[1:], f"{prog} merge")
    ap = build_parser(prog)
    args = ap.parse_args(argv)
    if (args.nuscenes or args.av2) and (args.info is None or args.gt is None):
        ap.error("--nuscenes / --av2 need --info INFO.pkl and --gt ANNS.json")
    if args.synthetic and args.count < 1:
        ap.error("--count must be at least 1")
    if args.limit is not None and args.limit < 1:
        ap.error("--limit must be at least 1")
    if args.ray is None and (args.workers is not None):
        ap.error("--workers needs --ray")
    if args.worker_restarts < 0:
        ap.error("--worker-restarts must be at least 0")
    from admap.deploy.elements import OutputError
    from admap.evaluation.dataset_eval import evaluate_source
    from admap.evaluation.frame_runner import open_model
    from admap.evaluation.sources import av2_source, nuscenes_source, synthetic_source
    from admap.structures.specs import InputError

    errors: tuple = (FrameError, ModelDirError, InputError, OutputError)
    started = False
    try:
        _, cfg = open_model(args.model)
        if args.synthetic:
            source = synthetic_source(args.seed, args.count)
        elif args.nuscenes:
            source = nuscenes_source(args.nuscenes, args.info, args.gt, cfg, args.sweeps, args.camera2ego,
                                     args.sweep_choice, args.sweep_seed)
        else:
            source = av2_source(args.av2, args.info, args.gt, cfg)
        execute = None
        if args.ray is not None:
            from admap.evaluation.ray_pool import RayEvalError, RayExecutor, connect

            errors += (RayEvalError,)
            started = connect(args.ray, object_store_mb=args.object_store_mb)
            execute = RayExecutor(workers=args.workers, restarts=args.worker_restarts)
        out = evaluate_source(args.model, source, backend=args.backend, threads=args.threads, limit=args.limit,
                              results=args.results, progress=not args.no_progress, shard=args.shard,
                              execute=execute)
    except errors as exc:
        print(f"error: {exc}", file=sys.stderr)
        if args.results:
            from admap.evaluation.journal import journal_path

            print(f"# the frames that finished are in {journal_path(args.results)}: rerun the same command to "
                  "resume", file=sys.stderr)
        return 2
    finally:
        if started:
            import ray

            ray.shutdown()
    _print_report(out, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
