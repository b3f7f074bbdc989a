"""Evaluate an exported model directory on a dataset, frame by frame, resumably.

The driver reads the journal (:mod:`admap.evaluation.journal`), hands the frames still to do
to an executor (this process: :func:`~admap.evaluation.frame_runner.run_local`; a Ray actor
pool: :class:`admap.evaluation.ray_pool.RayExecutor`), appends each record to the journal as
it comes back, in whatever order, then assembles the predictions in the data's order, scores
them with :func:`admap.eval.chamfer_ap.evaluate` and writes the official submission JSON
(:mod:`admap.data.official_format`). So the results file does not depend on the executor, the
number of workers or the order they finish in.

Speed: frames/s over the frames run in this call, and the mean milliseconds of each frame
phase (:data:`~admap.evaluation.frame_runner.FRAME_PHASES`), overall and per worker.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence

import numpy as np

from admap.config.presets import ADMapConfig
from admap.deploy.memory import peak_rss_mb
from admap.deploy.runtime import ModelDir
from admap.evaluation.frame_runner import FRAME_PHASES, FrameJob, open_model, run_local
from admap.evaluation.journal import Journal, elements_from_json, journal_header, journal_path, read_journal
from admap.evaluation.shard import Shard
from admap.evaluation.sources import Source

Executor = Callable[[list[str], FrameJob], Iterable[dict]]


def _phase_means(timings: Sequence[Mapping[str, float]], reduce=np.mean) -> dict:
    return {s: float(reduce([t[s] for t in timings])) if timings else None for s in FRAME_PHASES}


def speed_summary(records: Sequence[Mapping], wall_s: float, arrivals: Sequence[float] | None = None) -> dict:
    """frames/s and the per-phase split of the frames run in this call, overall and per worker.
    ``arrivals``: seconds from the start at which each record came back. ``steady_frames_per_s``
    counts from the time every one of the ``m`` workers had returned a frame (the ``m``-th
    record: sessions open, workers started) to the last record."""
    timings = [r["timing_ms"] for r in records]
    n = len(timings)
    stage_ms = _phase_means(timings)
    total = sum(v for v in stage_ms.values() if v is not None)
    workers: dict[str, list] = {}
    for r in records:
        workers.setdefault(str(r.get("worker")), []).append(r)
    m = len({str(r.get("worker")) for r in records})
    steady = None
    if arrivals and n > m and arrivals[-1] > arrivals[m - 1]:
        steady = (n - m) / (arrivals[-1] - arrivals[m - 1])
    return {"frames": n, "wall_s": round(wall_s, 3), "frames_per_s": n / wall_s if n and wall_s > 0 else None,
            "first_record_s": round(arrivals[0], 3) if arrivals else None, "steady_frames_per_s": steady,
            "stage_ms": stage_ms, "stage_ms_median": _phase_means(timings, np.median),
            "stage_share": {s: (v / total if total else None) for s, v in stage_ms.items() if v is not None},
            "per_worker": {w: {"frames": len(rs), "stage_ms": _phase_means([r["timing_ms"] for r in rs]),
                               "cpu_ms": _mean_cpu(rs)} for w, rs in sorted(workers.items())}}


def _mean_cpu(records: Sequence[Mapping]) -> float | None:
    """Mean CPU time of the worker process per frame (all its threads; records of older journals have none)."""
    cpu = [r["cpu_ms"] for r in records if "cpu_ms" in r]
    return float(np.mean(cpu)) if cpu else None


def score_records(md: ModelDir, cfg: ADMapConfig, backend: str, ids: Sequence[str], records: Mapping[str, dict],
                  gt: Mapping | None, results=None) -> tuple[dict, dict]:
    """(predictions by id in ``ids`` order, chamfer AP report); writes the official submission
    JSON to ``results`` when given. ``gt=None``: the GT is in the records."""
    from admap.data.official_format import modality, write_results
    from admap.eval.chamfer_ap import evaluate

    preds = {i: elements_from_json(records[i]["pred"], f"{i}.pred") for i in ids}
    gts = {i: gt[i] for i in ids} if gt is not None else {i: elements_from_json(records[i]["gt"], f"{i}.gt")
                                                          for i in ids}
    report = evaluate(preds, gts, classes=cfg.class_names)
    if results is not None:
        meta = dict(modality(cfg.fusion), model_id=md.manifest.get("model_id"), backend=backend)
        write_results(results, preds, cfg.class_names, meta=meta)
    return preds, report


def evaluate_source(model_dir, source: Source, backend: str = "ort", threads: int | None = None,
                    limit: int | None = None, results=None, progress: bool = True, score_threshold: float = 0.0,
                    shard: Shard | None = None, execute: Executor | None = None,
                    on_record: Callable[[dict], None] | None = None) -> dict:
    """Run the model on ``source`` (its first ``limit`` frames, then slice ``shard`` of those),
    score it, write ``results`` (official submission JSON, with its journal) and return
    ``{"report", "speed", ...}``. ``execute(todo, job)`` runs the frames (default: in this
    process); ``on_record`` sees each record as it is journaled."""
    from tqdm import tqdm

    md, cfg = open_model(model_dir)
    ids = source.ids if limit is None else source.ids[:max(0, int(limit))]
    header = journal_header(md.manifest, backend, score_threshold, source.describe,
                            None if shard is None else shard.describe(len(ids)))
    if shard is not None:
        ids = shard.select(ids)
    jpath = journal_path(results) if results is not None else None
    records = read_journal(jpath, header) if jpath is not None else {}
    todo = [i for i in ids if i not in records]
    journal = Journal(jpath, header, records) if jpath is not None else None
    job = FrameJob(str(md.path), backend, threads, source.load, score_threshold, keep_gt=source.gt is None)
    run = execute if execute is not None else (lambda todo_, job_: run_local(todo_, job_, md))
    pending, done = set(todo), []
    t_start = time.perf_counter()
    arrivals: list[float] = []
    driver_s = 0.0
    try:
        with tqdm(total=len(todo), desc=f"evaluate {source.name}", unit="frame", disable=not progress,
                  dynamic_ncols=True) as bar:
            for record in run(todo, job):
                fid = record["id"]
                if fid not in pending:     # not asked for, or already journaled: never twice
                    continue
                pending.discard(fid)
                t_got = time.perf_counter()
                arrivals.append(t_got - t_start)
                records[fid] = record
                done.append(record)
                if journal is not None:
                    journal.append(record)
                driver_s += time.perf_counter() - t_got
                if on_record is not None:
                    on_record(record)
                bar.update(1)
                bar.set_postfix(fps=f"{len(done) / (time.perf_counter() - t_start):.2f}")
    finally:
        if journal is not None:
            journal.close()
    wall = time.perf_counter() - t_start
    missing = [i for i in ids if i not in records]
    if missing:
        raise RuntimeError(f"the executor returned no record for {len(missing)} frames (first: {missing[:3]})")
    t_score = time.perf_counter()
    preds, report = score_records(md, cfg, backend, ids, records, source.gt, results)
    score_s = time.perf_counter() - t_score
    out = {"report": report, "speed": dict(speed_summary(done, wall, arrivals), score_s=round(score_s, 3),
                                           driver_ms_per_record=driver_s * 1e3 / len(done) if done else None,
                                           driver_peak_rss_mb=round(peak_rss_mb(), 1)), "frames": len(ids),
           "resumed": len(ids) - len(todo), "model_id": md.manifest.get("model_id"), "backend": backend,
           "data": source.describe, "shard": None if shard is None else str(shard), "predictions": preds,
           "results": None if results is None else str(results), "journal": None if jpath is None else str(jpath)}
    summary = getattr(execute, "summary", None)
    if callable(summary):
        out["workers"] = summary()
    return out


def iter_speed(speed: Mapping) -> Iterable[str]:
    """Human-readable lines of :func:`speed_summary`."""
    if not speed["frames"]:
        yield "speed: no frame was run in this call (all resumed)"
        return
    yield f"speed: {speed['frames_per_s']:.3f} frames/s over {speed['frames']} frames ({speed['wall_s']:.1f} s)"
    yield "  mean " + ", ".join(f"{s} {speed['stage_ms'][s]:.1f} ms ({100 * speed['stage_share'][s]:.0f}%)"
                                for s in FRAME_PHASES)
    yield "  median " + ", ".join(f"{s} {speed['stage_ms_median'][s]:.1f} ms" for s in FRAME_PHASES)
    per = speed.get("per_worker") or {}
    if len(per) > 1:
        for w, s in per.items():
            yield f"  worker {w}: {s['frames']} frames, " + ", ".join(f"{p} {s['stage_ms'][p]:.1f} ms"
                                                                     for p in FRAME_PHASES)
