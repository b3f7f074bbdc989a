"""An exported model directory, verified as a unit before anything runs it (no torch, no onnx).

:meth:`ModelDir.open` is the one check every consumer goes through (the service, ``python -m
admap.evaluate``, the FPS harness, the Triton entry's checker, the int8 quantizer): every
file a backend opens is a listed, relative path inside the directory (no absolute path, no
``..``, no symlink out of it) whose sha256 matches the manifest; the graph's own inputs and
outputs equal the manifest's specs (names, element types, ranks, static sizes); and the
manifest fields that give inputs and outputs their meaning (:data:`BOUND_FIELDS`: config,
camera order, preprocessing, class names, ranges, specs) equal the copy the export wrote into
the hashed artifacts (the ONNX graph's ``metadata_props``, an extra file of ``model.ts``).
Any difference is a :class:`ModelDirError` of one line naming the file or field.
:func:`write_manifest` is the one writer of ``manifest.json`` (fp32 and int8 exports).
"""
from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from admap.deploy.onnx_header import ELEM_TYPES, OnnxHeaderError, read_onnx_header

# the files of an exported model directory
MANIFEST = "manifest.json"
ONNX_FILE = "1/model.onnx"
ONNX_DATA_FILE = "1/model.onnx.data"
TS_FILE = "model.ts"
FORMAT = "admap-model"

# manifest fields that drive preprocessing and decoding: bound into the hashed artifacts
BOUND_FIELDS = ("format", "precision", "config_name", "config", "modality", "class_names", "camera_names",
                "inputs", "outputs", "preprocessing", "point_cloud_range", "map_range", "geometry")
BINDING_KEY = "admap.manifest_binding"  # ONNX metadata_props key
TS_BINDING_FILE = "admap_manifest_binding.json"  # model.ts extra file
# present while an export builds a directory (admap.deploy.staging); such a directory is not a model
INCOMPLETE_MARKER = ".export-incomplete"
# manifest sections that name an artifact file (the key "file"; onnx also "external_data")
ARTIFACT_KEYS = ("onnx", "geometry", "torchscript", "triton")


class ModelDirError(RuntimeError):
    """The model directory is missing, incomplete or does not match its manifest."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def binding(manifest: dict) -> str:
    """The canonical JSON of the manifest's :data:`BOUND_FIELDS` (what the artifacts carry)."""
    plain = json.loads(json.dumps({k: manifest.get(k) for k in BOUND_FIELDS}))
    return json.dumps(plain, sort_keys=True, separators=(",", ":"))


def _first_difference(a, b, path: str) -> str:
    """The dotted path of the first place where ``a`` and ``b`` differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k) or (k in a) != (k in b):
                return _first_difference(a.get(k), b.get(k), f"{path}.{k}")
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return _first_difference(x, y, f"{path}[{i}]")
    return path


def _ts_binding(path: Path) -> str | None:
    """The binding stored in a TorchScript archive's extra files (read as the zip it is)."""
    try:
        with zipfile.ZipFile(path) as z:
            for name in z.namelist():
                if PurePosixPath(name).parts[1:] == ("extra", TS_BINDING_FILE):
                    return z.read(name).decode("utf-8")
    except (zipfile.BadZipFile, OSError, UnicodeDecodeError):
        return None
    return None


def _spec_problem(kind: str, spec: dict, info) -> str | None:
    want_type = ELEM_TYPES.get(spec.get("dtype"))
    if want_type is None:
        return f"{kind} {spec.get('name')!r}: manifest dtype {spec.get('dtype')!r} is not a known element type"
    if info.elem_type != want_type:
        got = next((k for k, v in ELEM_TYPES.items() if v == info.elem_type), info.elem_type)
        return f"{kind} {spec['name']!r}: manifest dtype {spec['dtype']}, the graph's is {got}"
    shape = spec.get("shape")
    if not isinstance(shape, list):
        return f"{kind} {spec['name']!r}: manifest shape {shape!r} is not a list"
    if info.dims is None or len(info.dims) != len(shape):
        return (f"{kind} {spec['name']!r}: manifest shape {shape} has rank {len(shape)}, the graph's is "
                f"{'unknown' if info.dims is None else info.dims}")
    for axis, (want, got) in enumerate(zip(shape, info.dims)):
        if isinstance(want, int) and got != want:
            return f"{kind} {spec['name']!r}: manifest shape {shape}, the graph's is {info.dims} (axis {axis})"
        if isinstance(want, str) and isinstance(got, int):
            return (f"{kind} {spec['name']!r}: manifest shape {shape} has a dynamic axis {axis}, the graph's "
                    f"is fixed at {got}")
    return None


@dataclass
class ModelDir:
    path: Path
    manifest: dict

    @classmethod
    def open(cls, path: str | Path, verify: bool = True, building: bool = False) -> ModelDir:
        """Read and (``verify``) check the directory. ``building``: the export's own check of the
        directory it is still building (:data:`INCOMPLETE_MARKER` present)."""
        path = Path(path)
        mpath = path / MANIFEST
        if not path.is_dir():
            raise ModelDirError(f"model directory not found: {path}")
        if (path / INCOMPLETE_MARKER).exists() and not building:
            raise ModelDirError(f"{path}: an unfinished export (killed, failed or still running: "
                                f"{INCOMPLETE_MARKER} is there); not a model directory")
        if not mpath.is_file():
            raise ModelDirError(f"{path}: no {MANIFEST}; not an exported admap model directory "
                                "(make one with export/to_onnx.py)")
        try:
            manifest = json.loads(mpath.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ModelDirError(f"{mpath}: not valid JSON ({exc})") from None
        if not isinstance(manifest, dict):
            raise ModelDirError(f"{mpath}: expected a JSON object")
        if manifest.get("format") != FORMAT:
            raise ModelDirError(f"{mpath}: format {manifest.get('format')!r} is not {FORMAT!r}")
        for key in ("inputs", "outputs", "files", "config", "class_names", "camera_names", "onnx"):
            if key not in manifest:
                raise ModelDirError(f"{mpath}: missing {key!r}")
        md = cls(path, manifest)
        if verify:
            md.verify()
        return md

    # ------------------------------------------------------------------ checks

    def _inside(self, name: object, where: str) -> Path:
        """``name`` as a file inside the directory, or :class:`ModelDirError` naming ``where``."""
        mpath = self.path / MANIFEST
        if not isinstance(name, str) or not name:
            raise ModelDirError(f"{mpath}: {where}: expected a relative file name, got {name!r}")
        pure = PurePosixPath(name)
        if pure.is_absolute() or "\\" in name or ".." in pure.parts or name.startswith("~"):
            raise ModelDirError(f"{mpath}: {where}: {name!r} must be a relative path inside the model "
                                "directory (no absolute path, no '..')")
        f = self.path / name
        root = self.path.resolve()
        try:
            f.resolve().relative_to(root)
        except ValueError:
            raise ModelDirError(f"{mpath}: {where}: {name!r} resolves outside the model directory "
                                f"(a symlink to {f.resolve()})") from None
        return f

    def verify(self) -> None:
        """Every check of the module docstring; raises :class:`ModelDirError`."""
        m, mpath = self.manifest, self.path / MANIFEST
        files = m["files"]
        if not isinstance(files, dict) or not files:
            raise ModelDirError(f"{mpath}: 'files' is empty; every file of the directory must be listed "
                                "with its sha256")
        for name, info in files.items():
            f = self._inside(name, f"files[{name!r}]")
            if not f.is_file():
                raise ModelDirError(f"{self.path}: {name} listed in the manifest is missing")
            if not isinstance(info, dict) or sha256_file(f) != info.get("sha256"):
                raise ModelDirError(f"{self.path}: {name} does not match its sha256 in the manifest "
                                    "(modified or from another export)")
        for key in ARTIFACT_KEYS:
            section = m.get(key)
            if section is None:
                continue
            refs = [("file", section.get("file") if isinstance(section, dict) else None)]
            if key == "onnx" and isinstance(section, dict) and section.get("external_data") is not None:
                refs.append(("external_data", section["external_data"]))
            for field_name, ref in refs:
                self._inside(ref, f"{key}.{field_name}")
                if ref not in files:
                    raise ModelDirError(f"{mpath}: {key}.{field_name} {ref!r} is not listed (with its sha256) "
                                        "in 'files'")
        self._verify_graph()
        if m.get("torchscript") is not None:
            self._verify_torchscript()

    def _verify_graph(self) -> None:
        m = self.manifest
        geometry = m.get("geometry")
        plan_inputs = []
        if geometry is not None:
            if not isinstance(geometry, dict) or not all(k in geometry for k in ("file", "inputs", "outputs", "plan",
                                                                                "plan_inputs")):
                raise ModelDirError(f"{self.path / MANIFEST}: 'geometry' must hold file, inputs, outputs, plan and "
                                    "plan_inputs")
            plan_inputs = list(geometry["plan_inputs"])
        self._verify_onnx(m["onnx"]["file"], list(m["inputs"]) + plan_inputs, m["outputs"])
        if geometry is not None:
            self._verify_onnx(geometry["file"], geometry["inputs"], geometry["outputs"])

    def _verify_onnx(self, name: str, inputs: list, outputs: list) -> None:
        """An ONNX file of the directory: readable, its weights listed, its inputs / outputs
        as the manifest says, its bound fields the manifest's."""
        m, mpath = self.manifest, self.path / MANIFEST
        try:
            header = read_onnx_header(self.path / name)
        except (OnnxHeaderError, OSError) as exc:
            raise ModelDirError(f"{self.path}: {name} is not a readable ONNX model ({exc})") from None
        graph_dir = PurePosixPath(name).parent
        for loc in sorted(header.external_locations):
            rel = str(graph_dir / loc)
            self._inside(rel, f"{name}: external data")
            if PurePosixPath(rel).as_posix() not in m["files"]:
                raise ModelDirError(f"{mpath}: {rel} (the weights {name} reads) is not listed in 'files'")
        for kind, specs, infos in (("input", inputs, header.inputs), ("output", outputs, header.outputs)):
            names = [s.get("name") if isinstance(s, dict) else s for s in specs]
            got = [i.name for i in infos]
            if names != got:
                raise ModelDirError(f"{mpath}: {kind}s {names} differ from the inputs/outputs of {name} {got}")
            for spec, info in zip(specs, infos):
                problem = _spec_problem(kind, spec, info)
                if problem:
                    raise ModelDirError(f"{mpath}: {problem} ({name})")
        self._compare_binding(header.metadata.get(BINDING_KEY), name)

    def _verify_torchscript(self) -> None:
        name = self.manifest["torchscript"]["file"]
        self._compare_binding(_ts_binding(self.path / name), name)

    def _compare_binding(self, stored: str | None, artifact: str) -> None:
        mpath = self.path / MANIFEST
        if stored is None:
            raise ModelDirError(f"{self.path}: {artifact} carries no manifest binding ({BINDING_KEY}); "
                                "exported by an older admap: export it again")
        try:
            bound = json.loads(stored)
        except json.JSONDecodeError:
            raise ModelDirError(f"{self.path}: {artifact}: its manifest binding is not JSON") from None
        ours = json.loads(binding(self.manifest))
        for key in BOUND_FIELDS:
            if bound.get(key) != ours.get(key):
                where = _first_difference(ours.get(key), bound.get(key), key)
                raise ModelDirError(f"{mpath}: field {where!r} differs from the value {artifact} was exported "
                                    "with (edited after the export?)")

    # ------------------------------------------------------------------ access

    def file(self, key: str) -> Path:
        return self._inside(self.manifest[key]["file"], f"{key}.file")

    @property
    def input_names(self) -> list[str]:
        return [s["name"] for s in self.manifest["inputs"]]

    @property
    def graph_input_names(self) -> list[str]:
        """The main ONNX graph's inputs: the sensor inputs, then the LSS plan inputs (if any)."""
        return self.input_names + [s["name"] for s in (self.manifest.get("geometry") or {}).get("plan_inputs", [])]

    @property
    def output_names(self) -> list[str]:
        return [s["name"] for s in self.manifest["outputs"]]


def file_table(directory: Path, names: Sequence[str]) -> dict:
    """``files`` of a manifest: sha256 and size of each named file."""
    return {f: {"sha256": sha256_file(directory / f), "bytes": (directory / f).stat().st_size} for f in names}


def write_manifest(directory: str | Path, manifest: dict, files: Sequence[str], model_name: str) -> dict:
    """Hash ``files``, set the manifest's ``files`` and ``model_id`` (``model_name`` plus 12 hex
    digits naming the graph and its weights) and write ``manifest.json``; returns the manifest.
    The one writer of manifests, fp32 and int8."""
    directory = Path(directory)
    table = file_table(directory, files)
    weights = [f for f in sorted(table) if f.startswith(f"{PurePosixPath(ONNX_FILE).parent}/")]
    digest = hashlib.sha256("".join(table[f]["sha256"] for f in weights).encode()).hexdigest()[:12]
    manifest = {**manifest, "files": table, "model_id": f"{model_name}-{digest}"}
    tmp = directory / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, directory / MANIFEST)
    return manifest
