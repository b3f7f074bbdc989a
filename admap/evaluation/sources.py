"""Frames to evaluate: the ids in order, a picklable reader, and the GT.

Readers are small picklable objects, not closures, so that a Ray worker receives the paths
and opens the dataset itself (the dataset root must be readable where the worker runs).
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from admap.config.presets import ADMapConfig
from admap.data.frame import FrameError, MapElement, SensorFrame


@dataclass
class Source:
    """``ids`` in order, ``load(id)`` -> frame, and the GT by id (``None``: each frame carries
    its own GT in ``frame.gt``). ``describe`` names the data in journals and reports."""

    name: str
    ids: list[str]
    load: Callable[[str], SensorFrame]
    gt: dict[str, list[MapElement]] | None = None
    describe: dict = field(default_factory=dict)


class SyntheticReader:
    """Frame ``k`` of :func:`admap.data.synthetic.generate_frame` ``(seed, k)`` under the id ``ids[k]``."""

    def __init__(self, seed: int, ids: Sequence[str]):
        self.seed = int(seed)
        self.index = {fid: k for k, fid in enumerate(ids)}

    def __call__(self, fid: str) -> SensorFrame:
        from admap.data.synthetic import generate_frame

        return generate_frame(self.seed, self.index[fid], frame_id=fid)


class FramesReader:
    """In-memory frames by id."""

    def __init__(self, frames: Mapping[str, SensorFrame]):
        self.frames = dict(frames)

    def __call__(self, fid: str) -> SensorFrame:
        return self.frames[fid]


class DatasetReader:
    """Samples of an official info file under a data root, opened on first use in each process
    (pickling keeps the paths and options, not the parsed info file)."""

    def __init__(self, kind: str, root, info, options: Mapping, with_points: bool, dataset=None):
        self.kind, self.root, self.info = kind, str(Path(root).resolve()), str(Path(info).resolve())
        self.options, self.with_points = dict(options), bool(with_points)
        self._dataset = dataset

    def dataset(self):
        if self._dataset is None:
            if self.kind == "nuscenes":
                from admap.data.nuscenes import NuScenesDataset as cls
            else:
                from admap.data.av2 import AV2Dataset as cls
            self._dataset = cls(self.root, self.info, **self.options)
        return self._dataset

    def __getstate__(self):
        return {**self.__dict__, "_dataset": None}

    def __call__(self, fid: str) -> SensorFrame:
        return self.dataset().frame(fid, with_points=self.with_points)


def synthetic_ids(seed: int, count: int) -> list[str]:
    return [f"synth_{seed}_{k:04d}" for k in range(count)]


def synthetic_source(seed: int, count: int) -> Source:
    """``count`` frames of :func:`admap.data.synthetic.generate_frame` ``(seed, 0..count-1)``."""
    ids = synthetic_ids(seed, count)
    return Source("synthetic", ids, SyntheticReader(seed, ids),
                  describe={"kind": "synthetic", "seed": int(seed), "count": int(count)})


def frames_source(frames: Sequence[SensorFrame], name: str = "frames") -> Source:
    """In-memory frames with their GT (tests, notebooks)."""
    by_id = {f.frame_id: f for f in frames}
    if len(by_id) != len(frames):
        raise FrameError("frames", "frame ids must be unique")
    return Source(name, list(by_id), FramesReader(by_id), describe={"kind": name, "ids": list(by_id)})


def _gt_source(reader: DatasetReader, gt_path, cfg: ADMapConfig, describe: dict) -> Source:
    from admap.data.official_format import read_gt

    dataset = reader.dataset()
    gt = read_gt(gt_path, cfg.class_names)
    known = set(dataset.tokens)
    missing = [t for t in gt if t not in known]
    if missing:
        raise FrameError(str(gt_path), f"{len(missing)} GT sample tokens are not in the info file "
                                       f"{dataset.info_path} (first: {missing[:3]})")
    return Source(reader.kind, list(gt), reader, gt=gt, describe=describe)


def nuscenes_source(root, info, gt_path, cfg: ADMapConfig, sweeps_num: int | None = None,
                    camera2ego: str = "sensor2ego", sweep_choice: str = "first",
                    sweep_seed: int | None = None) -> Source:
    """The samples of the GT file ``gt_path``, read from the nuScenes ``info`` pickle under ``root``
    (``sweep_choice="random"``: the official configs' draw of the sweeps, seeded per sample by
    ``sweep_seed``; the dataset description names it, so journals of either choice never mix)."""
    from admap.data.nuscenes import SWEEPS_NUM

    sweeps = SWEEPS_NUM if sweeps_num is None else sweeps_num
    choice = {} if sweep_choice == "first" else {"sweep_choice": sweep_choice, "sweep_seed": sweep_seed}
    reader = DatasetReader("nuscenes", root, info, {"camera_names": tuple(cfg.camera_names), "sweeps_num": sweeps,
                                                    "camera2ego": camera2ego,
                                                    "point_cloud_range": tuple(cfg.lidar_range), **choice},
                           with_points=cfg.fusion)
    return _gt_source(reader, gt_path, cfg, {"kind": "nuscenes", "info": str(Path(info).resolve()),
                                             "gt": str(Path(gt_path).resolve()), "sweeps": sweeps,
                                             "camera2ego": camera2ego, **choice})


def av2_source(root, info, gt_path, cfg: ADMapConfig) -> Source:
    """The samples of the GT file ``gt_path``, read from the Argoverse 2 ``info`` pickle under ``root``."""
    reader = DatasetReader("av2", root, info, {"camera_names": tuple(cfg.camera_names),
                                               "point_cloud_range": tuple(cfg.lidar_range)}, with_points=cfg.fusion)
    return _gt_source(reader, gt_path, cfg, {"kind": "av2", "info": str(Path(info).resolve()),
                                             "gt": str(Path(gt_path).resolve())})


def described_ids(describe: Mapping, class_names: Sequence[str],
                  gt_path=None) -> tuple[list[str], dict[str, list[MapElement]] | None]:
    """The ids (and GT, when the data has a GT file) of the data a journal header describes,
    without reading any frame: what :mod:`admap.evaluation.merge` needs. ``gt_path`` replaces
    the GT path recorded in the header (the file moved)."""
    kind = describe.get("kind")
    if kind == "synthetic":
        return synthetic_ids(describe["seed"], describe["count"]), None
    if kind in ("nuscenes", "av2"):
        from admap.data.official_format import read_gt

        gt = read_gt(gt_path or describe["gt"], class_names)
        return list(gt), gt
    if isinstance(describe.get("ids"), list):
        return [str(i) for i in describe["ids"]], None
    raise FrameError("header.data", f"expected a synthetic, nuscenes, av2 or in-memory frames source, got {kind!r}")
