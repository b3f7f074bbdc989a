"""A model directory as a Triton Inference Server model-repository entry.

:func:`triton_config` writes the ``config.pbtxt`` for Triton's onnxruntime backend from
:mod:`admap.structures.specs`; :func:`check_triton_entry` checks a directory against the rules
Triton applies when it loads a model from a repository:

* the configured ``name``, when given, equals the directory's name (Triton refuses the
  model otherwise; with no name Triton uses the directory's name);
* at least one version subdirectory: numerically named, no leading zero (Triton ignores
  any other subdirectory), holding the model file (``default_model_filename``, else the
  backend's default, ``model.onnx`` for onnxruntime);
* a known backend / platform, consistent with each other;
* ``max_batch_size: 0``: the exported graph's shapes already hold the batch dimension of 1,
  so Triton must not prepend one;
* every input and output has a name, a data type and dims (positive, or -1 for dynamic),
  and no two share a name.
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

from admap.config.presets import ADMapConfig
from admap.structures.cell_plan import plan_specs
from admap.structures.specs import input_specs, output_specs

CONFIG_FILE = "config.pbtxt"
DEFAULT_FILENAME = "model.onnx"
_TRITON_TYPES = {"float32": "TYPE_FP32", "int64": "TYPE_INT64", "int32": "TYPE_INT32"}
# backend -> (platforms it serves, default model file names)
_BACKENDS = {
    "onnxruntime": (("onnxruntime_onnx",), ("model.onnx",)),
    "pytorch": (("pytorch_libtorch",), ("model.pt",)),
    "tensorrt": (("tensorrt_plan",), ("model.plan",)),
    "tensorflow": (("tensorflow_graphdef", "tensorflow_savedmodel"), ("model.graphdef", "model.savedmodel")),
    "openvino": ((), ("model.xml",)),
    "python": ((), ("model.py",)),
}
_PLATFORM_FILES = {"onnxruntime_onnx": "model.onnx", "pytorch_libtorch": "model.pt", "tensorrt_plan": "model.plan",
                   "tensorflow_graphdef": "model.graphdef", "tensorflow_savedmodel": "model.savedmodel"}


def triton_config(cfg: ADMapConfig, name: str | None) -> str:
    """Triton model configuration (text protobuf) for the onnxruntime backend.

    ``name`` must be the name of the model-repository directory the config goes into;
    ``None`` leaves the name out, and Triton then takes the directory's name. The inputs are
    the graph's: the sensor inputs and the LSS cell plan, which a Triton client makes from the
    directory's geometry graph (``admap.deploy.geometry.GeometryPlanner``).
    """
    def dims(shape):
        return ", ".join(str(d) if isinstance(d, int) else "-1" for d in shape)

    lines = [] if name is None else [f'name: "{name}"']
    lines += ['backend: "onnxruntime"', "max_batch_size: 0"]
    for kind, specs in (("input", input_specs(cfg) + plan_specs(cfg)), ("output", output_specs(cfg))):
        lines.append(f"{kind} [")
        body = [f'  {{\n    name: "{s.name}"\n    data_type: {_TRITON_TYPES[s.dtype]}\n'
                f'    dims: [ {dims(s.shape)} ]\n  }}' for s in specs]
        lines.append(",\n".join(body))
        lines.append("]")
    lines += ["instance_group [", "  {", "    count: 1", "    kind: KIND_CPU", "  }", "]",
              f'default_model_filename: "{DEFAULT_FILENAME}"']
    return "\n".join(lines) + "\n"


_PB2 = None


def model_config_pb2():
    """tritonclient's ``model_config_pb2`` module.

    ``tritonclient.grpc``'s package ``__init__`` needs the ``grpc`` extra even though the
    generated proto module does not; without the extra the module is loaded from its file.
    """
    global _PB2
    if _PB2 is not None:
        return _PB2
    try:
        from tritonclient.grpc import model_config_pb2 as pb2
    except (ImportError, RuntimeError):
        spec = importlib.util.find_spec("tritonclient")
        if spec is None or not spec.submodule_search_locations:
            raise ImportError("tritonclient is not installed (pip install tritonclient)") from None
        path = Path(next(iter(spec.submodule_search_locations))) / "grpc" / "model_config_pb2.py"
        if not path.is_file():
            raise ImportError(f"tritonclient has no {path.name}") from None
        mod_spec = importlib.util.spec_from_file_location("_admap_triton_model_config_pb2", path)
        pb2 = importlib.util.module_from_spec(mod_spec)
        sys.modules[mod_spec.name] = pb2
        mod_spec.loader.exec_module(pb2)
    _PB2 = pb2
    return pb2


def parse_config(text: str):
    """``config.pbtxt`` text -> ``ModelConfig`` message (raises ``text_format.ParseError``)."""
    from google.protobuf import text_format

    return text_format.Parse(text, model_config_pb2().ModelConfig())


def _is_version_dir(p: Path) -> bool:
    return p.is_dir() and p.name.isdigit() and p.name.isascii() and not p.name.startswith("0")


def _check_tensors(pb2, kind: str, tensors, problems: list[str]) -> None:
    if not tensors:
        problems.append(f"no {kind}s configured")
    seen: set[str] = set()
    for i, t in enumerate(tensors):
        label = f"{kind} {i} ({t.name!r})" if t.name else f"{kind} {i}"
        if not t.name:
            problems.append(f"{label}: has no name")
        elif t.name in seen:
            problems.append(f"{label}: name {t.name!r} used by more than one {kind}")
        seen.add(t.name)
        if t.data_type == pb2.TYPE_INVALID:
            problems.append(f"{label}: data_type missing or TYPE_INVALID")
        if not t.dims:
            problems.append(f"{label}: no dims")
        bad = [d for d in t.dims if d == 0 or d < -1]
        if bad:
            problems.append(f"{label}: dims {list(t.dims)} must be positive or -1 (dynamic), got {bad}")


def check_triton_entry(model_dir: str | Path, admap_model: bool = True) -> list[str]:
    """Problems that would stop Triton from loading ``model_dir`` as a model-repository
    entry served by :func:`triton_config`'s backend; an empty list when there are none.
    ``admap_model``: the entry is an exported admap directory, verified first as every consumer
    verifies it (:meth:`admap.deploy.model_dir.ModelDir.open`); False checks only Triton's rules."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        return [f"{model_dir}: not a directory"]
    if admap_model:
        from admap.deploy.model_dir import ModelDir, ModelDirError

        try:
            ModelDir.open(model_dir)
        except ModelDirError as exc:
            return [str(exc)]
    cfg_path = model_dir / CONFIG_FILE
    if not cfg_path.is_file():
        return [f"{CONFIG_FILE}: missing in {model_dir}"]
    from google.protobuf import text_format

    pb2 = model_config_pb2()
    try:
        config = text_format.Parse(cfg_path.read_text(), pb2.ModelConfig())
    except (text_format.ParseError, UnicodeDecodeError) as exc:
        return [f"{CONFIG_FILE}: does not parse as a Triton ModelConfig: {exc}"]
    problems: list[str] = []
    if config.name and config.name != model_dir.name:
        problems.append(f"name: {config.name!r} differs from the model directory name {model_dir.name!r} "
                        "(Triton requires them equal; leave the name out or rename one)")
    backend, platform = config.backend, config.platform
    if not backend and not platform:
        problems.append("backend/platform: neither is set (expected backend: \"onnxruntime\")")
    elif backend and backend not in _BACKENDS:
        problems.append(f"backend: {backend!r} is not a known Triton backend ({', '.join(sorted(_BACKENDS))})")
    elif platform and platform not in _PLATFORM_FILES and platform != "ensemble":
        problems.append(f"platform: {platform!r} is not a known Triton platform "
                        f"({', '.join(sorted(_PLATFORM_FILES))})")
    elif backend and platform and platform not in _BACKENDS[backend][0]:
        problems.append(f"platform: {platform!r} does not belong to backend {backend!r}")
    if config.max_batch_size != 0:
        problems.append(f"max_batch_size: {config.max_batch_size}, expected 0 (the dims already hold the "
                        "batch dimension; with max_batch_size > 0 Triton prepends another one)")
    _check_tensors(pb2, "input", config.input, problems)
    _check_tensors(pb2, "output", config.output, problems)
    both = {t.name for t in config.input} & {t.name for t in config.output}
    if both - {""}:
        problems.append(f"names used by both an input and an output: {sorted(both - {''})}")
    if config.default_model_filename:
        filenames = (config.default_model_filename,)
    elif backend in _BACKENDS:
        filenames = _BACKENDS[backend][1]
    else:
        filenames = (_PLATFORM_FILES.get(platform, DEFAULT_FILENAME),)
    subdirs = sorted(p for p in model_dir.iterdir() if p.is_dir())
    versions = [p for p in subdirs if _is_version_dir(p)]
    if not versions:
        ignored = [p.name for p in subdirs if p.name != "configs"]
        problems.append("version directory: none (Triton needs a numerically named subdirectory without a "
                        "leading zero, e.g. 1/" + (f"; ignored: {', '.join(ignored)}" if ignored else "") + ")")
    if platform != "ensemble":
        for v in versions:
            if not any((v / f).exists() for f in filenames):
                problems.append(f"model file: {v.name}/{filenames[0]} missing "
                                f"(default_model_filename {filenames[0]!r})")
    policy = config.version_policy
    if policy.WhichOneof("policy_choice") == "specific":
        have = {int(v.name) for v in versions}
        missing = [n for n in policy.specific.versions if n not in have]
        if missing:
            problems.append(f"version_policy: versions {missing} have no version directory")
    return problems
