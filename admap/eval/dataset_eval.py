"""Evaluate an exported model directory on a dataset, frame by frame, resumably.

Each frame goes through the same crossings as the service and the FPS harness: a reader
(:mod:`admap.data.nuscenes`, :mod:`admap.data.av2` or the synthetic generator) gives a
:class:`~admap.data.frame.SensorFrame`, :func:`admap.deploy.frame_inputs.frame_inputs` turns it
into deploy inputs, a backend of :mod:`admap.deploy.runtime` runs them and
:func:`admap.deploy.elements.elements_for` decodes the outputs. The predictions are scored
with :func:`admap.eval.chamfer_ap.evaluate` and can be written as the official submission JSON
(:mod:`admap.data.official_format`).

Resuming: with a results path, every finished frame is appended to a journal next to it
(``<results>.frames.jsonl``: a header line naming the model, backend and data, then one line
per frame with its predictions, its GT when the data has no GT file, and its stage times).
A rerun with the same arguments skips the frames already there; a journal written for another
model or dataset is refused rather than mixed in. A half-written last line (an interrupted
write) is dropped and that frame is run again.

Speed: frames/s over the frames run in this call, and the mean milliseconds per stage
(read, preprocess, inference, decode).
"""
from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from admap.config.presets import ADMapConfig
from admap.data.frame import FrameError, MapElement, SensorFrame
from admap.deploy.runtime import ModelDir, ModelDirError, open_backend

STAGES = ("read", "preprocess", "inference", "decode")
JOURNAL_SUFFIX = ".frames.jsonl"


@dataclass
class Source:
    """Frames to evaluate: ``ids`` in order, ``load(id)`` -> frame, and the GT by id
    (``None``: each frame carries its own GT in ``frame.gt``)."""

    name: str
    ids: list[str]
    load: Callable[[str], SensorFrame]
    gt: dict[str, list[MapElement]] | None = None
    describe: dict = field(default_factory=dict)


def _keep(elements: Iterable[MapElement], class_names: Sequence[str]) -> list[MapElement]:
    return [e for e in elements if e.cls in class_names]


def synthetic_source(seed: int, count: int) -> Source:
    """``count`` frames of :func:`admap.data.synthetic.generate_frame` ``(seed, 0..count-1)``."""
    from admap.data.synthetic import generate_frame

    ids = [f"synth_{seed}_{k:04d}" for k in range(count)]
    index = {fid: k for k, fid in enumerate(ids)}
    return Source("synthetic", ids, lambda fid: generate_frame(seed, index[fid], frame_id=fid),
                  describe={"kind": "synthetic", "seed": int(seed), "count": int(count)})


def frames_source(frames: Sequence[SensorFrame], name: str = "frames") -> Source:
    """In-memory frames with their GT (tests, notebooks)."""
    by_id = {f.frame_id: f for f in frames}
    if len(by_id) != len(frames):
        raise FrameError("frames", "frame ids must be unique")
    return Source(name, list(by_id), by_id.__getitem__, describe={"kind": name, "ids": list(by_id)})


def _gt_source(name: str, dataset, gt_path, cfg: ADMapConfig, describe: dict) -> Source:
    from admap.data.official_format import read_gt

    gt = read_gt(gt_path, cfg.class_names)
    known = set(dataset.tokens)
    missing = [t for t in gt if t not in known]
    if missing:
        raise FrameError(str(gt_path), f"{len(missing)} GT sample tokens are not in the info file "
                                       f"{dataset.info_path} (first: {missing[:3]})")
    return Source(name, list(gt), lambda t: dataset.frame(t, with_points=cfg.fusion), gt=gt, describe=describe)


def nuscenes_source(root, info, gt_path, cfg: ADMapConfig, sweeps_num: int | None = None,
                    camera2ego: str = "sensor2ego") -> Source:
    """The samples of the GT file ``gt_path``, read from the nuScenes ``info`` pickle under ``root``."""
    from admap.data.nuscenes import SWEEPS_NUM, NuScenesDataset

    sweeps = SWEEPS_NUM if sweeps_num is None else sweeps_num
    ds = NuScenesDataset(root, info, camera_names=cfg.camera_names, sweeps_num=sweeps, camera2ego=camera2ego)
    return _gt_source("nuscenes", ds, gt_path, cfg, {"kind": "nuscenes", "info": str(Path(info).resolve()),
                                                     "gt": str(Path(gt_path).resolve()), "sweeps": sweeps,
                                                     "camera2ego": camera2ego})


def av2_source(root, info, gt_path, cfg: ADMapConfig) -> Source:
    """The samples of the GT file ``gt_path``, read from the Argoverse 2 ``info`` pickle under ``root``."""
    from admap.data.av2 import AV2Dataset

    ds = AV2Dataset(root, info, camera_names=cfg.camera_names)
    return _gt_source("av2", ds, gt_path, cfg, {"kind": "av2", "info": str(Path(info).resolve()),
                                                "gt": str(Path(gt_path).resolve())})


# ----------------------------------------------------------------------------- journal

def journal_path(results) -> Path:
    p = Path(results)
    return p.with_name(p.name + JOURNAL_SUFFIX)


def _elements_json(elements: Sequence[MapElement]) -> list[dict]:
    return [{"class": e.cls, "points": np.asarray(e.points, dtype=float).tolist(),
             **({"score": float(e.score)} if e.score is not None else {})} for e in elements]


def _elements(objs, where: str) -> list[MapElement]:
    return [MapElement.from_json(o, f"{where}[{i}]") for i, o in enumerate(objs)]


def read_journal(path: Path, header: dict) -> dict[str, dict]:
    """The frame records of the journal at ``path`` (empty when there is none); refuses a
    journal whose header differs from ``header``."""
    if not path.exists():
        return {}
    lines = path.read_text().splitlines()
    records: dict[str, dict] = {}
    for n, line in enumerate(lines):
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            if n == len(lines) - 1:
                break
            raise FrameError(str(path), f"line {n + 1} is not valid JSON; delete the journal to start over") from None
        if n == 0:
            if obj.get("header") != header:
                raise FrameError(str(path), "this journal was written for another model, backend or dataset "
                                            f"({obj.get('header')}); delete it or choose another --results path")
            continue
        if not isinstance(obj, dict) or "id" not in obj or not isinstance(obj.get("pred"), list):
            raise FrameError(str(path), f'line {n + 1}: expected {{"id", "pred", "timing_ms"}}; '
                                        "delete the journal to start over")
        records[str(obj["id"])] = obj
    return records


class Journal:
    """Append-only JSON lines, flushed per frame."""

    def __init__(self, path: Path, header: dict, records: Mapping[str, dict]):
        path.parent.mkdir(parents=True, exist_ok=True)
        lines = [json.dumps({"header": header})] + [json.dumps(r) for r in records.values()]
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("\n".join(lines) + "\n")
        tmp.replace(path)
        self.file = open(path, "a")

    def append(self, record: dict) -> None:
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()

    def close(self) -> None:
        self.file.close()


# ----------------------------------------------------------------------------- the loop

def open_model(model_dir) -> tuple[ModelDir, ADMapConfig]:
    md = ModelDir.open(model_dir)
    try:
        cfg = ADMapConfig.from_dict(md.manifest["config"])
    except (TypeError, ValueError, KeyError) as exc:
        raise ModelDirError(f"{md.path}/manifest.json: config is not usable ({exc})") from None
    return md, cfg


def speed_summary(timings: Sequence[Mapping[str, float]], wall_s: float) -> dict:
    """frames/s and the per-stage split of the frames timed in this run."""
    n = len(timings)
    stage_ms = {s: float(np.mean([t[s] for t in timings])) if n else None for s in STAGES}
    total = sum(v for v in stage_ms.values() if v is not None)
    return {"frames": n, "wall_s": round(wall_s, 3), "frames_per_s": n / wall_s if n and wall_s > 0 else None,
            "stage_ms": stage_ms,
            "stage_ms_median": {s: float(np.median([t[s] for t in timings])) if n else None for s in STAGES},
            "stage_share": {s: (v / total if total else None) for s, v in stage_ms.items() if v is not None}}


def evaluate_source(model_dir, source: Source, backend: str = "ort", threads: int | None = None,
                    limit: int | None = None, results=None, progress: bool = True,
                    score_threshold: float = 0.0) -> dict:
    """Run the model on ``source`` (first ``limit`` frames), score it, write ``results``
    (official submission JSON) and return ``{"report", "speed", ...}``."""
    from tqdm import tqdm

    from admap.data.official_format import modality, write_results
    from admap.deploy.elements import elements_for
    from admap.deploy.frame_inputs import frame_inputs
    from admap.eval.chamfer_ap import evaluate

    md, cfg = open_model(model_dir)
    ids = source.ids if limit is None else source.ids[:max(0, int(limit))]
    header = {"model_id": md.manifest.get("model_id"), "model_files": {k: v.get("sha256") for k, v in
                                                                       sorted(md.manifest["files"].items())},
              "backend": backend, "score_threshold": score_threshold, "data": source.describe}
    jpath = journal_path(results) if results is not None else None
    records = read_journal(jpath, header) if jpath is not None else {}
    todo = [i for i in ids if i not in records]
    journal = Journal(jpath, header, records) if jpath is not None else None
    be = open_backend(md, backend, threads) if todo else None
    timings = []
    t_start = time.perf_counter()
    try:
        bar = tqdm(todo, desc=f"evaluate {source.name}", unit="frame", disable=not progress, dynamic_ncols=True,
                   initial=0, total=len(todo))
        for fid in bar:
            t0 = time.perf_counter()
            frame = source.load(fid)
            t1 = time.perf_counter()
            arrays = frame_inputs(frame, cfg).arrays
            t2 = time.perf_counter()
            outputs = be.run(arrays)
            t3 = time.perf_counter()
            elements = elements_for(cfg, outputs, score_threshold)
            t4 = time.perf_counter()
            timing = {"read": (t1 - t0) * 1e3, "preprocess": (t2 - t1) * 1e3, "inference": (t3 - t2) * 1e3,
                      "decode": (t4 - t3) * 1e3}
            record = {"id": fid, "pred": _elements_json(elements), "timing_ms": timing}
            if source.gt is None:
                record["gt"] = _elements_json(_keep(frame.gt or [], cfg.class_names))
            records[fid] = record
            timings.append(timing)
            if journal is not None:
                journal.append(record)
            bar.set_postfix(fps=f"{len(timings) / (time.perf_counter() - t_start):.2f}")
    finally:
        if journal is not None:
            journal.close()
    wall = time.perf_counter() - t_start
    preds = {i: _elements(records[i]["pred"], f"{i}.pred") for i in ids}
    if source.gt is not None:
        gts = {i: source.gt[i] for i in ids}
    else:
        gts = {i: _elements(records[i]["gt"], f"{i}.gt") for i in ids}
    report = evaluate(preds, gts, classes=cfg.class_names)
    if results is not None:
        meta = dict(modality(cfg.fusion), model_id=md.manifest.get("model_id"), backend=backend)
        write_results(results, preds, cfg.class_names, meta=meta)
    return {"report": report, "speed": speed_summary(timings, wall), "frames": len(ids),
            "resumed": len(ids) - len(todo), "model_id": md.manifest.get("model_id"), "backend": backend,
            "data": source.describe, "predictions": preds,
            "results": None if results is None else str(results),
            "journal": None if jpath is None else str(jpath)}


def iter_speed(speed: Mapping) -> Iterable[str]:
    """Human-readable lines of :func:`speed_summary`."""
    if not speed["frames"]:
        yield "speed: no frame was run in this call (all resumed)"
        return
    yield f"speed: {speed['frames_per_s']:.3f} frames/s over {speed['frames']} frames ({speed['wall_s']:.1f} s)"
    yield "  mean " + ", ".join(f"{s} {speed['stage_ms'][s]:.1f} ms ({100 * speed['stage_share'][s]:.0f}%)"
                                for s in STAGES)
    yield "  median " + ", ".join(f"{s} {speed['stage_ms_median'][s]:.1f} ms" for s in STAGES)
