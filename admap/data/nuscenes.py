"""nuScenes samples from the official MapTR / ADMap info pickle, as the official test pipeline loads them.

The info file is what ``tools/data_converter/nuscenes_converter.py`` (``custom_nusc_map_converter``)
writes: ``{"infos": [...], "metadata": {...}}``, one dict per key frame with ``token``,
``lidar_path``, ``sweeps``, ``cams``, ``lidar2ego_*``, ``ego2global_*``, ``timestamp``. It is
read with :mod:`admap.data.safe_pickle` and, as the official dataset does, ordered by
``timestamp`` (then every ``load_interval``-th sample).

Frame = what the ADMap fusion test pipeline hands the model:

* images: the six ``cams[*].data_path`` JPEGs (RGB);
* calibration: ``intrinsics`` = ``cam_intrinsic`` (ADMap: ``camera_intrinsics``); ``camera2ego`` = ``sensor2ego_*`` and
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
  first ``sweeps_num`` by default (the loader's ``test_mode=True``), or, with
  ``sweep_choice="random"``, ``np.random.choice(len(sweeps), sweeps_num, replace=False)`` in the
  order drawn, as the official configs run (they leave ``test_mode=False``); ``sweep_seed``
  seeds sample ``k``'s draw with ``sweep_seed + k`` (``None``: numpy's global generator,
  unseeded as in the research code). Then ``CustomPointsRangeFilter`` with
  ``point_cloud_range`` (default the ADMap nuScenes configs' ``[-15, -30, -5, 15, 30, 3]``;
  ``None`` keeps the whole cloud): strict on both sides (:mod:`admap.data.points_range`).

Info-file spellings: MapTR's converter writes ``cam_intrinsic`` and ``map_location``, ADMap's
``camera_intrinsics`` and ``location`` (and ``annotation``, the map vectors); either is read,
and :attr:`NuScenesDataset.fields_read` / :meth:`NuScenesDataset.info_variant` say which.

File paths in the info file usually carry the converter's data root (``./data/nuscenes/...``);
a path is looked up as given, then under ``root`` with ever shorter leading parts removed.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from admap.config.constants import NUSCENES_CAMERAS
from admap.data.frame import FrameError, SensorFrame
from admap.data.info_files import (
    InfoSamples,
    array,
    field,
    field_variant,
    load_infos,
    number,
    pose,
    quaternion_matrix,
    read_image,
    resolve,
    rigid,
)
from admap.data.points_range import NUSCENES_POINT_CLOUD_RANGE, check_range, points_range_filter

SWEEPS_NUM = 9
LOAD_DIM = 5
REMOVE_CLOSE_RADIUS = 1.0
CAMERA2EGO_MODES = ("sensor2ego", "sensor2lidar")
SWEEP_CHOICES = ("first", "random")
INTRINSICS_KEYS = ("cam_intrinsic", "camera_intrinsics")     # MapTR's converter, ADMap's dataset
VARIANTS = {"intrinsics": INTRINSICS_KEYS, "location": ("map_location", "location"),
            "annotation": ("annotation",)}

__all__ = [
    "InfoSamples",
    "NuScenesDataset",
    "array",
    "camera_calibration",
    "field",
    "load_infos",
    "multi_sweep_points",
    "number",
    "official_lidar2img",
    "pose",
    "quaternion_matrix",
    "read_image",
    "read_points_bin",
    "remove_close",
    "resolve",
    "rigid",
    "sweep_points",
]


def sensor2lidar(info: Mapping, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(R 3x3, t 3) of ``sensor2lidar_rotation`` / ``_translation`` (a point maps to ``R p + t``)."""
    r = array(field(info, "sensor2lidar_rotation", where), f"{where}.sensor2lidar_rotation", (3, 3))
    t = array(field(info, "sensor2lidar_translation", where), f"{where}.sensor2lidar_translation", (3,))
    return r, t


def read_points_bin(path: Path, where: str, dims: int = LOAD_DIM) -> np.ndarray:
    """A ``.pcd.bin``: raw float32, ``dims`` values per point (``np.fromfile(...).reshape(-1, dims)``)."""
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as exc:
        raise FrameError(where, f"cannot read {path} ({exc.strerror or exc})") from None
    if raw.size % dims:
        raise FrameError(where, f"{path}: expected float32 x {dims} per point, got {raw.size * 4} bytes")
    return raw.reshape(-1, dims).astype(np.float32)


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


def multi_sweep_points(info: Mapping, root: Path, where: str, sweeps_num: int = SWEEPS_NUM,
                       rng=None) -> np.ndarray:
    """The key frame plus up to ``sweeps_num`` sweeps (module docstring), N x 5 float32. With
    more sweeps than ``sweeps_num``: the first ones, or ``rng.choice(...)``'s when ``rng`` (a
    ``np.random.RandomState`` or ``np.random`` itself) is given."""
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
    if len(sweeps) <= sweeps_num:
        choices = range(len(sweeps))
    elif rng is None:
        choices = range(sweeps_num)
    else:
        choices = [int(i) for i in rng.choice(len(sweeps), sweeps_num, replace=False)]
    for i in choices:
        at = f"{where}.sweeps[{i}]"
        sweep = sweeps[i]
        pts = read_points_bin(resolve(root, field(sweep, "data_path", at), f"{at}.data_path"), f"{at}.data_path")
        r, t = sensor2lidar(sweep, at)
        lag = ts - number(field(sweep, "timestamp", at), f"{at}.timestamp") / 1e6
        clouds.append(sweep_points(pts, r, t, lag))
    return np.concatenate(clouds).astype(np.float32, copy=False)


# ----------------------------------------------------------------------------- frames

def camera_intrinsics(cam: Mapping, at: str) -> tuple[np.ndarray, str]:
    """(K 3x3, the key it was read from): ``cam_intrinsic`` (MapTR) or ``camera_intrinsics`` (ADMap)."""
    value, key = field_variant(cam, INTRINSICS_KEYS, at)
    return array(value, f"{at}.{key}", (3, 3)), key


def camera_calibration(info: Mapping, name: str, lidar2ego: np.ndarray, where: str,
                       mode: str = "sensor2ego") -> tuple[np.ndarray, np.ndarray]:
    """(intrinsics 3x3, camera2ego 4x4) of camera ``name`` (module docstring: calibration)."""
    cams = field(info, "cams", where)
    at = f"{where}.cams.{name}"
    if not isinstance(cams, Mapping) or name not in cams:
        have = sorted(cams) if isinstance(cams, Mapping) else type(cams).__name__
        raise FrameError(at, f"camera missing from the info file (it has {have})")
    cam = cams[name]
    k, _ = camera_intrinsics(cam, at)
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
    k, _ = camera_intrinsics(cam, "cam")
    viewpad[:k.shape[0], :k.shape[1]] = k
    return viewpad @ rt.T


class NuScenesDataset(InfoSamples):
    """The samples of one info pickle under the nuScenes data root ``root`` (module docstring)."""

    variants = VARIANTS

    def __init__(self, root, info_path, camera_names: Sequence[str] = NUSCENES_CAMERAS,
                 sweeps_num: int = SWEEPS_NUM, load_interval: int = 1, camera2ego: str = "sensor2ego",
                 point_cloud_range: Sequence[float] | None = NUSCENES_POINT_CLOUD_RANGE,
                 sweep_choice: str = "first", sweep_seed: int | None = 0):
        if camera2ego not in CAMERA2EGO_MODES:
            raise FrameError("camera2ego", f"expected one of {list(CAMERA2EGO_MODES)}, got {camera2ego!r}")
        if sweep_choice not in SWEEP_CHOICES:
            raise FrameError("sweep_choice", f"expected one of {list(SWEEP_CHOICES)}, got {sweep_choice!r}")
        if sweep_seed is not None and (isinstance(sweep_seed, bool) or not isinstance(sweep_seed, int)
                                       or sweep_seed < 0):
            raise FrameError("sweep_seed", f"expected a non-negative integer or None, got {sweep_seed!r}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise FrameError("root", f"{self.root} is not a directory (the nuScenes data root)")
        self.info_path = Path(info_path)
        infos = load_infos(self.info_path, "infos")
        self._set_infos(infos, "infos", load_interval)
        self.camera_names = tuple(camera_names)
        self.sweeps_num = int(sweeps_num)
        self.camera2ego = camera2ego
        self.point_cloud_range = None if point_cloud_range is None else check_range(point_cloud_range)
        self.sweep_choice = sweep_choice
        self.sweep_seed = sweep_seed

    def sweep_rng(self, position: int):
        """The generator of sample ``position``'s sweep draw (``None``: the first sweeps)."""
        if self.sweep_choice == "first":
            return None
        return np.random if self.sweep_seed is None else np.random.RandomState(self.sweep_seed + position)

    def points(self, key: int | str, range_filter: bool = True) -> np.ndarray:
        """Sample ``key``'s multi-sweep cloud, N x 5 float32, range-filtered unless ``range_filter=False``."""
        info, where = self.sample(key)
        pts = multi_sweep_points(info, self.root, where, self.sweeps_num, self.sweep_rng(self.index(key)))
        return points_range_filter(pts, self.point_cloud_range) if range_filter else pts

    def frame(self, key: int | str, with_points: bool = True) -> SensorFrame:
        """Sample ``key`` as a validated :class:`SensorFrame` (``frame_id`` = token, no GT);
        ``with_points=False`` skips the lidar files (camera-only models)."""
        info, where = self.sample(key)
        lidar2ego = pose(info, "lidar2ego", where)
        cams = field(info, "cams", where)
        images, intr, c2e = {}, {}, {}
        for name in self.camera_names:
            k, m = camera_calibration(info, name, lidar2ego, where, self.camera2ego)
            self.variant_field(cams[name], "intrinsics", f"{where}.cams.{name}")
            path = resolve(self.root, field(cams[name], "data_path", f"{where}.cams.{name}"),
                           f"{where}.cams.{name}.data_path")
            images[name] = read_image(path, f"{where}.cams.{name}.data_path")
            intr[name], c2e[name] = k, m
        points = self.points(key) if with_points else np.zeros((0, LOAD_DIM), np.float32)
        frame = SensorFrame(images=images, intrinsics=intr, camera2ego=c2e, lidar2ego=lidar2ego,
                            points=points, frame_id=str(info["token"]))
        return frame.validate(required_cameras=self.camera_names)
