"""``python -m admap.eval PRED GT [--json OUT]``: chamfer AP of a prediction file against GT.

Either file may be in the package's layout (``{"frames": [...]}``) or in the research code's:
predictions as the official submission JSON (``{"meta", "results": [...]}``, e.g.
``nuscmap_results.json``), GT as ``nuscenes_map_anns_val.json`` (``{"GTs": [...]}``), read
with :mod:`admap.data.official_format` (``--classes`` gives the class order their ``type``
indices refer to). The layout read is printed for each file.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from admap.config.constants import MAP_CLASSES
from admap.data.frame import FrameError
from admap.data.official_format import GT_KEY, RESULTS_KEY, gt_from_official, results_from_official
from admap.eval.chamfer_ap import THRESHOLDS, evaluate
from admap.eval.io import iter_table, parse_frames

LAYOUTS = {"frames": "admap frames JSON", RESULTS_KEY: "official submission JSON", GT_KEY: "official GT annotations"}


def read_elements(path: Path, with_scores: bool, what: str, class_names: Sequence[str]):
    """``(frames {id: elements}, layout name)`` of a prediction (``with_scores``) or GT file."""
    try:
        obj = json.loads(path.read_text())
    except OSError as e:
        raise SystemExit(f"error: cannot read {what} file {path}: {e.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SystemExit(f"error: {what} file {path} is not valid JSON ({e})") from None
    if isinstance(obj, Mapping) and "frames" not in obj:
        if with_scores and RESULTS_KEY in obj:
            return results_from_official(obj, class_names, where=f"{what} {path}"), LAYOUTS[RESULTS_KEY]
        if not with_scores and GT_KEY in obj:
            return gt_from_official(obj, class_names, where=f"{what} {path}"), LAYOUTS[GT_KEY]
        official = RESULTS_KEY if with_scores else GT_KEY
        raise FrameError(f"{what} {path}", f'expected {{"frames": [...]}} (admap) or {{"{official}": [...]}} '
                                           f"({LAYOUTS[official]}), got keys {sorted(obj)[:8]}")
    return parse_frames(obj, with_scores=with_scores, where=f"{what}.frames"), LAYOUTS["frames"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m admap.eval",
                                 description="MapTR chamfer-distance AP (+ ACD, jitter) of predicted map elements.",
                                 epilog="example: python -m admap.eval nuscmap_results.json nuscenes_map_anns_val.json")
    ap.add_argument("pred", type=Path,
                    help='predictions: {"frames": [{"id", "elements": [{"class", "score", "points"}]}]} or the '
                         'official submission JSON {"meta", "results": [{"sample_token", "vectors"}]}')
    ap.add_argument("gt", type=Path, help='ground truth: the same frames layout without scores, or the official '
                                          '{"GTs": [...]} (nuscenes_map_anns_val.json)')
    ap.add_argument("--json", type=Path, help="write the full report as JSON here")
    ap.add_argument("--thresholds", type=float, nargs="+", default=list(THRESHOLDS))
    ap.add_argument("--classes", nargs="+", default=list(MAP_CLASSES),
                    help="class names in the order of the official files' 'type' indices "
                         f"(default: {' '.join(MAP_CLASSES)}); also the classes scored")
    ap.add_argument("--backend", choices=["auto", "shapely", "fallback"], default="auto",
                    help="buffer-intersection implementation")
    args = ap.parse_args(argv)
    try:
        pred, pred_layout = read_elements(args.pred, True, "pred", args.classes)
        gt, gt_layout = read_elements(args.gt, False, "gt", args.classes)
        print(f"pred: {args.pred} ({pred_layout}, {len(pred)} samples)")
        print(f"gt: {args.gt} ({gt_layout}, {len(gt)} samples)")
        report = evaluate(pred, gt, classes=args.classes, thresholds=args.thresholds, backend=args.backend)
    except FrameError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for line in iter_table(report):
        print(line)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({**report, "layouts": {"pred": pred_layout, "gt": gt_layout}}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
