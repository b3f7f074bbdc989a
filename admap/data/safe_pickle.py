"""Load the official info pickles (nuScenes / Argoverse 2 converters) without running their code.

A pickle can name any importable callable; this unpickler admits only what the converters'
files are made of: builtin containers, numbers and strings, and numpy arrays, dtypes and
scalars (under ``numpy.core`` as older numpy writes them and ``numpy._core`` as numpy 2
does). Anything else is refused *before* it is imported, and the error names it
(``module.name``) so that a user can see what the file asked for.
"""
from __future__ import annotations

import _compat_pickle
import io
import pickle
from pathlib import Path

from admap.data.frame import FrameError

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


class RestrictedUnpickler(pickle.Unpickler):
    """:class:`pickle.Unpickler` that resolves only allow-listed globals (module docstring)."""

    def __init__(self, file, where: str = "pickle"):
        super().__init__(file)
        self.where = where

    def find_class(self, module: str, name: str):
        # protocol < 3 pickles carry Python 2 names (``__builtin__.set``); map them as pickle does
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        elif module in _compat_pickle.IMPORT_MAPPING:
            module = _compat_pickle.IMPORT_MAPPING[module]
        if not _allowed(module, name):
            raise UnsafePickleError(self.where, f"{module}.{name}")
        if module.startswith("numpy.core."):
            module = "numpy._core." + module[len("numpy.core."):]
        return super().find_class(module, name)


def loads(data: bytes, where: str = "pickle"):
    """Unpickle ``data`` with :class:`RestrictedUnpickler`; malformed data is a :class:`FrameError`."""
    try:
        return RestrictedUnpickler(io.BytesIO(data), where).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError,
            KeyError, ImportError, MemoryError) as exc:
        raise FrameError(where, f"not a readable pickle ({type(exc).__name__}: {exc})") from None


def load(path: str | Path):
    """Read and unpickle the file at ``path`` with :class:`RestrictedUnpickler`."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise FrameError(str(p), f"cannot read the info file ({exc.strerror or exc})") from None
    return loads(data, str(p))
