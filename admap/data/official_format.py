"""The official MapTR / ADMap evaluation files: GT annotations in, submission results out (and back).

Layouts (``nuscenes_map_dataset.py`` / ``av2_offlinemap_dataset.py``, ``_format_gt`` and
``_format_bbox``):

* GT, e.g. ``nuscenes_map_anns_val.json``: ``{"GTs": [{"sample_token": str, "vectors":
  [{"pts": [[x, y], ...], "pts_num": int, "cls_name": str, "type": int}]}]}``;
* results, ``nuscmap_results.json``: ``{"meta": {"use_camera": ..., "use_lidar": ...},
  "results": [{"sample_token": str, "vectors": [{"pts", "pts_num", "cls_name", "type",
  "confidence_level": float}]}]}``.

``results`` is a *list*, and the official evaluator pairs it with ``GTs`` by position (it
asserts equal lengths), so :func:`write_results` keeps the order it is given (the GT order).
``type`` is the class index in the model's class names; the evaluator selects classes by
``type``, so a file whose ``cls_name`` disagrees with its ``type`` is refused. ``pts_num`` is
written as ``len(pts)`` and, like the evaluator, ignored on reading. Points keep the columns
of the file: (x, y), or (x, y, z) for the Argoverse 2 3-D configs (``code_size=3``).
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from admap.config.constants import MAP_CLASSES
from admap.data.frame import FrameError, MapElement

GT_KEY = "GTs"
RESULTS_KEY = "results"


def _read_json(path, what: str):
    p = Path(path)
    try:
        return json.loads(p.read_text())
    except OSError as exc:
        raise FrameError(str(p), f"cannot read the {what} file ({exc.strerror or exc})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FrameError(str(p), f"the {what} file is not valid JSON ({exc})") from None


def _element(vec, where: str, class_names: Sequence[str], scored: bool) -> MapElement | None:
    if not isinstance(vec, Mapping) or "pts" not in vec or ("cls_name" not in vec and "type" not in vec):
        raise FrameError(where, 'expected {"pts": [[x, y], ...], "pts_num": int, "cls_name": str, "type": int'
                                + (', "confidence_level": float}' if scored else "}"))
    cls = vec.get("cls_name")
    typ = vec.get("type")
    if typ is not None:
        if isinstance(typ, bool) or not isinstance(typ, int) or not 0 <= typ < len(class_names):
            raise FrameError(f"{where}.type", f"expected a class index 0..{len(class_names) - 1}, got {typ!r}")
        if cls is not None and cls != class_names[typ]:
            raise FrameError(f"{where}.cls_name", f"{cls!r} disagrees with type {typ} = {class_names[typ]!r} "
                                                  f"(class names {list(class_names)})")
        cls = class_names[typ]
    elif cls not in class_names:
        raise FrameError(f"{where}.cls_name", f"expected one of {list(class_names)}, got {cls!r}")
    score = None
    if scored:
        score = vec.get("confidence_level")
        if isinstance(score, bool) or not isinstance(score, (int, float)) or not np.isfinite(score):
            raise FrameError(f"{where}.confidence_level", f"expected a finite number, got {score!r}")
    try:
        pts = np.asarray(vec["pts"], dtype=np.float64)
    except (TypeError, ValueError):
        raise FrameError(f"{where}.pts", "expected a list of [x, y] (or [x, y, z]) numbers") from None
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise FrameError(f"{where}.pts", f"expected K x 2 or K x 3 points, got shape {pts.shape}")
    if scored and len(pts) < 2:
        return None
    el = MapElement(str(cls), pts, None if score is None else float(score))
    el.validate(where)
    return el


def _frames(entries, where: str, class_names: Sequence[str], scored: bool) -> dict[str, list[MapElement]]:
    out: dict[str, list[MapElement]] = {}
    for k, entry in enumerate(entries):
        at = f"{where}[{k}]"
        if not isinstance(entry, Mapping) or "sample_token" not in entry or not isinstance(entry.get("vectors"), list):
            raise FrameError(at, 'expected {"sample_token": str, "vectors": [...]}')
        token = str(entry["sample_token"])
        if token in out:
            raise FrameError(f"{at}.sample_token", f"duplicate sample token {token!r}")
        els = [_element(v, f"{at}.vectors[{i}]", class_names, scored) for i, v in enumerate(entry["vectors"])]
        out[token] = [e for e in els if e is not None]
    return out


def gt_from_official(obj, class_names: Sequence[str] = MAP_CLASSES, where: str = "gt") -> dict[str, list[MapElement]]:
    """``{"GTs": [...]}`` -> ``{sample_token: elements}`` in file order."""
    if not isinstance(obj, Mapping) or not isinstance(obj.get(GT_KEY), list):
        raise FrameError(where, f'expected {{"{GT_KEY}": [{{"sample_token": str, "vectors": [...]}}, ...]}} '
                                "(the official nuscenes_map_anns_val.json layout)")
    return _frames(obj[GT_KEY], f"{where}.{GT_KEY}", class_names, scored=False)


def results_from_official(obj, class_names: Sequence[str] = MAP_CLASSES,
                          where: str = "results") -> dict[str, list[MapElement]]:
    """``{"meta", "results": [...]}`` -> ``{sample_token: scored elements}``; predictions with
    fewer than 2 points are dropped (as the evaluator does). A ``results`` object keyed by
    token (``{token: {"vectors": [...]}}``) is read as well."""
    if not isinstance(obj, Mapping) or RESULTS_KEY not in obj:
        raise FrameError(where, f'expected {{"meta": {{...}}, "{RESULTS_KEY}": [{{"sample_token": str, '
                                '"vectors": [...]}}, ...]} (the official nuscmap_results.json layout)')
    res = obj[RESULTS_KEY]
    if isinstance(res, Mapping):
        res = [dict(v, sample_token=k) if isinstance(v, Mapping) else v for k, v in res.items()]
    if not isinstance(res, list):
        raise FrameError(f"{where}.{RESULTS_KEY}", f"expected a list, got {type(res).__name__}")
    return _frames(res, f"{where}.{RESULTS_KEY}", class_names, scored=True)


def _vectors(elements: Sequence[MapElement], class_names: Sequence[str], scored: bool, where: str) -> list[dict]:
    out = []
    for i, e in enumerate(elements):
        if e.cls not in class_names:
            raise FrameError(f"{where}[{i}].class", f"expected one of {list(class_names)}, got {e.cls!r}")
        pts = np.asarray(e.points, dtype=np.float64)
        vec = {"pts": pts.tolist(), "pts_num": int(len(pts)), "cls_name": e.cls, "type": list(class_names).index(e.cls)}
        if scored:
            if e.score is None:
                raise FrameError(f"{where}[{i}].score", "a prediction needs a score")
            vec["confidence_level"] = float(e.score)
        out.append(vec)
    return out


def gt_to_official(frames: Mapping[str, Sequence[MapElement]], class_names: Sequence[str] = MAP_CLASSES) -> dict:
    return {GT_KEY: [{"sample_token": t, "vectors": _vectors(els, class_names, False, f"{GT_KEY}.{t}")}
                     for t, els in frames.items()]}


def results_to_official(frames: Mapping[str, Sequence[MapElement]], class_names: Sequence[str] = MAP_CLASSES,
                        meta: Mapping | None = None) -> dict:
    """The submission object, results in the order of ``frames``; ``meta`` defaults to the
    camera-only modality dict of the official configs."""
    meta = dict(meta) if meta is not None else modality(fusion=False)
    return {"meta": meta, RESULTS_KEY: [{"sample_token": t, "vectors": _vectors(els, class_names, True,
                                                                                 f"{RESULTS_KEY}.{t}")}
                                        for t, els in frames.items()]}


def modality(fusion: bool) -> dict:
    """The configs' ``input_modality`` (what ``_format_bbox`` writes as ``meta``)."""
    return {"use_lidar": bool(fusion), "use_camera": True, "use_radar": False, "use_map": False,
            "use_external": True}


def read_gt(path, class_names: Sequence[str] = MAP_CLASSES) -> dict[str, list[MapElement]]:
    """Read an official GT annotations JSON (``{sample_token: elements}``, file order)."""
    return gt_from_official(_read_json(path, "GT annotations"), class_names, where=str(path))


def read_results(path, class_names: Sequence[str] = MAP_CLASSES) -> dict[str, list[MapElement]]:
    """Read an official submission JSON (``{sample_token: scored elements}``)."""
    return results_from_official(_read_json(path, "results"), class_names, where=str(path))


def _write_json(path, obj) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(obj))
    tmp.replace(p)
    return p


def write_gt(path, frames: Mapping[str, Sequence[MapElement]], class_names: Sequence[str] = MAP_CLASSES) -> Path:
    return _write_json(path, gt_to_official(frames, class_names))


def write_results(path, frames: Mapping[str, Sequence[MapElement]], class_names: Sequence[str] = MAP_CLASSES,
                  meta: Mapping | None = None) -> Path:
    """Write the submission JSON (atomically: a temporary file renamed into place)."""
    return _write_json(path, results_to_official(frames, class_names, meta))
