"""nuScenes samples from the official MapTR / ADMap info pickle, as the official test pipeline loads them.

The info file is what ``tools/data_converter/nuscenes_converter.py`` (``custom_nusc_map_converter``)
writes: ``{"infos": [...], "metadata": {...}}``, one dict per key frame with ``token``,
``lidar_path``, ``sweeps``, ``cams``, ``lidar2ego_*``, ``ego2global_*``, ``timestamp``. It is
read with :mod:`admap.data.safe_pickle` and, as the official dataset does, ordered by
``timestamp`` (then every ``load_interval``-th sample).

Frame = what the ADMap fusion test pipeline hands the model:

* images: the six ``cams[*].data_path`` JPEGs (RGB);
* calibration: ``intrinsics`` = ``cam_intrinsic``; ``camera2ego`` = ``sensor2ego_*`` and
  ``lidar2ego`` = ``lidar2ego_*`` (quaternions w, x, y, z), the matrices the official
  ``get_data_info`` gives the LSS view transform. ``camera2ego="sensor2lidar"`` builds
  ``camera2ego = lidar2ego @ sensor2lidar`` instead, so that ``frame.lidar2image`` is exactly
  the official ``lidar2img`` (``K @ inv(sensor2lidar)``); the two differ by the ego motion
  between the camera's and the lidar's timestamps;
* points: ``CustomLoadPointsFromMultiSweeps(sweeps_num=9, load_dim=5, use_dim=5,
  pad_empty_sweeps=True, remove_close=True)``: the key frame ``.pcd.bin`` (float32 x 5) with
  column 4 (the ring index) set to 0, then each of the first ``sweeps_num`` sweeps: points with
  ``|x| < 1 and |y| < 1`` (sensor frame) removed, moved by ``p @ R.T + t``
  (``sensor2lidar_rotation`` / ``_translation``) and column 4 set to the time lag
  ``(timestamp - sweep timestamp) / 1e6`` s. Fewer sweeps: all of them, no padding; none:
  ``sweeps_num`` copies of the key frame with its close points removed (lag 0). More: the
  first ``sweeps_num`` (the loader's ``test_mode``; the ADMap config leaves ``test_mode``
  off, which draws them at random). The point range filter (``CustomPointsRangeFilter``,
  ``lidar_point_cloud_range``) is not applied here: the model's voxelizer drops the same
  points before it fills any voxel (``admap.modeling.lidar.voxelize``; only a point exactly on
  the lower bound differs: the filter is strict, the voxel grid half-open), so a frame keeps
  the whole cloud as the synthetic frames do.

File paths in the info file usually carry the converter's data root (``./data/nuscenes/...``);
a path is looked up as given, then under ``root`` with ever shorter leading parts removed.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from admap.config.constants import NUSCENES_CAMERAS
from admap.data import safe_pickle
from admap.data.frame import FrameError, SensorFrame, decode_image

SWEEPS_NUM = 9
LOAD_DIM = 5
REMOVE_CLOSE_RADIUS = 1.0
CAMERA2EGO_MODES = ("sensor2ego", "sensor2lidar")


# ----------------------------------------------------------------------------- info fields

def field(info: Mapping, key: str, where: str):
    """``info[key]``; a missing key is a :class:`FrameError` naming ``where.key``."""
    if not isinstance(info, Mapping):
        raise FrameError(where, f"expected a dict, got {type(info).__name__}")
    if key not in info:
        raise FrameError(f"{where}.{key}", "missing from the info file")
    return info[key]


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
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = array(translation, where, (3,))
    return t


def pose(info: Mapping, prefix: str, where: str) -> np.ndarray:
    """4x4 transform from ``{prefix}_rotation`` (quaternion) and ``{prefix}_translation``."""
    r = quaternion_matrix(field(info, f"{prefix}_rotation", where), f"{where}.{prefix}_rotation")
    return rigid(r, field(info, f"{prefix}_translation", where), f"{where}.{prefix}_translation")


def sensor2lidar(info: Mapping, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(R 3x3, t 3) of ``sensor2lidar_rotation`` / ``_translation`` (a point maps to ``R p + t``)."""
    r = array(field(info, "sensor2lidar_rotation", where), f"{where}.sensor2lidar_rotation", (3, 3))
    t = array(field(info, "sensor2lidar_translation", where), f"{where}.sensor2lidar_translation", (3,))
    return r, t


# ----------------------------------------------------------------------------- files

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
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FrameError(where, f"cannot read {path} ({exc.strerror or exc})") from None
    return decode_image(data, f"{where} ({path})")


def read_points_bin(path: Path, where: str, dims: int = LOAD_DIM) -> np.ndarray:
    """A ``.pcd.bin``: raw float32, ``dims`` values per point (``np.fromfile(...).reshape(-1, dims)``)."""
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as exc:
        raise FrameError(where, f"cannot read {path} ({exc.strerror or exc})") from None
    if raw.size % dims:
        raise FrameError(where, f"{path}: expected float32 x {dims} per point, got {raw.size * 4} bytes")
    return raw.reshape(-1, dims).astype(np.float32)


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


# ----------------------------------------------------------------------------- points

def remove_close(points: np.ndarray, radius: float = REMOVE_CLOSE_RADIUS) -> np.ndarray:
    """Drop points with ``|x| < radius`` and ``|y| < radius`` (mmdet3d ``_remove_close``: a square)."""
    close = (np.abs(points[:, 0]) < radius) & (np.abs(points[:, 1]) < radius)
    return points[~close]


def sweep_points(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray, lag: float,
                 radius: float = REMOVE_CLOSE_RADIUS) -> np.ndarray:
    """One sweep in the key frame's lidar coordinates: close points removed (sensor frame),
    ``p @ R.T`` then ``+ t`` (each in float64, stored as float32, as the official loader's two
    in-place steps round), column 4 = ``lag`` seconds."""
    p = remove_close(np.array(points, dtype=np.float32), radius)
    p[:, :3] = p[:, :3] @ np.asarray(rotation, dtype=np.float64).T
    p[:, :3] += np.asarray(translation, dtype=np.float64)
    p[:, 4] = lag
    return p


def multi_sweep_points(info: Mapping, root: Path, where: str, sweeps_num: int = SWEEPS_NUM) -> np.ndarray:
    """The key frame plus up to ``sweeps_num`` sweeps (module docstring), N x 5 float32."""
    key = read_points_bin(resolve(root, field(info, "lidar_path", where), f"{where}.lidar_path"),
                          f"{where}.lidar_path")
    key[:, 4] = 0.0
    ts = number(field(info, "timestamp", where), f"{where}.timestamp") / 1e6
    sweeps = field(info, "sweeps", where)
    if not isinstance(sweeps, Sequence):
        raise FrameError(f"{where}.sweeps", f"expected a list of sweep dicts, got {type(sweeps).__name__}")
    clouds = [key]
    if not sweeps:
        clouds += [remove_close(key)] * sweeps_num
    for i in range(min(len(sweeps), sweeps_num)):
        at = f"{where}.sweeps[{i}]"
        sweep = sweeps[i]
        pts = read_points_bin(resolve(root, field(sweep, "data_path", at), f"{at}.data_path"), f"{at}.data_path")
        r, t = sensor2lidar(sweep, at)
        lag = ts - number(field(sweep, "timestamp", at), f"{at}.timestamp") / 1e6
        clouds.append(sweep_points(pts, r, t, lag))
    return np.concatenate(clouds).astype(np.float32, copy=False)


# ----------------------------------------------------------------------------- frames

def camera_calibration(info: Mapping, name: str, lidar2ego: np.ndarray, where: str,
                       mode: str = "sensor2ego") -> tuple[np.ndarray, np.ndarray]:
    """(intrinsics 3x3, camera2ego 4x4) of camera ``name`` (module docstring: calibration)."""
    cams = field(info, "cams", where)
    at = f"{where}.cams.{name}"
    if not isinstance(cams, Mapping) or name not in cams:
        have = sorted(cams) if isinstance(cams, Mapping) else type(cams).__name__
        raise FrameError(at, f"camera missing from the info file (it has {have})")
    cam = cams[name]
    k = array(field(cam, "cam_intrinsic", at), f"{at}.cam_intrinsic", (3, 3))
    if mode == "sensor2ego":
        c2e = pose(cam, "sensor2ego", at)
    elif mode == "sensor2lidar":
        r, t = sensor2lidar(cam, at)
        c2e = lidar2ego @ rigid(r, t, f"{at}.sensor2lidar_translation")
    else:
        raise FrameError("camera2ego", f"expected one of {list(CAMERA2EGO_MODES)}, got {mode!r}")
    return k, c2e


def official_lidar2img(cam: Mapping) -> np.ndarray:
    """The official ``get_data_info`` composition: ``viewpad(K) @ lidar2cam`` with
    ``lidar2cam = inv(sensor2lidar)`` (the reference our calibration is tested against)."""
    r, t = sensor2lidar(cam, "cam")
    lidar2cam_r = np.linalg.inv(r)
    lidar2cam_t = t @ lidar2cam_r.T
    rt = np.eye(4)
    rt[:3, :3] = lidar2cam_r.T
    rt[3, :3] = -lidar2cam_t
    viewpad = np.eye(4)
    k = np.asarray(cam["cam_intrinsic"], dtype=np.float64)
    viewpad[:k.shape[0], :k.shape[1]] = k
    return viewpad @ rt.T


class InfoSamples:
    """Samples of an info file by position or token (``infos``, ``_index``, ``_key``,
    ``info_path`` set by the dataset readers)."""

    infos: list
    _index: dict[str, int]
    _key: str
    info_path: Path

    def _set_infos(self, infos: list, key: str, load_interval: int) -> None:
        """Check each sample has a token and a timestamp, keep every ``load_interval``-th in
        time order (as the official datasets do) and index them by token."""
        for i, info in enumerate(infos):
            field(info, "token", f"{self.info_path}: {key}[{i}]")
            field(info, "timestamp", f"{self.info_path}: {key}[{i}]")
        self.infos = sorted(infos, key=lambda e: e["timestamp"])[::max(1, int(load_interval))]
        self._index = {str(info["token"]): i for i, info in enumerate(self.infos)}
        self._key = key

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


class NuScenesDataset(InfoSamples):
    """The samples of one info pickle under the nuScenes data root ``root``."""

    def __init__(self, root, info_path, camera_names: Sequence[str] = NUSCENES_CAMERAS,
                 sweeps_num: int = SWEEPS_NUM, load_interval: int = 1, camera2ego: str = "sensor2ego"):
        if camera2ego not in CAMERA2EGO_MODES:
            raise FrameError("camera2ego", f"expected one of {list(CAMERA2EGO_MODES)}, got {camera2ego!r}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise FrameError("root", f"{self.root} is not a directory (the nuScenes data root)")
        self.info_path = Path(info_path)
        infos = load_infos(self.info_path, "infos")
        self._set_infos(infos, "infos", load_interval)
        self.camera_names = tuple(camera_names)
        self.sweeps_num = int(sweeps_num)
        self.camera2ego = camera2ego

    def frame(self, key: int | str, with_points: bool = True) -> SensorFrame:
        """Sample ``key`` as a validated :class:`SensorFrame` (``frame_id`` = token, no GT);
        ``with_points=False`` skips the lidar files (camera-only models)."""
        info, where = self.sample(key)
        lidar2ego = pose(info, "lidar2ego", where)
        images, intr, c2e = {}, {}, {}
        for name in self.camera_names:
            k, m = camera_calibration(info, name, lidar2ego, where, self.camera2ego)
            path = resolve(self.root, field(info["cams"][name], "data_path", f"{where}.cams.{name}"),
                           f"{where}.cams.{name}.data_path")
            images[name] = read_image(path, f"{where}.cams.{name}.data_path")
            intr[name], c2e[name] = k, m
        points = multi_sweep_points(info, self.root, where, self.sweeps_num) if with_points \
            else np.zeros((0, LOAD_DIM), np.float32)
        frame = SensorFrame(images=images, intrinsics=intr, camera2ego=c2e, lidar2ego=lidar2ego,
                            points=points, frame_id=str(info["token"]))
        return frame.validate(required_cameras=self.camera_names)
