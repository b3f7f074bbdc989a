"""The few fields of an ONNX file that the model-directory check reads, without the onnx package.

The service installs ONNX Runtime but not ``onnx``; checking a directory before serving needs
only the graph's inputs and outputs (names, element types, dimensions), the file names its
initializers keep their weights in (external data) and the model's ``metadata_props``. They
are read straight from the protobuf wire format; node lists and weight bytes are skipped by
their length, never decoded.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

# ONNX TensorProto.DataType numbers of the element types the specs use
ELEM_TYPES = {"float32": 1, "int64": 7, "int32": 6, "uint8": 2, "int8": 3, "float16": 10, "bool": 9}

# field numbers (onnx.proto3)
_MODEL_GRAPH, _MODEL_METADATA = 7, 14
_GRAPH_INITIALIZER, _GRAPH_INPUT, _GRAPH_OUTPUT = 5, 11, 12
_VALUE_NAME, _VALUE_TYPE = 1, 2
_TYPE_TENSOR = 1
_TENSOR_ELEM, _TENSOR_SHAPE = 1, 2
_SHAPE_DIM = 1
_DIM_VALUE, _DIM_PARAM = 1, 2
_INIT_NAME, _INIT_EXTERNAL, _INIT_LOCATION = 8, 13, 14
_ENTRY_KEY, _ENTRY_VALUE = 1, 2


class OnnxHeaderError(ValueError):
    """The bytes are not a parsable ONNX model."""


@dataclass
class ValueInfo:
    name: str
    elem_type: int | None
    dims: list  # int (static), str (named dynamic) or None (unknown) per axis; None when no shape


@dataclass
class OnnxHeader:
    inputs: list[ValueInfo] = field(default_factory=list)
    outputs: list[ValueInfo] = field(default_factory=list)
    initializer_names: set[str] = field(default_factory=set)
    external_locations: set[str] = field(default_factory=set)
    metadata: dict[str, str] = field(default_factory=dict)


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise OnnxHeaderError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise OnnxHeaderError("varint too long")


def _fields(buf: memoryview):
    """(field number, wire type, value) of one message: ints for varints, memoryviews for
    length-delimited fields; fixed-width fields are skipped."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        num, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 2:
            n, pos = _varint(buf, pos)
            if pos + n > len(buf):
                raise OnnxHeaderError("truncated field")
            value, pos = buf[pos:pos + n], pos + n
        elif wire == 1:
            value, pos = None, pos + 8
        elif wire == 5:
            value, pos = None, pos + 4
        else:
            raise OnnxHeaderError(f"unsupported wire type {wire}")
        yield num, wire, value


def _text(v: memoryview) -> str:
    try:
        return bytes(v).decode("utf-8")
    except UnicodeDecodeError:
        raise OnnxHeaderError("a name is not UTF-8") from None


def _entry(buf: memoryview) -> tuple[str, str]:
    key = value = ""
    for num, wire, v in _fields(buf):
        if wire == 2 and num == _ENTRY_KEY:
            key = _text(v)
        elif wire == 2 and num == _ENTRY_VALUE:
            value = _text(v)
    return key, value


def _value_info(buf: memoryview) -> ValueInfo:
    info = ValueInfo("", None, None)
    for num, wire, v in _fields(buf):
        if wire == 2 and num == _VALUE_NAME:
            info.name = _text(v)
        elif wire == 2 and num == _VALUE_TYPE:
            for tnum, twire, tv in _fields(v):
                if twire == 2 and tnum == _TYPE_TENSOR:
                    for nnum, nwire, nv in _fields(tv):
                        if nwire == 0 and nnum == _TENSOR_ELEM:
                            info.elem_type = nv
                        elif nwire == 2 and nnum == _TENSOR_SHAPE:
                            info.dims = []
                            for snum, swire, sv in _fields(nv):
                                if swire == 2 and snum == _SHAPE_DIM:
                                    dim = None
                                    for dnum, dwire, dv in _fields(sv):
                                        if dwire == 0 and dnum == _DIM_VALUE:
                                            dim = dv
                                        elif dwire == 2 and dnum == _DIM_PARAM:
                                            dim = _text(dv)
                                    info.dims.append(dim)
    return info


def read_onnx_header(path: str | Path) -> OnnxHeader:
    """Inputs, outputs, external-data locations and metadata of the ONNX file at ``path``."""
    data = memoryview(Path(path).read_bytes())
    out = OnnxHeader()
    seen_graph = False
    for num, wire, v in _fields(data):
        if wire == 2 and num == _MODEL_METADATA:
            k, val = _entry(v)
            out.metadata[k] = val
        elif wire == 2 and num == _MODEL_GRAPH:
            seen_graph = True
            for gnum, gwire, gv in _fields(v):
                if gwire != 2:
                    continue
                if gnum == _GRAPH_INPUT:
                    out.inputs.append(_value_info(gv))
                elif gnum == _GRAPH_OUTPUT:
                    out.outputs.append(_value_info(gv))
                elif gnum == _GRAPH_INITIALIZER:
                    name, external, entries = "", False, []
                    for inum, iwire, iv in _fields(gv):
                        if iwire == 2 and inum == _INIT_NAME:
                            name = _text(iv)
                        elif iwire == 2 and inum == _INIT_EXTERNAL:
                            entries.append(_entry(iv))
                        elif iwire == 0 and inum == _INIT_LOCATION:
                            external = iv == 1
                    out.initializer_names.add(name)
                    if external or entries:
                        out.external_locations.update(val for k, val in entries if k == "location")
    if not seen_graph:
        raise OnnxHeaderError("no graph")
    # initializers are not graph inputs the caller feeds (IR < 4 lists them among the inputs)
    out.inputs = [i for i in out.inputs if i.name not in out.initializer_names]
    return out
