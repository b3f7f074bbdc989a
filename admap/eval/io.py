"""The evaluation's JSON in and text out: ``{"frames": [...]}`` prediction / GT files to map
elements, and the human-readable lines of a report."""
from __future__ import annotations

from collections.abc import Iterable, Mapping

from admap.data.frame import FrameError, MapElement


def parse_frames(obj, with_scores: bool, where: str = "frames") -> dict[str, list[MapElement]]:
    """``{"frames": [{"id", "elements": [{"class", "score"?, "points"}]}]}`` -> {id: elements}.

    Predictions need a score; those with fewer than 2 points are dropped (as the reference
    does). GT scores are ignored.
    """
    frames = obj.get("frames") if isinstance(obj, Mapping) else None
    if not isinstance(frames, list):
        raise FrameError(where, 'expected {"frames": [{"id": str, "elements": [...]}, ...]}')
    out: dict[str, list[MapElement]] = {}
    for k, fr in enumerate(frames):
        if not isinstance(fr, Mapping) or "id" not in fr or not isinstance(fr.get("elements"), list):
            raise FrameError(f"{where}[{k}]", 'expected {"id": str, "elements": [...]}')
        fid = str(fr["id"])
        if fid in out:
            raise FrameError(f"{where}[{k}].id", f"duplicate frame id {fid!r}")
        elements = []
        for i, e in enumerate(fr["elements"]):
            at = f"{where}[{k}].elements[{i}]"
            if with_scores:
                if not isinstance(e, Mapping) or "score" not in e:
                    raise FrameError(at, 'a prediction needs {"class", "score", "points"}')
                if isinstance(e.get("points"), list) and len(e["points"]) < 2:
                    continue
            elif isinstance(e, Mapping):
                e = {k2: v for k2, v in e.items() if k2 != "score"}
            elements.append(MapElement.from_json(e, at))
        out[fid] = elements
    return out


def iter_table(report: dict) -> Iterable[str]:
    """Human-readable summary lines of an :func:`evaluate` report."""
    thr = [str(t) for t in report["thresholds"]]
    yield f"{'class':<14}{'gts':>6}{'preds':>7}" + "".join(f"{'AP@' + t:>9}" for t in thr) + f"{'AP':>8}{'ACD':>8}"
    for cls, aps in report["AP"].items():
        c = report["counts"][cls]
        acd = report["ACD_per_class"][cls]["all"]
        yield (f"{cls:<14}{c['gt']:>6}{c['pred']:>7}" + "".join(f"{aps[t]:>9.4f}" for t in thr)
               + f"{report['AP_class'][cls]:>8.4f}" + (f"{acd:>8.3f}" if acd is not None else f"{'-':>8}"))
    acd = report["ACD"]
    yield (f"mAP {report['mAP']:.4f} (classes with GT only: {report['mAP_classes_with_gt']:.4f}), "
           f"ACD {'-' if acd is None else f'{acd:.3f}'} m, {report['frames']} frames, "
           f"buffers: {report['buffer_backend']}")
    for cls, j in report["jitter"].items():
        if j["pairs"]:
            yield (f"jitter {cls}: turning {j['turning_deg']:+.2f} deg vs GT, energy {j['energy']:.4f} m^2 "
                   f"(GT {j['energy_gt']:.4f}) over {j['pairs']} TPs @ {j['threshold']} m")
