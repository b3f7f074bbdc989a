"""One frame through the model: read, preprocess, inference, decode; the same code in the
single process, in every Ray worker and in every shard.

Each phase is one crossing written once elsewhere: the source's reader gives a
:class:`~admap.data.frame.SensorFrame`, :func:`admap.deploy.frame_inputs.frame_inputs` makes
the deploy inputs, a backend of :mod:`admap.deploy.runtime` runs them and
:func:`admap.deploy.elements.elements_for` decodes the outputs.
"""
from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass

from admap.config.presets import ADMapConfig
from admap.data.frame import FrameError, SensorFrame
from admap.deploy.runtime import ModelDir, ModelDirError, open_backend
from admap.evaluation.journal import elements_json

# the phases of one frame, in order (the keys of every record's "timing_ms")
FRAME_PHASES = ("read", "preprocess", "inference", "decode")


class FrameFailed(FrameError):
    """Frame ``frame_id`` failed in ``phase``; the run stops there (the journal keeps the frames done)."""

    def __init__(self, frame_id: str, phase: str, detail: str):
        super().__init__(f"frame {frame_id}", f"{phase} failed: {detail}")
        self.frame_id, self.phase, self.detail = frame_id, phase, detail

    def __reduce__(self):
        return FrameFailed, (self.frame_id, self.phase, self.detail)


def open_model(model) -> tuple[ModelDir, ADMapConfig]:
    """An exported model directory (opened and verified by :meth:`ModelDir.open`) and its config."""
    md = model if isinstance(model, ModelDir) else ModelDir.open(model)
    try:
        cfg = ADMapConfig.from_dict(md.manifest["config"])
    except (TypeError, ValueError, KeyError) as exc:
        raise ModelDirError(f"{md.path}/manifest.json: config is not usable ({exc})") from None
    return md, cfg


def worker_name() -> str:
    """``host:pid`` of this process (records say where they were run)."""
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass
class FrameJob:
    """What a process needs to run frames (picklable: a Ray worker gets a copy)."""

    model_dir: str
    backend: str
    threads: int | None
    load: Callable[[str], SensorFrame]
    score_threshold: float = 0.0
    keep_gt: bool = False


class FrameRunner:
    """Opens the model and its backend once; :meth:`run` gives one frame's journal record."""

    def __init__(self, job: FrameJob, model: ModelDir | None = None):
        from admap.deploy.elements import OutputError
        from admap.structures.specs import InputError

        self.job = job
        self.md, self.cfg = open_model(model if model is not None else job.model_dir)
        self.backend = open_backend(self.md, job.backend, job.threads)
        self.errors = (FrameError, InputError, OutputError)
        self.worker = worker_name()

    def run(self, fid: str) -> dict:
        from admap.deploy.elements import elements_for
        from admap.deploy.frame_inputs import frame_inputs

        phase = FRAME_PHASES[0]
        cpu0 = time.process_time()
        try:
            t0 = time.perf_counter()
            frame = self.job.load(fid)
            t1 = time.perf_counter()
            phase = FRAME_PHASES[1]
            arrays = frame_inputs(frame, self.cfg).arrays
            t2 = time.perf_counter()
            phase = FRAME_PHASES[2]
            outputs = self.backend.run(arrays)
            t3 = time.perf_counter()
            phase = FRAME_PHASES[3]
            elements = elements_for(self.cfg, outputs, self.job.score_threshold)
            t4 = time.perf_counter()
        except FrameFailed:
            raise
        except self.errors as exc:
            raise FrameFailed(fid, phase, str(exc)) from None
        ms = [(b - a) * 1e3 for a, b in zip((t0, t1, t2, t3), (t1, t2, t3, t4))]
        record = {"id": fid, "pred": elements_json(elements), "timing_ms": dict(zip(FRAME_PHASES, ms)),
                  "cpu_ms": (time.process_time() - cpu0) * 1e3, "worker": self.worker}
        if self.job.keep_gt:
            record["gt"] = elements_json([e for e in frame.gt or [] if e.cls in self.cfg.class_names])
        return record


def run_local(todo: list[str], job: FrameJob, model: ModelDir | None = None):
    """The single-process executor: ``todo`` in order, in this process."""
    if not todo:
        return
    runner = FrameRunner(job, model)
    for fid in todo:
        yield runner.run(fid)
