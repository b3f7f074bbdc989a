"""Load the official info pickles (nuScenes / Argoverse 2 converters) without running their code.

A pickle can name any importable callable; this unpickler admits only what the converters'
files are made of: builtin containers, numbers and strings, and numpy arrays, dtypes and
scalars (under ``numpy.core`` as older numpy writes them and ``numpy._core`` as numpy 2
does). Anything else is refused *before* it is imported, and the error names it
(``module.name``) so that a user can see what the file asked for.

What a pickle may allocate is bounded too. The file itself may be at most ``max_bytes``
(:data:`MAX_BYTES`, or ``$ADMAP_MAX_INFO_BYTES``). The admitted constructors run through
wrappers that charge what they build (bytes, container slots, array bytes) to a budget of
:data:`BUDGET_FACTOR` times the file's size (plus :data:`BUDGET_SLACK`), checked *before*
the allocation, so ``bytearray(3_000_000_000)`` in a 100-byte file is refused without being
made. Before any of it, :func:`scan` walks the opcodes: the C unpickler allocates a declared
length before it reads the data (``BYTEARRAY8`` of 3 GB in a 20-byte file) and grows its memo
array to the largest memo index a file names (a 4-byte ``LONG_BINPUT`` index asks for tens of
GB), so a length beyond the end of the data or a memo index out of order is refused.
"""
from __future__ import annotations

import _codecs
import _compat_pickle
import collections
import io
import math
import os
import pickle
import pickletools
from pathlib import Path

import numpy as np

from admap.data.frame import FrameError

MAX_BYTES = 2 << 30
MAX_BYTES_ENV = "ADMAP_MAX_INFO_BYTES"
BUDGET_FACTOR = 4
BUDGET_SLACK = 16 << 20
SLOT_BYTES = 8

_BUILTINS = frozenset({"dict", "list", "tuple", "set", "frozenset", "int", "float", "complex", "str",
                       "bytes", "bytearray", "bool", "slice", "range"})
_NUMPY = {
    "multiarray": frozenset({"_reconstruct", "scalar"}),
    "numeric": frozenset({"_frombuffer"}),
}
# protocol-2 pickles (mmcv's default) write bytes as _codecs.encode(str, "latin1")
_EXTRA = {("_codecs", "encode"), ("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict")}


class UnsafePickleError(FrameError):
    """The pickle names a callable outside the allow-list; ``name`` is ``module.name``."""

    def __init__(self, where: str, name: str):
        super().__init__(where, f"refused to unpickle {name}: an info file may only hold builtin containers, "
                                "numbers, strings and numpy arrays")
        self.name = name


class PickleLimitError(FrameError):
    """The pickle is larger, or would build more, than the limits allow (module docstring)."""


def _size(n: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("KB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{int(n)} bytes"


def max_bytes_default() -> int:
    """:data:`MAX_BYTES`, or ``$ADMAP_MAX_INFO_BYTES`` when that is set to a positive integer."""
    raw = os.environ.get(MAX_BYTES_ENV)
    if raw is None:
        return MAX_BYTES
    try:
        value = int(raw)
    except ValueError:
        value = 0
    if value <= 0:
        raise FrameError(MAX_BYTES_ENV, f"expected a positive number of bytes, got {raw!r}")
    return value


def _allowed(module: str, name: str) -> bool:
    if module == "builtins":
        return name in _BUILTINS
    if (module, name) in _EXTRA:
        return True
    for prefix in ("numpy.core.", "numpy._core."):
        if module.startswith(prefix):
            return name in _NUMPY.get(module[len(prefix):], ())
    if module.startswith("numpy.dtypes"):
        return name.endswith("DType")
    return False


class _NdarrayClass:
    """What ``numpy.ndarray`` resolves to: only ``_reconstruct`` may build from it."""

    def __init__(self, *args, **kwargs):
        raise TypeError("numpy.ndarray may only be rebuilt through numpy's _reconstruct")


def _shape_count(shape, what: str) -> int:
    dims = (shape,) if isinstance(shape, int) else tuple(shape)
    if not all(isinstance(d, (int, np.integer)) and not isinstance(d, bool) and d >= 0 for d in dims):
        raise TypeError(f"{what}: expected a shape of non-negative integers, got {shape!r}")
    return math.prod(int(d) for d in dims)


class RestrictedUnpickler(pickle.Unpickler):
    """:class:`pickle.Unpickler` resolving only allow-listed globals, each through a wrapper
    that charges what it builds to the budget (module docstring). Arrays are built as
    :attr:`array_type` (whose ``__setstate__`` is charged: numpy copies byte-swapped data) and
    made plain ``numpy.ndarray`` again by :func:`loads`."""

    def __init__(self, file, where: str = "pickle", budget: int = BUDGET_SLACK):
        super().__init__(file)
        self.where = where
        self.budget = int(budget)
        self.used = 0
        self.arrays = 0
        charge = self.charge

        setstate = np.ndarray.__setstate__

        class _LoadingArray(np.ndarray):
            def __setstate__(self, state):
                try:
                    nbytes = state[2].itemsize
                    for d in state[1]:
                        nbytes *= d
                except (TypeError, AttributeError, IndexError):
                    nbytes = 0          # numpy refuses such a state itself
                if nbytes > 0:
                    charge(nbytes, "numpy array state")
                setstate(self, state)

        self.array_type = _LoadingArray

    def charge(self, nbytes: int, what: str) -> None:
        """Account ``nbytes`` about to be built by ``what``; over the budget is a :class:`PickleLimitError`."""
        if nbytes > self.budget - self.used:
            raise PickleLimitError(self.where, f"refused: {what} would allocate {_size(nbytes)}; this info file "
                                               f"may build at most {_size(self.budget)} ({BUDGET_FACTOR} x its size "
                                               f"+ {_size(BUDGET_SLACK)}), {_size(self.used)} of it used")
        self.used += nbytes

    def _bounded(self, name: str, fn):
        """``fn`` (a builtin / collections constructor) charged by the size it will build."""
        bytes_like = name in ("builtins.bytes", "builtins.bytearray")

        def call(*args, **kwargs):
            arg = args[0] if args else None
            if isinstance(arg, range) or (hasattr(arg, "__len__") and not isinstance(arg, (str, bytes, bytearray))):
                n = int(arg.nbytes) if isinstance(arg, np.ndarray) and bytes_like else len(arg)
                self.charge(n if bytes_like else n * SLOT_BYTES, f"{name}(<{type(arg).__name__} of {len(arg)}>)")
            elif isinstance(arg, (str, bytes, bytearray)):
                self.charge(len(arg) if bytes_like else len(arg) * SLOT_BYTES, f"{name}(<{type(arg).__name__}>)")
            elif bytes_like and isinstance(arg, (int, np.integer)) and not isinstance(arg, bool):
                self.charge(max(int(arg), 0), f"{name}({int(arg)})")
            return fn(*args, **kwargs)

        return call

    def _reconstruct(self, subtype, shape, dtype):
        if subtype is not _NdarrayClass:
            raise TypeError("numpy _reconstruct: expected numpy.ndarray as the array type")
        self.arrays += 1
        if shape != (0,):       # what numpy writes: an empty array, filled by its state
            itemsize = np.dtype(dtype).itemsize
            count = _shape_count(shape, "numpy _reconstruct")
            self.charge(count * itemsize,
                        f"numpy array of shape {tuple(np.atleast_1d(shape).tolist())} x {itemsize} bytes")
        return np.ndarray.__new__(self.array_type, shape, dtype)

    def _frombuffer(self, buf, dtype, shape, order):
        count = _shape_count(shape, "numpy _frombuffer")
        self.charge(count * np.dtype(dtype).itemsize, f"numpy array of shape {tuple(shape)}")
        return np.frombuffer(buf, dtype=dtype).reshape(shape, order=order)

    def _encode(self, obj, encoding="utf-8", errors="strict"):
        if type(obj) is not str:
            raise TypeError("_codecs.encode: expected a str")
        n = len(obj)
        if n > self.budget - self.used:
            self.charge(n, "_codecs.encode")
        self.used += n
        return _codecs.encode(obj, encoding, errors)

    def find_class(self, module: str, name: str):
        # protocol < 3 pickles carry Python 2 names (``__builtin__.set``); map them as pickle does
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        elif module in _compat_pickle.IMPORT_MAPPING:
            module = _compat_pickle.IMPORT_MAPPING[module]
        if not _allowed(module, name):
            raise UnsafePickleError(self.where, f"{module}.{name}")
        if (module, name) == ("numpy", "ndarray"):
            return _NdarrayClass
        if (module, name) == ("_codecs", "encode"):
            return self._encode
        if module.startswith(("numpy.core.", "numpy._core.")):
            return {"_reconstruct": self._reconstruct, "_frombuffer": self._frombuffer,
                    "scalar": np._core.multiarray.scalar}[name]
        if module == "builtins":
            import builtins

            return self._bounded(f"builtins.{name}", getattr(builtins, name))
        if (module, name) == ("collections", "OrderedDict"):
            return self._bounded("collections.OrderedDict", collections.OrderedDict)
        return super().find_class(module, name)


def _plain_arrays(obj, array_type: type, done: dict):
    """``obj`` with every ``array_type`` inside it (containers, object arrays) as a plain ndarray view."""
    if type(obj) is array_type:
        obj = obj.view(np.ndarray)
        if obj.dtype != object:
            return obj
    key = id(obj)
    if key in done:
        return done[key]
    done[key] = obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            w = _plain_arrays(v, array_type, done)
            if w is not v:
                obj[k] = w
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            w = _plain_arrays(v, array_type, done)
            if w is not v:
                obj[i] = w
    elif isinstance(obj, tuple):
        items = [_plain_arrays(v, array_type, done) for v in obj]
        if any(a is not b for a, b in zip(items, obj)):
            done[key] = obj = tuple(items)
    elif isinstance(obj, np.ndarray) and obj.dtype == object:
        flat = obj.reshape(-1)
        for i, v in enumerate(flat):
            w = _plain_arrays(v, array_type, done)
            if w is not v:
                flat[i] = w
    return obj


# ----------------------------------------------------------------------------- opcode scan

_FIXED, _LINES, _COUNTED = 0, 1, 2
_OPCODES: dict[int, tuple[int, int]] = {}
for _op in pickletools.opcodes:
    _a = _op.arg
    if _a is None or _a.n >= 0:
        _OPCODES[_op.code.encode("latin-1")[0]] = (_FIXED, 0 if _a is None else _a.n)
    elif _a.n == pickletools.UP_TO_NEWLINE:
        _OPCODES[_op.code.encode("latin-1")[0]] = (_LINES, 2 if _a.name == "stringnl_noescape_pair" else 1)
    else:
        _OPCODES[_op.code.encode("latin-1")[0]] = (_COUNTED, {pickletools.TAKEN_FROM_ARGUMENT1: 1,
                                                            pickletools.TAKEN_FROM_ARGUMENT4: 4,
                                                            pickletools.TAKEN_FROM_ARGUMENT4U: 4,
                                                            pickletools.TAKEN_FROM_ARGUMENT8U: 8}[_a.n])
_NAMES = {op.code.encode("latin-1")[0]: op.name for op in pickletools.opcodes}
_SIGNED = {pickle.BINSTRING[0], pickle.LONG4[0]}
_STOP, _FRAME, _MEMOIZE = pickle.STOP[0], pickle.FRAME[0], pickle.MEMOIZE[0]
_PUT, _BINPUT, _LONG_BINPUT = pickle.PUT[0], pickle.BINPUT[0], pickle.LONG_BINPUT[0]
_CHECKED = frozenset({_STOP, _MEMOIZE, _BINPUT, _LONG_BINPUT, _FRAME})


def scan(data: bytes, where: str = "pickle") -> int:
    """Walk the opcodes of ``data`` without building anything; refuse what would make the C
    unpickler allocate more than the file holds: a length (bytes, strings, frames) beyond the
    end of the data, or a memo index out of order (the unpickler grows its memo array to the
    index). Returns the number of opcodes."""
    pos, n, entries, count = 0, len(data), 0, 0
    find, from_bytes, opcodes, checked = data.find, int.from_bytes, _OPCODES, _CHECKED
    while True:
        if pos >= n:
            raise FrameError(where, "not a readable pickle (it ends before its STOP opcode)")
        code = data[pos]
        at = pos
        pos += 1
        count += 1
        spec = opcodes.get(code)
        if spec is None:
            raise FrameError(where, f"not a readable pickle (unknown opcode {code:#04x} at byte {at})")
        kind, width = spec
        if kind == 0:
            if code not in checked:
                pos += width
                continue
            if code == _STOP:
                return count
            if code == _MEMOIZE:
                entries += 1
            else:
                value = from_bytes(data[pos:pos + width], "little")
                if code == _FRAME:
                    if value > n - pos - width:
                        raise PickleLimitError(where, f"refused: a frame at byte {at} declares {_size(value)}, "
                                                      f"{_size(n - pos - width)} of data follow")
                elif value > entries:
                    raise PickleLimitError(where, f"refused: memo index {value} at byte {at}; a pickle numbers "
                                                  f"its memo entries in order (next: {entries})")
                else:
                    entries += value == entries
            pos += width
        elif kind == 1:
            for _ in range(width):
                end = find(b"\n", pos)
                if end < 0:
                    raise FrameError(where, f"not a readable pickle (opcode at byte {at} has no end of line)")
                if code == _PUT:
                    try:
                        value = int(data[pos:end])
                    except ValueError:
                        raise FrameError(where, f"not a readable pickle (bad PUT index at byte {at})") from None
                    if not 0 <= value <= entries:
                        raise PickleLimitError(where, f"refused: memo index {value} at byte {at}; a pickle numbers "
                                                      f"its memo entries in order (next: {entries})")
                    entries += value == entries
                pos = end + 1
        else:
            size = from_bytes(data[pos:pos + width], "little", signed=code in _SIGNED)
            pos += width
            if not 0 <= size <= n - pos:
                raise PickleLimitError(where, f"refused: {_NAMES[code]} at byte {at} declares {_size(size)}, "
                                              f"{_size(max(n - pos, 0))} of data follow")
            pos += size


def _budget(file_bytes: int) -> int:
    return BUDGET_FACTOR * int(file_bytes) + BUDGET_SLACK


def _check_size(nbytes: int, where: str, max_bytes: int | None) -> None:
    limit = max_bytes_default() if max_bytes is None else int(max_bytes)
    if nbytes > limit:
        raise PickleLimitError(where, f"refused: the info file is {_size(nbytes)}, over the {_size(limit)} limit "
                                      f"for info pickles (max_bytes=, or ${MAX_BYTES_ENV}, raises it)")


def loads(data: bytes, where: str = "pickle", max_bytes: int | None = None):
    """Unpickle ``data`` with :class:`RestrictedUnpickler` after :func:`scan`; malformed data is a
    :class:`FrameError`, data over a limit a :class:`PickleLimitError`."""
    data = bytes(data)
    _check_size(len(data), where, max_bytes)
    scan(data, where)
    unpickler = RestrictedUnpickler(io.BytesIO(data), where, _budget(len(data)))
    try:
        obj = unpickler.load()
        return _plain_arrays(obj, unpickler.array_type, {}) if unpickler.arrays else obj
    except FrameError:
        raise
    except RecursionError:
        raise PickleLimitError(where, "refused: the pickle nests its containers too deeply") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError,
            KeyError, ImportError, MemoryError, OverflowError) as exc:
        raise FrameError(where, f"not a readable pickle ({type(exc).__name__}: {exc})") from None


def load(path: str | Path, max_bytes: int | None = None):
    """Unpickle the file at ``path`` with :func:`loads` (its size checked before it is read)."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            _check_size(os.fstat(f.fileno()).st_size, str(p), max_bytes)
            data = f.read()
    except OSError as exc:
        raise FrameError(str(p), f"cannot read the info file ({exc.strerror or exc})") from None
    return loads(data, str(p), max_bytes)
