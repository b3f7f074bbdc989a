"""Torch-free runtime backends over an exported model directory: ONNX Runtime and OpenVINO.

Every backend takes the deploy inputs as a dict of numpy arrays (names and shapes of
``manifest['inputs']``) and returns the outputs as a dict of numpy arrays, so the service
and the benchmarks can swap them freely. :func:`open_backend` opens a directory through
:meth:`ModelDir.open` (every file, hash, spec and bound field checked) and loads torch only
for the TorchScript backend (:mod:`admap.deploy.torch_runtime`): the ONNX Runtime service
never imports it. A directory with a geometry graph feeds its main graph the LSS cell plan
of each frame's calibration through a :class:`~admap.deploy.geometry.GeometryPlanner`
(``geometry_cache``: kept per calibration, or made every frame).
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from admap.deploy.cpu import cpu_flags, num_threads
from admap.deploy.geometry import GeometryPlanner, graph_feeds, ort_cell_index
from admap.deploy.model_dir import MANIFEST, ONNX_DATA_FILE, ONNX_FILE, TS_FILE, ModelDir, ModelDirError, sha256_file
from admap.structures.cell_plan import PLAN_INPUTS

__all__ = ["BACKENDS", "MANIFEST", "ONNX_DATA_FILE", "ONNX_FILE", "TS_FILE", "ModelDir", "ModelDirError",
           "OpenVinoBackend", "OpenVinoInt8Backend", "OrtBackend", "cpu_flags", "geometry_planner", "int8_variant",
           "open_backend", "sha256_file"]


def _onnx_path(model: ModelDir | Path) -> Path:
    return model.file("onnx") if isinstance(model, ModelDir) else Path(model)


def geometry_planner(model: ModelDir, threads: int | None = None, cache: bool = True) -> GeometryPlanner | None:
    """The planner of ``model``'s geometry graph (ONNX Runtime), None for a directory without one."""
    section = model.manifest.get("geometry")
    if section is None:
        return None
    return GeometryPlanner(ort_cell_index(model.file("geometry"), num_threads(threads)), section["plan"], cache=cache)


def _planner(model: ModelDir | Path, threads, geometry, cache: bool, graph_inputs: list[str]) -> GeometryPlanner | None:
    if geometry is None and isinstance(model, ModelDir):
        geometry = geometry_planner(model, threads, cache)
    if geometry is None and set(PLAN_INPUTS) & set(graph_inputs):
        raise ValueError(f"{model}: the graph takes the LSS cell plan {list(PLAN_INPUTS)}; open it through its "
                         "model directory, or pass geometry= (an admap.deploy.geometry.GeometryPlanner)")
    return geometry


class OrtBackend:
    """ONNX Runtime, CPU provider, all graph optimisations on.

    Memory: :data:`ORT_MEMORY_OPTIONS` (see there) are applied to every session.
    ``spin=False`` stops the intra-op threads from busy-waiting after a run, so that work
    done between runs (other backends timed side by side) gets the cores."""

    name = "ort"

    def __init__(self, model: ModelDir | Path, threads: int | None = None, spin: bool = True,
                 profile: str | None = None, optimized: str | None = None,
                 geometry: GeometryPlanner | None = None, geometry_cache: bool = True):
        """``model``: an opened model directory, or the path of an ONNX file with its
        ``geometry`` planner (the exporter's parity gate runs the graph before the directory
        has its manifest). ``profile``: a file prefix for ONNX Runtime's per-node profile;
        ``optimized``: a path to write the optimized graph to, its weights beside it as
        external data (the harness's stage table maps the nodes ONNX Runtime made through it)."""
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.intra_op_num_threads = num_threads(threads)
        so.inter_op_num_threads = 1
        for key, value in ORT_MEMORY_OPTIONS.get("session", {}).items():
            setattr(so, key, value)
        for key, value in ORT_MEMORY_OPTIONS.get("config", {}).items():
            so.add_session_config_entry(key, value)
        if not spin:
            so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if profile:
            so.enable_profiling = True
            so.profile_file_prefix = profile
        if optimized:
            so.optimized_model_filepath = optimized
            # errors only: ONNX Runtime warns that a graph saved at this level suits this CPU alone,
            # and this one is read for its node names on this CPU
            so.log_severity_level = 3
            so.add_session_config_entry("session.optimized_model_external_initializers_file_name",
                                        Path(optimized).name + ".data")
        self.session = ort.InferenceSession(str(_onnx_path(model)), so, providers=["CPUExecutionProvider"])
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.geometry = _planner(model, threads, geometry, geometry_cache, self.input_names)

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        feeds = graph_feeds(self.geometry, inputs)
        out = self.session.run(None, {k: np.ascontiguousarray(feeds[k]) for k in self.input_names})
        return dict(zip(self.output_names, out))


class OpenVinoBackend:
    """OpenVINO CPU plugin over the same ONNX graph (optional extra ``openvino``).

    fp32 inference precision is asked for explicitly: on CPUs with AVX-512 BF16 / AMX the
    plugin would otherwise run in bf16, which is a precision choice, not a backend one. One
    stream, latency hint, ``threads`` inference threads."""

    name = "openvino"

    def __init__(self, model: ModelDir | Path, threads: int | None = None, precision: str = "f32",
                 profile: bool = False, geometry: GeometryPlanner | None = None, geometry_cache: bool = True):
        """``profile``: per-layer performance counters on (``PERF_COUNT``), read with
        ``self.request.get_profiling_info()`` (the harness's stage table); off for serving."""
        import openvino as ov

        core = ov.Core()
        config = {"INFERENCE_NUM_THREADS": num_threads(threads), "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
                  "INFERENCE_PRECISION_HINT": precision}
        if profile:
            config["PERF_COUNT"] = True
        self.compiled = core.compile_model(core.read_model(str(_onnx_path(model))), "CPU", config)
        self.request = self.compiled.create_infer_request()
        self.input_names = [p.get_any_name() for p in self.compiled.inputs]
        self.output_names = [p.get_any_name() for p in self.compiled.outputs]
        self.geometry = _planner(model, threads, geometry, geometry_cache, self.input_names)

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        feeds = graph_feeds(self.geometry, inputs)
        res = self.request.infer({k: np.ascontiguousarray(feeds[k]) for k in self.input_names})
        return {name: np.array(res[port]) for name, port in zip(self.output_names, self.compiled.outputs)}



def int8_variant(model: ModelDir) -> ModelDir:
    """The int8 directory of ``model``: itself when it is one, else the sibling its manifest
    names under ``variants.int8.dir`` (opened and verified)."""
    if model.manifest.get("precision") == "int8":
        return model
    rel = model.manifest.get("variants", {}).get("int8", {}).get("dir")
    if not isinstance(rel, str) or not rel.startswith("../") or "/" in rel[3:] or rel[3:] in ("", ".", ".."):
        raise ModelDirError(f"{model.path}: no int8 directory beside it (variants.int8.dir {rel!r}); export "
                            "with --precision int8")
    return ModelDir.open(model.path.parent / rel[3:])


class OpenVinoInt8Backend(OpenVinoBackend):
    """OpenVINO over the int8 QDQ directory (the one ONNX Runtime's int8 backend runs): the
    plugin fuses each QuantizeLinear / DequantizeLinear pair into its int8 kernels."""

    name = "openvino-int8"

    def __init__(self, model: ModelDir, threads: int | None = None, profile: bool = False,
                 geometry_cache: bool = True):
        super().__init__(int8_variant(model), threads, profile=profile, geometry_cache=geometry_cache)


# Session settings of OrtBackend. The CPU arena is off: it keeps the largest activations of a
# frame reserved for good on top of the memory-pattern block, the gigabyte by which ONNX
# Runtime's peak RSS exceeded PyTorch's on nuscenes_fusion. Pre-packed weights stay on: they
# cost next to nothing here and the int8 kernels need them for speed.
ORT_MEMORY_OPTIONS = {"session": {"enable_cpu_mem_arena": False}, "config": {}}

def _torchscript(model: ModelDir, threads: int | None = None, geometry_cache: bool = True):
    """:class:`admap.deploy.torch_runtime.TorchScriptBackend`, imported by name when asked for:
    this module and the ONNX Runtime / OpenVINO paths never import torch."""
    import importlib

    module = importlib.import_module("admap.deploy.torch_runtime")
    return module.TorchScriptBackend(model, threads, geometry_cache=geometry_cache)


BACKENDS = {"ort": OrtBackend, "ts": _torchscript, "openvino": OpenVinoBackend,
            "openvino-int8": OpenVinoInt8Backend}


def open_backend(model_dir: str | Path | ModelDir, backend: str = "ort", threads: int | None = None,
                 geometry_cache: bool = True):
    """A backend over an exported model directory (opened and verified by :meth:`ModelDir.open`);
    ``geometry_cache``: keep the LSS plan per calibration (off: make it every frame)."""
    md = model_dir if isinstance(model_dir, ModelDir) else ModelDir.open(model_dir)
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {sorted(BACKENDS)}, got {backend!r}")
    return BACKENDS[backend](md, threads, geometry_cache=geometry_cache)
