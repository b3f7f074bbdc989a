"""A six-frame tiny nuScenes set (official layout) and the single-process reference run on it."""
from __future__ import annotations

import json
from pathlib import Path

from admap.evaluation.dataset_eval import evaluate_source
from admap.evaluation.frame_runner import open_model
from admap.evaluation.journal import journal_path
from admap.evaluation.sources import nuscenes_source
from tests.data.tiny_datasets import TinyDataset, synthetic_frames, write_nuscenes

FRAMES = 6


def six_frames(root: Path) -> TinyDataset:
    return write_nuscenes(root, list(synthetic_frames(1000, FRAMES)))


def source(model, tiny: TinyDataset):
    _, cfg = open_model(model)
    return nuscenes_source(tiny.root, tiny.info, tiny.gt, cfg)


def reference(model, tiny: TinyDataset, out: Path) -> dict:
    """The single-process run (one thread) with its results file."""
    res = evaluate_source(model, source(model, tiny), threads=1, progress=False, results=out / "reference.json")
    res["path"] = out / "reference.json"
    res["bytes"] = res["path"].read_bytes()
    return res


def journal_ids(results) -> list[str]:
    """The frame ids of a journal's records, in file order (the header line left out)."""
    lines = journal_path(results).read_text().splitlines()
    return [json.loads(line)["id"] for line in lines[1:]]
