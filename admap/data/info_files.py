"""Reading the official converters' info files: fields, poses, file paths and the sample index.

Shared by the nuScenes and Argoverse 2 readers. Every accessor names the field it failed on
(``infos[3].cams.CAM_FRONT.cam_intrinsic: expected shape (3, 3), got (2, 2)``). A field that the
converters of MapTR and ADMap spell differently is read through :func:`field_variant`, which
takes whichever spelling the sample has and reports which one it was.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from admap.data import safe_pickle
from admap.data.frame import FrameError, decode_image


def field(info: Mapping, key: str, where: str):
    """``info[key]``; a missing key is a :class:`FrameError` naming ``where.key``."""
    if not isinstance(info, Mapping):
        raise FrameError(where, f"expected a dict, got {type(info).__name__}")
    if key not in info:
        raise FrameError(f"{where}.{key}", "missing from the info file")
    return info[key]


def field_variant(info: Mapping, keys: Sequence[str], where: str):
    """``(info[key], key)`` for the first of ``keys`` the sample has (the spellings of one
    field by different converters); none of them is a :class:`FrameError` naming them all."""
    if not isinstance(info, Mapping):
        raise FrameError(where, f"expected a dict, got {type(info).__name__}")
    for key in keys:
        if key in info:
            return info[key], key
    raise FrameError(f"{where}.{keys[0]}", "missing from the info file (looked for "
                                           + " / ".join(repr(k) for k in keys) + ")")


def array(value, where: str, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` with finite entries."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FrameError(where, f"expected numbers of shape {shape}") from None
    if a.shape != shape:
        raise FrameError(where, f"expected shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise FrameError(where, "contains NaN or inf")
    return a


def number(value, where: str) -> float:
    """``value`` as a finite float (timestamps are ints in nuScenes infos, strings in av2 ones)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise FrameError(where, f"expected a number, got {value!r}") from None
    if not math.isfinite(v):
        raise FrameError(where, f"expected a finite number, got {value!r}")
    return v


def quaternion_matrix(q, where: str) -> np.ndarray:
    """3x3 rotation of a quaternion (w, x, y, z), normalised first as pyquaternion does."""
    w, x, y, z = array(q, where, (4,))
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n < 1e-12:
        raise FrameError(where, "a zero quaternion is no rotation")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rigid(rotation: np.ndarray, translation, where: str) -> np.ndarray:
    """4x4 transform of a 3x3 rotation and a translation (checked: 3 finite numbers)."""
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = array(translation, where, (3,))
    return t


def pose(info: Mapping, prefix: str, where: str) -> np.ndarray:
    """4x4 transform from ``{prefix}_rotation`` (quaternion) and ``{prefix}_translation``."""
    r = quaternion_matrix(field(info, f"{prefix}_rotation", where), f"{where}.{prefix}_rotation")
    return rigid(r, field(info, f"{prefix}_translation", where), f"{where}.{prefix}_translation")


def resolve(root: Path, path, where: str) -> Path:
    """The file ``path`` names: as given, else under ``root`` minus ever more leading parts."""
    if not isinstance(path, (str, Path)) or not str(path):
        raise FrameError(where, f"expected a file path, got {path!r}")
    p = Path(path)
    if p.is_file():
        return p
    parts = [q for q in p.parts if q not in ("/", ".", "")]
    for i in range(len(parts)):
        candidate = root.joinpath(*parts[i:])
        if candidate.is_file():
            return candidate
    raise FrameError(where, f"file {path} not found (as given, nor under {root})")


def read_image(path: Path, where: str) -> np.ndarray:
    """An image file decoded to H x W x 3 uint8 RGB (errors name ``where`` and the file)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FrameError(where, f"cannot read {path} ({exc.strerror or exc})") from None
    return decode_image(data, f"{where} ({path})")


def load_infos(path, key: str = "infos") -> list[dict]:
    """The sample dicts of an info pickle (``obj[key]``, or the object itself when it is a list)."""
    obj = safe_pickle.load(path)
    infos = obj.get(key) if isinstance(obj, Mapping) else obj
    if not isinstance(infos, list):
        found = sorted(obj) if isinstance(obj, Mapping) else type(obj).__name__
        raise FrameError(str(path), f'expected {{"{key}": [sample dicts]}} (the official converter output), '
                                    f"got {found}")
    for i, info in enumerate(infos):
        if not isinstance(info, Mapping):
            raise FrameError(f"{path}: {key}[{i}]", f"expected a dict, got {type(info).__name__}")
    return infos


class InfoSamples:
    """Samples of an info file by position or token (``infos``, ``_index``, ``_key``,
    ``info_path`` set by the dataset readers). ``fields_read`` maps each field with several
    spellings to the spellings read so far (e.g. ``{"intrinsics": {"cam_intrinsic"}}``)."""

    infos: list
    _index: dict[str, int]
    _key: str
    info_path: Path
    variants: Mapping[str, tuple[str, ...]] = {}

    def _set_infos(self, infos: list, key: str, load_interval: int) -> None:
        """Check each sample has a token and a timestamp, keep every ``load_interval``-th in
        time order (as the official datasets do) and index them by token."""
        for i, info in enumerate(infos):
            field(info, "token", f"{self.info_path}: {key}[{i}]")
            field(info, "timestamp", f"{self.info_path}: {key}[{i}]")
        self.infos = sorted(infos, key=lambda e: e["timestamp"])[::max(1, int(load_interval))]
        self._index = {str(info["token"]): i for i, info in enumerate(self.infos)}
        self._key = key
        self.fields_read: dict[str, set[str]] = {}

    def __len__(self) -> int:
        return len(self.infos)

    @property
    def tokens(self) -> list[str]:
        return list(self._index)

    def index(self, key: int | str) -> int:
        """The position of sample ``key`` (an index or a sample token)."""
        if isinstance(key, str):
            if key not in self._index:
                raise FrameError("sample", f"token {key!r} is not in {self.info_path}")
            return self._index[key]
        if not -len(self) <= int(key) < len(self):
            raise FrameError("index", f"{key} is outside 0..{len(self) - 1} ({self.info_path})")
        return int(key) % len(self)

    def sample(self, key: int | str) -> tuple[dict, str]:
        """Sample ``key``'s info and where it sits in the info file (for error messages)."""
        i = self.index(key)
        return self.infos[i], f"{self._key}[{i}]"

    def variant_field(self, d: Mapping, name: str, where: str):
        """``(value, key)`` of the field ``name`` of ``d``, in whichever spelling of
        :attr:`variants` it has (recorded in :attr:`fields_read`)."""
        value, key = field_variant(d, self.variants[name], where)
        self.fields_read.setdefault(name, set()).add(key)
        return value, key

    def info_variant(self, key: int | str = 0) -> dict[str, str | None]:
        """Which spelling sample ``key`` uses for each field of :attr:`variants` (``None``: absent);
        the cameras' fields are looked up in its first camera."""
        info, _ = self.sample(key)
        cams = info.get("cams")
        cam = next(iter(cams.values()), {}) if isinstance(cams, Mapping) and cams else {}
        out = {}
        for name, keys in self.variants.items():
            d = cam if name == "intrinsics" else info
            out[name] = next((k for k in keys if isinstance(d, Mapping) and k in d), None)
        return out

    def location(self, key: int | str) -> str:
        """The sample's map location (``map_location`` in MapTR's infos, ``location`` in ADMap's)."""
        info, where = self.sample(key)
        return str(self.variant_field(info, "location", where)[0])

    def annotation(self, key: int | str):
        """The map vectors the converter stored with the sample (ADMap's and MapTRv2's
        ``annotation``: ``{class name: [polyline arrays]}``)."""
        info, where = self.sample(key)
        ann, _ = self.variant_field(info, "annotation", where)
        if not isinstance(ann, Mapping):
            raise FrameError(f"{where}.annotation", f"expected {{class name: [polylines]}}, got {type(ann).__name__}")
        return ann
