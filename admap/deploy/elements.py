"""Model outputs -> map elements: the crossing every consumer of predictions uses.

The service's answers, the FPS harness's end-to-end path, training-time evaluation and the
demo all read ``scores`` / ``labels`` / ``pts`` here, so they agree on order, threshold and
checks.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from admap.data.frame import MapElement


class OutputError(RuntimeError):
    """Model outputs that are not what the deploy specs promise; never answered with."""


def decode_elements(outputs: Mapping, class_names: Sequence[str], max_num: int, num_pts: int,
                    score_threshold: float = 0.0, code_size: int = 2) -> list[MapElement]:
    """The elements with score >= ``score_threshold``, best first (stable on ties).

    ``outputs`` holds ``scores`` (1, K), ``labels`` (1, K) and ``pts`` (1, K, P, D) as numpy
    arrays or tensors, D = ``code_size`` (2: x, y; 3: x, y, z). Raises :class:`OutputError`
    on wrong shapes, non-finite values or labels outside ``class_names``.
    """
    scores, labels, pts = (np.asarray(_numpy(outputs[k])) for k in ("scores", "labels", "pts"))
    k, p, d = max_num, num_pts, code_size
    if scores.shape != (1, k) or labels.shape != (1, k) or pts.shape != (1, k, p, d):
        raise OutputError(f"model outputs have shapes scores {scores.shape}, labels {labels.shape}, "
                          f"pts {pts.shape}; expected (1, {k}), (1, {k}), (1, {k}, {p}, {d})")
    if not (np.isfinite(scores).all() and np.isfinite(pts).all()):
        raise OutputError("model produced NaN or inf scores / points")
    if k and (labels.min() < 0 or labels.max() >= len(class_names)):
        raise OutputError(f"model produced labels outside 0..{len(class_names) - 1}")
    scores, labels, pts = scores[0], labels[0], pts[0]
    order = np.argsort(-scores, kind="stable")
    return [MapElement(class_names[int(labels[i])], pts[i].astype(np.float64), float(scores[i]))
            for i in order if scores[i] >= score_threshold]


def elements_for(cfg, outputs: Mapping, score_threshold: float = 0.0) -> list[MapElement]:
    """:func:`decode_elements` with the sizes and class names of config ``cfg``."""
    return decode_elements(outputs, cfg.class_names, cfg.max_num, cfg.num_pts, score_threshold,
                           getattr(cfg, "code_size", 2))


def element_json(element: MapElement, class_names: Sequence[str]) -> dict:
    """The JSON form of a predicted element in service answers (class, label, score, points)."""
    return {"class": element.cls, "label": list(class_names).index(element.cls),
            "score": float(element.score), "points": np.round(element.points, 4).tolist()}


def _numpy(v):
    return v.detach().cpu().numpy() if hasattr(v, "detach") else v
