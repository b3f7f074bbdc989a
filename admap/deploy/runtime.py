"""Runtime backends over an exported model directory: ONNX Runtime, OpenVINO, TorchScript, eager.

Every backend takes the deploy inputs as a dict of numpy arrays (names and shapes of
``manifest['inputs']``) and returns the outputs as a dict of numpy arrays, so the service
and the benchmarks can swap them freely. Opening a directory verifies its manifest and the
sha256 of every file it lists; nothing from the directory is unpickled.
"""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# the files of an exported model directory (admap.deploy.export and quantize write them)
MANIFEST = "manifest.json"
ONNX_FILE = "1/model.onnx"
ONNX_DATA_FILE = "1/model.onnx.data"
TS_FILE = "model.ts"


class ModelDirError(RuntimeError):
    """The model directory is missing, incomplete or does not match its manifest."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class ModelDir:
    path: Path
    manifest: dict

    @classmethod
    def open(cls, path: str | Path, verify: bool = True) -> ModelDir:
        path = Path(path)
        mpath = path / MANIFEST
        if not path.is_dir():
            raise ModelDirError(f"model directory not found: {path}")
        if not mpath.is_file():
            raise ModelDirError(f"{path}: no {MANIFEST}; not an exported admap model directory "
                                "(make one with export/to_onnx.py)")
        try:
            manifest = json.loads(mpath.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ModelDirError(f"{mpath}: not valid JSON ({exc})") from None
        if manifest.get("format") != "admap-model":
            raise ModelDirError(f"{mpath}: format {manifest.get('format')!r} is not 'admap-model'")
        for key in ("inputs", "outputs", "files", "config", "class_names", "camera_names", "onnx"):
            if key not in manifest:
                raise ModelDirError(f"{mpath}: missing {key!r}")
        md = cls(path, manifest)
        if verify:
            md.verify()
        return md

    def verify(self) -> None:
        for name, info in self.manifest["files"].items():
            f = self.path / name
            if not f.is_file():
                raise ModelDirError(f"{self.path}: {name} listed in the manifest is missing")
            if sha256_file(f) != info.get("sha256"):
                raise ModelDirError(f"{self.path}: {name} does not match its sha256 in the manifest "
                                    "(modified or from another export)")

    def file(self, key: str) -> Path:
        return self.path / self.manifest[key]["file"]

    @property
    def input_names(self) -> list[str]:
        return [s["name"] for s in self.manifest["inputs"]]

    @property
    def output_names(self) -> list[str]:
        return [s["name"] for s in self.manifest["outputs"]]


def _threads(threads: int | None) -> int:
    return threads or int(os.environ.get("ADMAP_THREADS", 0)) or (os.cpu_count() or 1)


def cpu_flags() -> set[str]:
    """The CPU's feature flags (``/proc/cpuinfo``); empty where unknown."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _onnx_path(model: ModelDir | Path) -> Path:
    return model.file("onnx") if isinstance(model, ModelDir) else Path(model)


class OrtBackend:
    """ONNX Runtime, CPU provider, all graph optimisations on.

    Memory: :data:`ORT_MEMORY_OPTIONS` (see there) are applied to every session.
    ``spin=False`` stops the intra-op threads from busy-waiting after a run, so that work
    done between runs (other backends timed side by side) gets the cores."""

    name = "ort"

    def __init__(self, model: ModelDir | Path, threads: int | None = None, spin: bool = True,
                 profile: str | None = None):
        """``model``: an opened model directory, or the path of an ONNX file (the exporter's
        parity gate runs the graph before the directory has its manifest). ``profile``: a
        file prefix for ONNX Runtime's per-node profile (the harness's stage table)."""
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.intra_op_num_threads = _threads(threads)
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
        self.session = ort.InferenceSession(str(_onnx_path(model)), so, providers=["CPUExecutionProvider"])
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = self.session.run(None, {k: np.ascontiguousarray(inputs[k]) for k in self.input_names})
        return dict(zip(self.output_names, out))


class OpenVinoBackend:
    """OpenVINO CPU plugin over the same ONNX graph (optional extra ``openvino``).

    fp32 inference precision is asked for explicitly: on CPUs with AVX-512 BF16 / AMX the
    plugin would otherwise run in bf16, which is a precision choice, not a backend one. One
    stream, latency hint, ``threads`` inference threads."""

    name = "openvino"

    def __init__(self, model: ModelDir | Path, threads: int | None = None, precision: str = "f32"):
        import openvino as ov

        core = ov.Core()
        config = {"INFERENCE_NUM_THREADS": _threads(threads), "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
                  "INFERENCE_PRECISION_HINT": precision}
        self.compiled = core.compile_model(core.read_model(str(_onnx_path(model))), "CPU", config)
        self.request = self.compiled.create_infer_request()
        self.input_names = [p.get_any_name() for p in self.compiled.inputs]
        self.output_names = [p.get_any_name() for p in self.compiled.outputs]

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        res = self.request.infer({k: np.ascontiguousarray(inputs[k]) for k in self.input_names})
        return {name: np.array(res[port]) for name, port in zip(self.output_names, self.compiled.outputs)}


class TorchBackend:
    """Shared numpy-in/numpy-out wrapper: subclasses set the names and implement ``_call``."""

    input_names: list[str]
    output_names: list[str]

    def _call(self, *args):
        raise NotImplementedError

    def run(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        import torch

        args = [torch.from_numpy(np.ascontiguousarray(inputs[k])) for k in self.input_names]
        with torch.inference_mode():
            out = self._call(*args)
        return {k: v.numpy() for k, v in zip(self.output_names, out)}


class TorchScriptBackend(TorchBackend):
    """The exported ``model.ts``; needs only torch."""

    name = "ts"

    def __init__(self, model: ModelDir | Path, threads: int | None = None,
                 input_names: list[str] | None = None, output_names: list[str] | None = None):
        """``model``: an opened model directory, or the path of a TorchScript file with its
        ``input_names`` / ``output_names``."""
        import torch

        torch.set_num_threads(_threads(threads))
        if isinstance(model, ModelDir):
            path, input_names, output_names = model.file("torchscript"), model.input_names, model.output_names
        elif input_names is None or output_names is None:
            raise ValueError("a TorchScript file needs its input_names and output_names")
        else:
            path = Path(model)
        self.module = torch.jit.load(str(path), map_location="cpu").eval()
        self.input_names, self.output_names = list(input_names), list(output_names)

    def _call(self, *args):
        return self.module(*args)


class EagerBackend(TorchBackend):
    """The admap PyTorch model itself (stripped deploy model unless given otherwise)."""

    name = "torch"

    def __init__(self, model, threads: int | None = None):
        import torch

        from admap.deploy.strip import DeployModule, set_exportable

        torch.set_num_threads(_threads(threads))
        # eager PyTorch runs the eager formulation; a stripped model comes in the export one
        # (switched in place: the backend owns the model it is given)
        self.module = DeployModule(set_exportable(model, False)).eval()
        self.input_names, self.output_names = self.module.input_names, self.module.output_names

    def _call(self, *args):
        return self.module(*args)


# Session settings of OrtBackend. The CPU arena is off: it keeps the largest activations of a
# frame reserved for good on top of the memory-pattern block, the gigabyte by which ONNX
# Runtime's peak RSS exceeded PyTorch's on nuscenes_fusion. Pre-packed weights stay on: they
# cost next to nothing here and the int8 kernels need them for speed.
ORT_MEMORY_OPTIONS = {"session": {"enable_cpu_mem_arena": False}, "config": {}}

BACKENDS = {"ort": OrtBackend, "ts": TorchScriptBackend, "openvino": OpenVinoBackend}


def open_backend(model_dir: str | Path | ModelDir, backend: str = "ort", threads: int | None = None):
    """A backend over an exported model directory (hashes verified)."""
    md = model_dir if isinstance(model_dir, ModelDir) else ModelDir.open(model_dir)
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {sorted(BACKENDS)}, got {backend!r}")
    return BACKENDS[backend](md, threads)
