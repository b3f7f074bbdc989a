"""``python -m admap.eval PRED GT [--json OUT]``: chamfer AP of a prediction file against GT."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from admap.data.frame import FrameError
from admap.eval.chamfer_ap import THRESHOLDS, evaluate, iter_table, parse_frames


def _read(path: Path, with_scores: bool, what: str):
    try:
        obj = json.loads(path.read_text())
    except OSError as e:
        raise SystemExit(f"error: cannot read {what} file {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise SystemExit(f"error: {what} file {path} is not valid JSON ({e})") from None
    return parse_frames(obj, with_scores=with_scores, where=f"{what}.frames")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m admap.eval",
                                 description="MapTR chamfer-distance AP (+ ACD, jitter) of predicted map elements.")
    ap.add_argument("pred", type=Path,
                    help='predictions {"frames": [{"id", "elements": [{"class", "score", "points"}]}]}')
    ap.add_argument("gt", type=Path, help="ground truth, same layout without scores")
    ap.add_argument("--json", type=Path, help="write the full report as JSON here")
    ap.add_argument("--thresholds", type=float, nargs="+", default=list(THRESHOLDS))
    ap.add_argument("--backend", choices=["auto", "shapely", "fallback"], default="auto",
                    help="buffer-intersection implementation")
    args = ap.parse_args(argv)
    try:
        report = evaluate(_read(args.pred, True, "pred"), _read(args.gt, False, "gt"),
                          thresholds=args.thresholds, backend=args.backend)
    except FrameError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for line in iter_table(report):
        print(line)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
