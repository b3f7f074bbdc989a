"""The per-frame journal beside a results file: what makes a run resumable and shards mergeable.

``<results>.frames.jsonl``: a header line naming the model, backend, score threshold and data
(and the shard, for ``--shard I/N``), then one line per finished frame with its predictions,
its GT when the data has no GT file, its phase times and the worker that ran it. Lines are
appended as frames finish, in any order; records are keyed by frame id, so the results file
is assembled in the data's order whatever that order was. A half-written last line (an
interrupted write) is dropped and that frame is run again.
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from admap.data.frame import FrameError, MapElement

JOURNAL_SUFFIX = ".frames.jsonl"


def journal_path(results) -> Path:
    p = Path(results)
    return p if p.name.endswith(JOURNAL_SUFFIX) else p.with_name(p.name + JOURNAL_SUFFIX)


def journal_header(manifest: Mapping, backend: str, score_threshold: float, data: Mapping,
                   shard: Mapping | None = None) -> dict:
    """What a journal's frames depend on; a journal is resumed or merged only under an equal header."""
    header = {"model_id": manifest.get("model_id"),
              "model_files": {k: v.get("sha256") for k, v in sorted(manifest["files"].items())},
              "backend": backend, "score_threshold": score_threshold, "data": dict(data)}
    if shard is not None:
        header["shard"] = dict(shard)
    return header


def elements_json(elements: Sequence[MapElement]) -> list[dict]:
    return [{"class": e.cls, "points": np.asarray(e.points, dtype=float).tolist(),
             **({"score": float(e.score)} if e.score is not None else {})} for e in elements]


def elements_from_json(objs, where: str) -> list[MapElement]:
    return [MapElement.from_json(o, f"{where}[{i}]") for i, o in enumerate(objs)]


def read_journal_file(path: Path) -> tuple[dict | None, dict[str, dict]]:
    """(header, frame records by id) of the journal at ``path``; ``(None, {})`` when there is none."""
    path = Path(path)
    if not path.exists():
        return None, {}
    lines = path.read_text().splitlines()
    header, records = None, {}
    for n, line in enumerate(lines):
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            if n == len(lines) - 1 and n > 0:
                break
            raise FrameError(str(path), f"line {n + 1} is not valid JSON; delete the journal to start over") from None
        if n == 0:
            if not isinstance(obj, dict) or not isinstance(obj.get("header"), dict):
                raise FrameError(str(path), 'line 1: expected {"header": {...}} (is this a journal?)')
            header = obj["header"]
            continue
        if not isinstance(obj, dict) or "id" not in obj or not isinstance(obj.get("pred"), list):
            raise FrameError(str(path), f'line {n + 1}: expected {{"id", "pred", "timing_ms"}}; '
                                        "delete the journal to start over")
        records[str(obj["id"])] = obj
    return header, records


def read_journal(path: Path, header: Mapping) -> dict[str, dict]:
    """The frame records of the journal at ``path`` (empty when there is none); refuses a
    journal whose header differs from ``header``."""
    found, records = read_journal_file(path)
    if found is not None and found != header:
        raise FrameError(str(path), "this journal was written for another model, backend or dataset "
                                    f"({found}); delete it or choose another --results path")
    return records


class Journal:
    """Append-only JSON lines, flushed per frame; opening rewrites the kept records atomically."""

    def __init__(self, path: Path, header: Mapping, records: Mapping[str, dict]):
        path.parent.mkdir(parents=True, exist_ok=True)
        lines = [json.dumps({"header": dict(header)})] + [json.dumps(r) for r in records.values()]
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("\n".join(lines) + "\n")
        tmp.replace(path)
        self.path = path
        self.file = open(path, "a")

    def append(self, record: Mapping) -> None:
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()

    def close(self) -> None:
        self.file.close()
