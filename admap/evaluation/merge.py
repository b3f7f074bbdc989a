"""``python -m admap.evaluate merge``: the journals of the ``--shard I/N`` slices into one
results file, report and journal, as if one process had run them all.

Refused, with the slice named: journals of different models, backends, score thresholds or
data; a model directory other than the one the slices ran; slices cut from different lists
(another ``N`` or ``--limit``); a slice given twice or frames in two slices (overlapping); a
slice that is absent or has not finished (missing).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from admap.evaluation.dataset_eval import score_records, speed_summary
from admap.evaluation.frame_runner import open_model
from admap.evaluation.journal import Journal, journal_header, journal_path, read_journal_file
from admap.evaluation.shard import Shard
from admap.evaluation.sources import described_ids


class MergeError(ValueError):
    """The slices cannot be merged; the message says which and why."""


def _differences(a: dict, b: dict) -> list[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def merge_slices(model_dir, journals: Sequence, results, gt_path=None) -> dict:
    """Merge the slices' journals (or their results paths) into ``results``; returns the
    report dict of :func:`admap.evaluation.dataset_eval.evaluate_source` (no speed of its
    own: the phase means are those of the slices' frames)."""
    if not journals:
        raise MergeError("merge: expected the journals of every slice, got none")
    md, cfg = open_model(model_dir)
    slices = []
    for given in journals:
        path = journal_path(given)
        header, records = read_journal_file(path)
        if header is None:
            raise MergeError(f"{path}: no such journal (expected a slice's {path.name} written by --shard I/N)")
        if not isinstance(header.get("shard"), dict):
            raise MergeError(f"{path}: not a slice (its header has no shard; it was run without --shard I/N)")
        sh = header["shard"]
        try:
            shard = Shard(sh.get("index"), sh.get("count"))
        except ValueError as exc:
            raise MergeError(f"{path}: header.shard: {exc}") from None
        slices.append((path, header, shard, records))
    path0, header0, shard0, _ = slices[0]
    base = {k: v for k, v in header0.items() if k != "shard"}
    for path, header, shard, _ in slices[1:]:
        diff = _differences(base, {k: v for k, v in header.items() if k != "shard"})
        if diff:
            raise MergeError(f"{path} and {path0} are slices of different runs (they differ in {', '.join(diff)}: "
                             "model, backend, score threshold or data); merge slices of one run only")
        if (shard.count, header["shard"].get("of")) != (shard0.count, header0["shard"].get("of")):
            raise MergeError(f"{path} is slice {shard} of {header['shard'].get('of')} frames, {path0} slice "
                             f"{shard0} of {header0['shard'].get('of')}: slices cut from different lists")
    mine = journal_header(md.manifest, base["backend"], base["score_threshold"], base["data"])
    diff = _differences(mine, base)
    if diff:
        raise MergeError(f"the slices were run with another model than {md.path} (they differ in {', '.join(diff)})")
    by_index: dict[int, Path] = {}
    for path, _, shard, _ in slices:
        if shard.index in by_index:
            raise MergeError(f"overlapping slices: slice {shard} is given twice ({by_index[shard.index]}, {path})")
        by_index[shard.index] = path
    absent = [f"{i}/{shard0.count}" for i in range(shard0.count) if i not in by_index]
    if absent:
        raise MergeError(f"missing slices: {', '.join(absent)} of {shard0.count} (run them with --shard I/N, "
                         "then merge every slice's journal)")
    all_ids, gt = described_ids(base["data"], cfg.class_names, gt_path)
    of = int(header0["shard"].get("of", -1))
    if not 0 <= of <= len(all_ids):
        raise MergeError(f"{path0}: the slices were cut from {of} frames, the data has {len(all_ids)}")
    ids = all_ids[:of]
    merged: dict[str, dict] = {}
    for path, _, shard, records in slices:
        expected = shard.select(ids)
        outside = [i for i in records if i not in set(expected)]
        if outside:
            raise MergeError(f"overlapping slices: {path} (slice {shard}) holds {len(outside)} frames outside its "
                             f"slice (first: {outside[:3]})")
        unfinished = [i for i in expected if i not in records]
        if unfinished:
            raise MergeError(f"missing frames: slice {shard} ({path}) has {len(expected) - len(unfinished)} of "
                             f"{len(expected)} frames (first missing: {unfinished[:3]}); rerun that slice with "
                             "the same arguments to finish it")
        merged.update(records)
    journal = Journal(journal_path(results), base, {i: merged[i] for i in ids})
    journal.close()
    preds, report = score_records(md, cfg, base["backend"], ids, merged, gt, results)
    speed = speed_summary([merged[i] for i in ids], 0.0)
    return {"report": report, "speed": speed, "frames": len(ids), "resumed": 0,
            "model_id": md.manifest.get("model_id"), "backend": base["backend"], "data": base["data"],
            "shard": None, "slices": [str(p) for p, *_ in sorted(slices, key=lambda s: s[2].index)],
            "predictions": preds, "results": str(results), "journal": str(journal_path(results))}
