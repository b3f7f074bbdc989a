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

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from admap.config.constants import MAP_CLASSES
from admap.data.frame import FrameError, MapElement
from admap.eval.buffers import HAVE_SHAPELY, distance_matrix
from admap.eval.jitter import JITTER_POINTS, mean_turning_deg, second_difference_energy
from admap.eval.polylines import NUM_SAMPLE, resample_polyline

THRESHOLDS = (0.5, 1.0, 1.5)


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
