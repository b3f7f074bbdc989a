"""The LSS cell plan of the deploy graphs, made once per calibration and kept (no torch).

An exported directory holds a geometry graph (``1/geometry.onnx``: calibration -> the cell of
every frustum entry) beside the main graph, which takes the cell plan
(:mod:`admap.structures.cell_plan`) as inputs. :class:`GeometryPlanner` makes the plan of a
frame's calibration and keeps the last few, keyed by a sha256 of the exact dtype, shape and
bytes of every calibration input (:data:`~admap.structures.cell_plan.GEOMETRY_INPUTS`): a
changed calibration, by one bit of one matrix, always plans afresh, and a kept plan is the
one the same calibration makes (the plan is a pure function of those bytes). Every ONNX
backend (ONNX Runtime, OpenVINO, and their int8 variants) feeds its graph through one;
``model.ts`` takes the sensor inputs alone.
"""
from __future__ import annotations

import hashlib
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping

import numpy as np

from admap.structures.cell_plan import GEOMETRY_INPUTS, GEOMETRY_OUTPUT, PLAN_INPUTS, plan_from_layout

__all__ = ["GEOMETRY_FILE", "GeometryPlanner", "calibration_digest", "ort_cell_index"]

GEOMETRY_FILE = "1/geometry.onnx"


def calibration_digest(inputs: Mapping[str, np.ndarray]) -> bytes:
    """sha256 of name, dtype, shape and bytes of every calibration input."""
    h = hashlib.sha256()
    for name in GEOMETRY_INPUTS:
        a = np.ascontiguousarray(inputs[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.digest()


class GeometryPlanner:
    """Plan inputs of a frame: ``cell_index(calibration inputs) -> lss_cell_index`` (the
    geometry graph, on any runtime), then :func:`~admap.structures.cell_plan.plan_cells`.

    ``cache``: keep the plans of the last ``cache_size`` calibrations (off: plan every
    frame, the harness's uncached column). ``hits`` / ``misses`` count lookups;
    ``last_plan_s`` is the time the last plan took to make (geometry graph + planning)."""

    def __init__(self, cell_index: Callable[[dict[str, np.ndarray]], np.ndarray], layout: dict,
                 cache: bool = True, cache_size: int = 4):
        if cache_size < 1:
            raise ValueError(f"cache_size must be >= 1, got {cache_size}")
        self.cell_index, self.layout = cell_index, dict(layout)
        self.cache, self.cache_size = bool(cache), cache_size
        self._plans: OrderedDict[bytes, dict[str, np.ndarray]] = OrderedDict()
        self.hits = self.misses = 0
        self.last_plan_s = 0.0

    def _make(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        t = time.perf_counter()
        index = self.cell_index({k: np.ascontiguousarray(inputs[k]) for k in GEOMETRY_INPUTS})
        plan = plan_from_layout(np.asarray(index), self.layout)
        self.last_plan_s = time.perf_counter() - t
        return plan

    def plan(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The plan inputs for ``inputs``' calibration (kept arrays: read them, do not write)."""
        if not self.cache:
            self.misses += 1
            return self._make(inputs)
        key = calibration_digest(inputs)
        if key in self._plans:
            self._plans.move_to_end(key)
            self.hits += 1
            return self._plans[key]
        self.misses += 1
        plan = self._make(inputs)
        for a in plan.values():
            a.setflags(write=False)
        self._plans[key] = plan
        while len(self._plans) > self.cache_size:
            self._plans.popitem(last=False)
        return plan

    def feeds(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``inputs`` with the plan inputs added: what the main graph takes."""
        plan = self.plan(inputs)
        return {**inputs, **{k: plan[k] for k in PLAN_INPUTS}}


def graph_feeds(planner: GeometryPlanner | None, inputs: Mapping[str, np.ndarray]) -> Mapping[str, np.ndarray]:
    """What a main graph takes: ``inputs`` with ``planner``'s plan inputs added, or ``inputs``
    as they are for a graph that takes no plan (``planner`` None)."""
    return inputs if planner is None else planner.feeds(inputs)


def ort_cell_index(path, threads: int = 1) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
    """The geometry graph at ``path`` as a function, on one ONNX Runtime session (a small
    graph run once per calibration; float32 math, so every backend shares its cells)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, int(threads))
    so.inter_op_num_threads = 1
    so.enable_cpu_mem_arena = False
    session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    out = session.get_outputs()[0].name
    if out != GEOMETRY_OUTPUT:
        raise ValueError(f"{path}: the geometry graph's output is {out!r}, expected {GEOMETRY_OUTPUT!r}")

    def run(inputs: dict[str, np.ndarray]) -> np.ndarray:
        return session.run([out], {k: inputs[k] for k in names})[0]

    return run
