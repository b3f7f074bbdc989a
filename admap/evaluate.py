"""``python -m admap.evaluate``: chamfer AP / ACD of an exported model on synthetic, nuScenes or Argoverse 2 data.

    python -m admap.evaluate --model DIR --synthetic [--seed 1000] [--count 40]
    python -m admap.evaluate --model DIR --nuscenes ROOT --info INFO.pkl --gt ANNS.json
    python -m admap.evaluate --model DIR --av2 ROOT --info INFO.pkl --gt ANNS.json
        [--backend ort|ts] [--limit N] [--threads N] [--results OUT.json] [--json REPORT.json]

``--results`` writes the official submission JSON and keeps a journal beside it
(``OUT.json.frames.jsonl``) so that an interrupted run resumes where it stopped. The loop
lives in :mod:`admap.eval.dataset_eval`. Exit status: 0 ok, 2 unusable model, data or arguments.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from admap.data.frame import FrameError
from admap.deploy.runtime import BACKENDS, ModelDirError


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m admap.evaluate", description=__doc__.split("\n")[0],
                                 epilog="Data: exactly one of --synthetic, --nuscenes ROOT, --av2 ROOT.")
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
    ap.add_argument("--camera2ego", choices=["sensor2ego", "sensor2lidar"], default="sensor2ego",
                    help="nuScenes camera extrinsics (admap.data.nuscenes; default the official LSS input)")
    ap.add_argument("--backend", choices=sorted(BACKENDS), default="ort")
    ap.add_argument("--limit", type=int, help="evaluate only the first N frames (the results file then lists "
                                               "only those; the official evaluator wants every GT sample)")
    ap.add_argument("--threads", type=int, help="backend threads (default: all cores or ADMAP_THREADS)")
    ap.add_argument("--results", type=Path, help="write the official submission JSON here (and resume from "
                                                  "its journal)")
    ap.add_argument("--json", type=Path, help="write the report (metrics + speed) as JSON here")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if (args.nuscenes or args.av2) and (args.info is None or args.gt is None):
        ap.error("--nuscenes / --av2 need --info INFO.pkl and --gt ANNS.json")
    if args.synthetic and args.count < 1:
        ap.error("--count must be at least 1")
    if args.limit is not None and args.limit < 1:
        ap.error("--limit must be at least 1")
    from admap.deploy.elements import OutputError
    from admap.deploy.specs import InputError
    from admap.eval.chamfer_ap import iter_table
    from admap.eval.dataset_eval import (av2_source, evaluate_source, iter_speed, nuscenes_source, open_model,
                                         synthetic_source)

    try:
        _, cfg = open_model(args.model)
        if args.synthetic:
            source = synthetic_source(args.seed, args.count)
        elif args.nuscenes:
            source = nuscenes_source(args.nuscenes, args.info, args.gt, cfg, args.sweeps, args.camera2ego)
        else:
            source = av2_source(args.av2, args.info, args.gt, cfg)
        out = evaluate_source(args.model, source, backend=args.backend, threads=args.threads, limit=args.limit,
                              results=args.results, progress=not args.no_progress)
    except (FrameError, ModelDirError, InputError, OutputError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for line in iter_table(out["report"]):
        print(line)
    resumed = f" ({out['resumed']} resumed from {out['journal']})" if out["journal"] else ""
    print(f"# {out['frames']} frames{resumed}, model {out['model_id']}, backend {out['backend']}")
    for line in iter_speed(out["speed"]):
        print(line)
    if args.results:
        print(f"# official results: {args.results}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({k: v for k, v in out.items() if k != "predictions"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
