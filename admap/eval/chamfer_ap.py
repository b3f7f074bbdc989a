"""Chamfer-distance average precision for vectorised map elements (the MapTR protocol).

What the published MapTR / ADMap evaluation computes, re-derived here:

1. Every GT and predicted polyline is resampled to 100 points evenly spaced by arc length
   (``eval_use_same_gt_sample_num_flag=True`` in the configs). Quirk kept: a prediction
   that already has exactly 100 points is used as given. Predictions with fewer than 2
   points are dropped.
2. Per frame and class, a (prediction, GT) pair is a candidate only if the 2 m buffers of
   the two resampled lines (flat caps, mitre joins) intersect; other pairs never match.
3. Chamfer distance of a candidate pair = mean of the two directed mean nearest-point
   distances between the 100-point sets.
4. Per frame, predictions in descending score order each look at their nearest candidate GT:
   TP if that distance is <= the threshold and the GT is still free, otherwise FP (a pred
   whose nearest GT is taken does not fall back to the second nearest).
5. Per class, all frames are pooled, sorted by score, and AP is the VOC "area" AP: area under
   the precision envelope (precision made non-increasing from the right), recall steps only.
6. Thresholds 0.5 / 1.0 / 1.5 m. AP per class = mean over thresholds; mAP = mean over classes.

Classes without any GT: the reference's per-threshold table prints an mAP over classes that
have GT only, but the number it *reports* (``NuscMap_chamfer/mAP``) averages the AP array of
all classes, where a class without GT has AP 0. ``mAP`` here is the reported convention;
``mAP_classes_with_gt`` is the printed one.

3-D elements (the AV2 3-D configs, points x, y, z): the buffer test of step 2 is planar (x, y),
as GEOS buffers are, and the chamfer distances of step 3 use every coordinate (the reference
takes ``cdist`` of the full point arrays); jitter is measured on the (x, y) projection. GT and
predictions of one evaluation must have the same number of coordinates.

Ties in score are broken by frame order, then element order (stable sort); the reference
uses numpy's default unstable sort there.

Extras (not in the reference protocol):
- ACD: mean chamfer distance of true positives (ADMap paper), per class and threshold,
  per class pooled over thresholds, and pooled over classes and thresholds (the pooling of
  the commented-out counter in ADMap's ``tpfp.py``; that counter also counted duplicates
  whose nearest GT was already taken, true positives here do not).
- jitter: for the true positives at the loosest threshold, both polylines resampled to 20
  points by arc length; mean absolute turning angle (degrees) of the prediction minus its
  GT's, and the mean squared second difference ``|p[i+1] - 2 p[i] + p[i-1]|^2`` (m^2).
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from admap.config.constants import MAP_CLASSES
from admap.data.frame import FrameError, MapElement

THRESHOLDS = (0.5, 1.0, 1.5)
NUM_SAMPLE = 100
BUFFER_DISTANCE = 2.0
MITRE_LIMIT = 5.0
JITTER_POINTS = 20

try:
    import shapely

    HAVE_SHAPELY = int(shapely.__version__.split(".")[0]) >= 2
except ImportError:
    HAVE_SHAPELY = False


# ----------------------------------------------------------------------------- polylines

def resample_polyline(points, n: int = NUM_SAMPLE) -> np.ndarray:
    """``n`` points evenly spaced by arc length from the first to the last vertex."""
    p = np.asarray(points, dtype=np.float64)
    seg = np.sqrt(((p[1:] - p[:-1]) ** 2).sum(-1))
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 0:
        return np.repeat(p[:1], n, axis=0)
    t = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(t, cum, p[:, k]) for k in range(p.shape[1])], -1)


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric chamfer distance of two point sets (mean of the directed mean distances)."""
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    return float((d.min(-1).mean() + d.min(-2).mean()) / 2)


def chamfer_pairs(preds: np.ndarray, gts: np.ndarray, pairs: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Chamfer distances of (pred index, gt index) ``pairs`` of (·, n, D) point sets."""
    out = np.empty(len(pairs))
    for s in range(0, len(pairs), chunk):
        a, b = preds[pairs[s:s + chunk, 0]], gts[pairs[s:s + chunk, 1]]
        d2 = (a[:, :, None, 0] - b[:, None, :, 0]) ** 2 + (a[:, :, None, 1] - b[:, None, :, 1]) ** 2
        for k in range(2, a.shape[-1]):
            d2 += (a[:, :, None, k] - b[:, None, :, k]) ** 2
        # sqrt is monotone and correctly rounded: sqrt(min d^2) == min sqrt(d^2) bit for bit
        out[s:s + chunk] = (np.sqrt(d2.min(-1)).mean(-1) + np.sqrt(d2.min(-2)).mean(-1)) / 2
    return out


# ----------------------------------------------------------------------------- buffer test

def _buffer_pairs_shapely(preds: np.ndarray, gts: np.ndarray, distance: float) -> np.ndarray:
    pb = shapely.buffer(shapely.linestrings(preds), distance, cap_style="flat", join_style="mitre",
                        mitre_limit=MITRE_LIMIT)
    gb = shapely.buffer(shapely.linestrings(gts), distance, cap_style="flat", join_style="mitre",
                        mitre_limit=MITRE_LIMIT)
    gi, pi = shapely.STRtree(pb).query(gb, predicate="intersects")
    return np.stack([pi, gi], -1).astype(np.int64)


def _simplify_collinear(p: np.ndarray) -> np.ndarray:
    """Drop zero-length segments and vertices between two segments of the same direction."""
    keep = [p[0]]
    for q in p[1:]:
        if np.hypot(*(q - keep[-1])) > 1e-12:
            keep.append(q)
    out = [keep[0]]
    for i in range(1, len(keep) - 1):
        d1, d2 = keep[i] - out[-1], keep[i + 1] - keep[i]
        cross = d1[0] * d2[1] - d1[1] * d2[0]
        if abs(cross) > 1e-9 * np.hypot(*d1) * np.hypot(*d2) or d1 @ d2 < 0:
            out.append(keep[i])
    if len(keep) > 1:
        out.append(keep[-1])
    return np.array(out)


def _mitre_join(v, d1, d2, c1, c2, distance: float) -> np.ndarray:
    """Convex outer join piece at vertex ``v``: the mitre kite, or (beyond MITRE_LIMIT) the mitre
    truncated by a line perpendicular to the bisector at MITRE_LIMIT * distance, as GEOS does."""
    cos_t = float(np.clip(d1 @ d2, -1.0, 1.0))
    bis = (c1 - v) + (c2 - v)
    norm = np.hypot(*bis)
    if norm < 1e-12 * distance:
        bis, norm = d1 * distance, distance
    bis = bis / norm
    tip_dist = distance / max(math.sqrt((1 + cos_t) / 2), 1e-12)
    limit = MITRE_LIMIT * distance
    if tip_dist <= limit:
        return np.stack([v, c1, v + bis * tip_dist, c2, c2])
    q1 = c1 + d1 * (limit - (c1 - v) @ bis) / max(d1 @ bis, 1e-12)
    q2 = c2 - d2 * (limit - (c2 - v) @ bis) / max(-(d2 @ bis), 1e-12)
    return np.stack([v, c1, q1, q2, c2])


def buffer_pieces(line: np.ndarray, distance: float) -> np.ndarray:
    """Convex pieces (k, 5, 2) whose union is the flat-cap, mitre-join buffer of ``line``:
    one rectangle per segment plus the outer join piece at each turn."""
    p = _simplify_collinear(np.asarray(line, dtype=np.float64))
    if len(p) < 2:
        return np.zeros((0, 5, 2))
    d = p[1:] - p[:-1]
    d /= np.hypot(d[:, 0], d[:, 1])[:, None]
    nl = np.stack([-d[:, 1], d[:, 0]], -1) * distance
    pieces = [np.stack([a + n, b + n, b - n, a - n, a - n]) for a, b, n in zip(p[:-1], p[1:], nl)]
    for i in range(1, len(p) - 1):
        cross = d[i - 1, 0] * d[i, 1] - d[i - 1, 1] * d[i, 0]
        side = -1.0 if cross > 0 else 1.0
        pieces.append(_mitre_join(p[i], d[i - 1], d[i], p[i] + side * nl[i - 1], p[i] + side * nl[i], distance))
    return np.array(pieces)


def _axes(pieces: np.ndarray) -> np.ndarray:
    e = np.roll(pieces, -1, axis=1) - pieces
    return np.stack([-e[..., 1], e[..., 0]], -1)


def pieces_intersect(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether any convex piece of ``a`` overlaps (or touches) any piece of ``b`` (separating axes)."""
    if len(a) == 0 or len(b) == 0:
        return False
    ka, kb = a.shape[1], b.shape[1]
    axes = np.concatenate([np.broadcast_to(_axes(a)[:, None], (len(a), len(b), ka, 2)),
                           np.broadcast_to(_axes(b)[None], (len(a), len(b), kb, 2))], axis=2)
    pa = np.einsum("ijkd,ivd->ijkv", axes, a)
    pb = np.einsum("ijkd,jvd->ijkv", axes, b)
    scale = 1e-9 * (1 + np.abs(pa).max() + np.abs(pb).max())
    separated = (pa.max(-1) < pb.min(-1) - scale) | (pb.max(-1) < pa.min(-1) - scale)
    return bool((~separated.any(-1)).any())


def _buffer_pairs_fallback(preds: np.ndarray, gts: np.ndarray, distance: float) -> np.ndarray:
    pp = [buffer_pieces(x, distance) for x in preds]
    gp = [buffer_pieces(x, distance) for x in gts]

    def box(pieces):
        if len(pieces) == 0:
            return np.array([np.inf, np.inf, -np.inf, -np.inf])
        flat = pieces.reshape(-1, 2)
        return np.concatenate([flat.min(0), flat.max(0)])

    pbox, gbox = np.array([box(x) for x in pp]), np.array([box(x) for x in gp])
    pairs = []
    for i, j in np.argwhere((pbox[:, None, 0] <= gbox[None, :, 2]) & (gbox[None, :, 0] <= pbox[:, None, 2])
                            & (pbox[:, None, 1] <= gbox[None, :, 3]) & (gbox[None, :, 1] <= pbox[:, None, 3])):
        if pieces_intersect(pp[i], gp[j]):
            pairs.append((i, j))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def buffer_pairs(preds: np.ndarray, gts: np.ndarray, distance: float = BUFFER_DISTANCE,
                 backend: str = "auto") -> np.ndarray:
    """(k, 2) (pred, gt) index pairs whose ``distance`` buffers intersect.

    ``backend``: "shapely" (GEOS, what the reference uses), "fallback" (pure numpy convex
    pieces + separating axes, used when shapely 2.x is missing), or "auto".
    """
    if len(preds) == 0 or len(gts) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if backend == "auto":
        backend = "shapely" if HAVE_SHAPELY else "fallback"
    if backend == "shapely":
        if not HAVE_SHAPELY:
            raise RuntimeError("shapely >= 2 is not installed; use backend='fallback'")
        pairs = _buffer_pairs_shapely(preds, gts, distance)
    elif backend == "fallback":
        pairs = _buffer_pairs_fallback(preds, gts, distance)
    else:
        raise ValueError(f"backend must be 'auto', 'shapely' or 'fallback', got {backend!r}")
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if len(pairs) else pairs


def distance_matrix(preds: np.ndarray, gts: np.ndarray, backend: str = "auto") -> np.ndarray:
    """(P, G) chamfer distances, ``inf`` where the buffers do not intersect."""
    cd = np.full((len(preds), len(gts)), np.inf)
    pairs = buffer_pairs(np.ascontiguousarray(preds[..., :2]), np.ascontiguousarray(gts[..., :2]), backend=backend)
    if len(pairs):
        cd[pairs[:, 0], pairs[:, 1]] = chamfer_pairs(preds, gts, pairs)
    return cd


# ----------------------------------------------------------------------------- matching, AP

def match_frame(cd: np.ndarray, scores: np.ndarray, threshold: float) -> np.ndarray:
    """Greedy score-ordered matching of one frame; returns the matched GT index or -1 (FP)."""
    matched = np.full(len(scores), -1, dtype=np.int64)
    if cd.shape[1] == 0:
        return matched
    nearest = np.argmin(cd, axis=1)
    best = cd[np.arange(len(scores)), nearest]
    taken = np.zeros(cd.shape[1], dtype=bool)
    for i in np.argsort(-scores, kind="stable"):
        if best[i] <= threshold and not taken[nearest[i]]:
            taken[nearest[i]] = True
            matched[i] = nearest[i]
    return matched


def average_precision(tp: np.ndarray, scores: np.ndarray, num_gt: int) -> float:
    """VOC "area" AP of pooled detections (``tp`` booleans, any order) against ``num_gt`` GTs.

    A class without GT has AP 0 (what the reference's arithmetic gives: recall stays 0).
    """
    if num_gt <= 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    tps = np.cumsum(tp[order].astype(np.float64))
    fps = np.cumsum((~tp[order]).astype(np.float64))
    eps = np.finfo(np.float32).eps
    recall = tps / max(num_gt, eps)
    precision = tps / np.maximum(tps + fps, eps)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    step = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(((mrec[step + 1] - mrec[step]) * mpre[step + 1]).sum())


# ----------------------------------------------------------------------------- jitter

def turning_angles_deg(p: np.ndarray) -> np.ndarray:
    """Absolute turning angle at each interior vertex (zero-length segments skipped)."""
    d = np.diff(p, axis=0)
    d = d[np.hypot(d[:, 0], d[:, 1]) > 1e-9]
    if len(d) < 2:
        return np.zeros(0)
    cross = d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0]
    dot = (d[:-1] * d[1:]).sum(-1)
    return np.degrees(np.abs(np.arctan2(cross, dot)))


def mean_turning_deg(p: np.ndarray) -> float:
    a = turning_angles_deg(p)
    return float(a.mean()) if len(a) else 0.0


def second_difference_energy(p: np.ndarray) -> float:
    """Mean of |p[i+1] - 2 p[i] + p[i-1]|^2 (m^2)."""
    if len(p) < 3:
        return 0.0
    dd = p[2:] - 2 * p[1:-1] + p[:-2]
    return float((dd ** 2).sum(-1).mean())


# ----------------------------------------------------------------------------- evaluation

@dataclass
class _ClassFrame:
    preds: np.ndarray   # (P, NUM_SAMPLE, D)
    raw_preds: list
    scores: np.ndarray  # (P,)
    gts: np.ndarray     # (G, NUM_SAMPLE, D)
    raw_gts: list


def _sample_pred(points: np.ndarray) -> np.ndarray:
    return np.asarray(points, dtype=np.float64) if len(points) == NUM_SAMPLE else resample_polyline(points)


def _class_frame(preds: Sequence[MapElement], gts: Sequence[MapElement], cls: str, dims: int) -> _ClassFrame:
    p = [e for e in preds if e.cls == cls and len(e.points) >= 2]
    g = [e for e in gts if e.cls == cls]
    empty = np.zeros((0, NUM_SAMPLE, dims))
    return _ClassFrame(
        preds=np.stack([_sample_pred(e.points) for e in p]) if p else empty,
        raw_preds=[np.asarray(e.points, dtype=np.float64) for e in p],
        scores=np.array([e.score for e in p], dtype=np.float64),
        gts=np.stack([resample_polyline(e.points) for e in g]) if g else empty,
        raw_gts=[np.asarray(e.points, dtype=np.float64) for e in g])


def _point_dims(predictions: Mapping, ground_truth: Mapping) -> int:
    """The one coordinate count (2 or 3) of every element; a mix is an error, not a guess."""
    seen: dict[int, str] = {}
    for what, frames in (("predictions", predictions), ("ground truth", ground_truth)):
        for fid, elements in frames.items():
            for e in elements:
                seen.setdefault(np.asarray(e.points).shape[-1], f"{what} of frame {fid!r}")
    if len(seen) > 1:
        raise FrameError("points", "every element must have the same number of coordinates; found "
                         + ", ".join(f"{d} in {where}" for d, where in sorted(seen.items())))
    return next(iter(seen), 2)


def _mean(values) -> float | None:
    values = list(values)
    return float(np.mean(values)) if values else None


def evaluate(predictions: Mapping[str, Sequence[MapElement]], ground_truth: Mapping[str, Sequence[MapElement]],
             classes: Sequence[str] = MAP_CLASSES, thresholds: Sequence[float] = THRESHOLDS,
             backend: str = "auto") -> dict:
    """Chamfer AP, ACD and jitter of ``predictions`` against ``ground_truth`` (both by frame id).

    Every GT frame must have an entry in ``predictions`` (possibly empty) and vice versa.
    Returns a JSON-ready dict; see the module docstring for the definitions.
    """
    missing = sorted(set(ground_truth) - set(predictions))
    extra = sorted(set(predictions) - set(ground_truth))
    if missing or extra:
        raise FrameError("frames", f"prediction and GT frame ids differ: missing predictions for "
                                   f"{missing[:5]}{'...' if len(missing) > 5 else ''}, predictions without GT "
                                   f"{extra[:5]}{'...' if len(extra) > 5 else ''}")
    dims = _point_dims(predictions, ground_truth)
    thresholds = [float(t) for t in thresholds]
    loosest = max(thresholds)
    ap, acd, jitter, counts = {}, {}, {}, {}
    pooled_cd = []
    for cls in classes:
        tps = {t: [] for t in thresholds}
        cds = {t: [] for t in thresholds}
        scores, num_gt, num_pred = [], 0, 0
        turn, energy, energy_gt = [], [], []
        for fid in ground_truth:
            cf = _class_frame(predictions[fid], ground_truth[fid], cls, dims)
            num_gt += len(cf.gts)
            num_pred += len(cf.scores)
            scores.append(cf.scores)
            cd = distance_matrix(cf.preds, cf.gts, backend)
            for t in thresholds:
                m = match_frame(cd, cf.scores, t)
                tps[t].append(m >= 0)
                cds[t] += [cd[i, j] for i, j in enumerate(m) if j >= 0]
                if t == loosest:
                    for i, j in enumerate(m):
                        if j >= 0:
                            pj = resample_polyline(cf.raw_preds[i][:, :2], JITTER_POINTS)
                            gj = resample_polyline(cf.raw_gts[j][:, :2], JITTER_POINTS)
                            turn.append(mean_turning_deg(pj) - mean_turning_deg(gj))
                            energy.append(second_difference_energy(pj))
                            energy_gt.append(second_difference_energy(gj))
        all_scores = np.concatenate(scores) if scores else np.zeros(0)
        ap[cls] = {str(t): average_precision(np.concatenate(tps[t]) if tps[t] else np.zeros(0, bool),
                                             all_scores, num_gt) for t in thresholds}
        acd[cls] = {str(t): _mean(cds[t]) for t in thresholds}
        acd[cls]["all"] = _mean(v for t in thresholds for v in cds[t])
        pooled_cd += [v for t in thresholds for v in cds[t]]
        jitter[cls] = {"turning_deg": _mean(turn), "energy": _mean(energy), "energy_gt": _mean(energy_gt),
                       "pairs": len(turn), "threshold": loosest}
        counts[cls] = {"gt": num_gt, "pred": num_pred}
    ap_class = {c: float(np.mean(list(ap[c].values()))) for c in classes}
    with_gt = [c for c in classes if counts[c]["gt"] > 0]
    per_thr_present = [np.mean([ap[c][str(t)] for c in with_gt]) for t in thresholds] if with_gt else [0.0]
    return {
        "mAP": float(np.mean(list(ap_class.values()))) if classes else 0.0,
        "AP": ap,
        "AP_class": ap_class,
        "mAP_classes_with_gt": float(np.mean(per_thr_present)),
        "ACD": _mean(pooled_cd),
        "ACD_per_class": acd,
        "jitter": jitter,
        "counts": counts,
        "thresholds": thresholds,
        "frames": len(ground_truth),
        "buffer_backend": ("shapely" if HAVE_SHAPELY else "fallback") if backend == "auto" else backend,
    }


# ----------------------------------------------------------------------------- I/O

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
