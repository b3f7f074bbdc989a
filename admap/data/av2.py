"""Argoverse 2 samples from the official MapTR(v2) / ADMap info pickle, as their test pipeline loads them.

The info file is what ``tools/maptrv2/custom_av2_map_converter.py`` (and ADMap's copy, and
MapTR v1's ``tools/data_converter/av2_converter.py``) writes: ``{"samples": [...]}``, one dict
per lidar sweep with ``token`` (``<log_id>_<timestamp_ns>``), ``timestamp``, ``log_id``,
``lidar_path`` (v1: ``lidar_fpath``), ``e2g_translation`` / ``e2g_rotation`` (3x3) and
``cams``: per ring camera ``img_fpath``, ``intrinsics`` (3x3 K) and ``extrinsics`` (4x4
ego -> camera, the av2 ``PinholeCamera.extrinsics``). As the official dataset does, samples
are ordered by ``timestamp`` and every ``load_interval``-th one is kept (the configs' val
split uses 4; the GT file made from it then lists those samples).

Frame = what the official test pipeline hands the model:

* images: the seven ring JPEGs (RGB), each padded bottom/right to the largest height and
  width among them (``CustomLoadMultiViewImageFromFiles(padding=True)``: 2048 x 2048 for the
  1550 x 2048 / 2048 x 1550 rings), so the network resize sees the official 2048 x 2048
  canvas; padding moves no pixel, the intrinsics stay those of the file. The padding colour
  is RGB (0, 0, 128), not grey: the official loader pads the BGR image that ``mmcv.imread``
  returns with ``mmcv.impad(..., pad_val=128)``, which hands OpenCV's ``copyMakeBorder`` the
  scalar 128, i.e. the colour (128, 0, 0, 0): blue 128, green and red 0 (:data:`PAD_RGB`);
* calibration: the lidar frame is the ego frame (``lidar2ego`` = identity),
  ``camera2ego = inv(extrinsics)``, ``intrinsics = K`` (``intrinsics`` in the converters'
  files, ``cam_intrinsics`` where ADMap's dataset reads it);
* points: the sweep's ``.feather`` columns x, y, z, intensity (ego frame, ``load_dim=4``),
  plus a zero time-lag column to make the N x 5 frame layout (the av2 models read 4
  channels), then ``CustomPointsRangeFilter`` with ``point_cloud_range`` (default the AV2
  configs' ``[-30, -15, -5, 30, 15, 3]``; strict on both sides, :mod:`admap.data.points_range`).
  Reading feather files needs ``pyarrow`` (``pip install 'admap[av2]'``); frames without
  points (camera-only models) do not.

Without an info file, :meth:`AV2Dataset.from_logs` builds the same sample dicts from the
sensor dataset's own files, as the converter does with the av2 API: one sample per lidar
sweep, each ring camera's nearest image (none further than 25 ms, half the ring cameras'
shutter interval, else the sample is dropped), ``calibration/intrinsics.feather`` and
``calibration/egovehicle_SE3_sensor.feather`` for K and the extrinsics,
``city_SE3_egovehicle.feather`` for the ego pose (needs pyarrow).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from admap.config.constants import AV2_CAMERAS, AV2_PAD_RGB
from admap.data.frame import FrameError, SensorFrame, check_rigid, rigid_inverse
from admap.data.info_files import InfoSamples, array, field, load_infos, quaternion_matrix, read_image, resolve, rigid
from admap.data.points_range import AV2_POINT_CLOUD_RANGE, check_range, points_range_filter

PAD_VALUE = 128                 # the config's pad_val, as mmcv passes it to OpenCV (a scalar)
PAD_RGB = AV2_PAD_RGB           # what that scalar paints on the BGR image, in RGB order: (0, 0, PAD_VALUE)
INTRINSICS_KEYS = ("intrinsics", "cam_intrinsics")
VARIANTS = {"intrinsics": INTRINSICS_KEYS, "annotation": ("annotation",), "lidar_path": ("lidar_path", "lidar_fpath")}
LIDAR_COLUMNS = ("x", "y", "z", "intensity")
MAX_RING_SYNC_NS = 25_000_000


def pad_images(images: Mapping[str, np.ndarray], value=PAD_RGB,
               size: tuple[int, int] | None = None) -> dict[str, np.ndarray]:
    """Every RGB image padded bottom/right to the largest height and width (at least ``size``,
    e.g. a config's ``source_image_size``, for frames that arrive unpadded) with the colour
    ``value`` (default :data:`PAD_RGB`, the official loader's padding; module docstring)."""
    h = max([i.shape[0] for i in images.values()] + ([int(size[0])] if size else []))
    w = max([i.shape[1] for i in images.values()] + ([int(size[1])] if size else []))
    out = {}
    for name, img in images.items():
        if img.shape[:2] == (h, w):
            out[name] = img
            continue
        canvas = np.empty((h, w, img.shape[2]), dtype=img.dtype)
        canvas[...] = np.asarray(value, dtype=img.dtype)
        canvas[:img.shape[0], :img.shape[1]] = img
        out[name] = canvas
    return out


def read_feather(path: Path, where: str, columns: Sequence[str]) -> dict[str, np.ndarray]:
    """``columns`` of a feather file as numpy arrays (needs pyarrow)."""
    try:
        import pyarrow.feather as feather
    except ImportError:
        raise FrameError(where, f"{path}: reading Argoverse 2 .feather files needs pyarrow "
                                "(pip install 'admap[av2]')") from None
    try:
        table = feather.read_table(str(path), columns=list(columns))
    except (OSError, ValueError, KeyError) as exc:
        raise FrameError(where, f"{path}: not a feather file with columns {list(columns)} ({exc})") from None
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in columns}


def read_lidar_feather(path: Path, where: str) -> np.ndarray:
    """An av2 sweep file -> N x 5 float32 (x, y, z, intensity, 0)."""
    table = read_feather(path, where, LIDAR_COLUMNS)
    cols = [np.asarray(table[c], dtype=np.float32) for c in LIDAR_COLUMNS]
    return np.stack([*cols, np.zeros_like(cols[0])], axis=1)


def _poses(table: Mapping[str, np.ndarray], where: str) -> list[np.ndarray]:
    return [rigid(quaternion_matrix([table[k][i] for k in ("qw", "qx", "qy", "qz")], f"{where}[{i}]"),
                  [table[k][i] for k in ("tx_m", "ty_m", "tz_m")], f"{where}[{i}]")
            for i in range(len(table["qw"]))]


def log_infos(log_dir: Path, camera_names: Sequence[str] = AV2_CAMERAS,
              max_sync_ns: int = MAX_RING_SYNC_NS) -> list[dict]:
    """The converter's sample dicts for one av2 sensor log directory (module docstring)."""
    log_dir = Path(log_dir)
    pose_cols = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
    cal = log_dir / "calibration"
    intr = read_feather(cal / "intrinsics.feather", "intrinsics",
                        ("sensor_name", "fx_px", "fy_px", "cx_px", "cy_px"))
    ext = read_feather(cal / "egovehicle_SE3_sensor.feather", "egovehicle_SE3_sensor", ("sensor_name", *pose_cols))
    city = read_feather(log_dir / "city_SE3_egovehicle.feather", "city_SE3_egovehicle", ("timestamp_ns", *pose_cols))
    ego_SE3_sensor = dict(zip([str(n) for n in ext["sensor_name"]], _poses(ext, "egovehicle_SE3_sensor")))
    city_SE3_ego = dict(zip([int(t) for t in city["timestamp_ns"]], _poses(city, "city_SE3_egovehicle")))
    cams = {}
    for name in camera_names:
        rows = [i for i, n in enumerate(intr["sensor_name"]) if str(n) == name]
        if not rows or name not in ego_SE3_sensor:
            raise FrameError(f"{cal}", f"no calibration for camera {name}")
        i = rows[0]
        k = np.array([[intr["fx_px"][i], 0.0, intr["cx_px"][i]], [0.0, intr["fy_px"][i], intr["cy_px"][i]],
                      [0.0, 0.0, 1.0]], dtype=np.float64)
        files = sorted((log_dir / "sensors" / "cameras" / name).glob("*.jpg"))
        cams[name] = (k, rigid_inverse(ego_SE3_sensor[name]), np.array([int(f.stem) for f in files]), files)
    samples = []
    for lidar in sorted((log_dir / "sensors" / "lidar").glob("*.feather")):
        ts = int(lidar.stem)
        entry = {}
        for name, (k, extrinsics, stamps, files) in cams.items():
            if not len(stamps):
                break
            j = int(np.argmin(np.abs(stamps - ts)))
            if abs(int(stamps[j]) - ts) > max_sync_ns:
                break
            entry[name] = {"img_fpath": str(files[j]), "intrinsics": k, "extrinsics": extrinsics}
        if len(entry) < len(cams):
            continue
        pose = city_SE3_ego.get(ts, np.eye(4))
        samples.append({"e2g_translation": pose[:3, 3], "e2g_rotation": pose[:3, :3], "cams": entry,
                        "lidar_path": str(lidar), "timestamp": str(ts), "log_id": log_dir.name,
                        "token": f"{log_dir.name}_{ts}"})
    return samples


class AV2Dataset(InfoSamples):
    """The samples of one av2 info pickle under the av2 data root ``root`` (or, with ``infos``,
    of sample dicts made elsewhere, e.g. :meth:`from_logs`)."""

    variants = VARIANTS

    def __init__(self, root, info_path, camera_names: Sequence[str] = AV2_CAMERAS, load_interval: int = 1,
                 pad: bool = True, infos: list[dict] | None = None,
                 point_cloud_range: Sequence[float] | None = AV2_POINT_CLOUD_RANGE):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FrameError("root", f"{self.root} is not a directory (the Argoverse 2 data root)")
        self.info_path = Path(info_path)
        if infos is None:
            infos = load_infos(self.info_path, "samples")
        self._set_infos(infos, "samples", load_interval)
        self.camera_names = tuple(camera_names)
        self.pad = pad
        self.point_cloud_range = None if point_cloud_range is None else check_range(point_cloud_range)

    @classmethod
    def from_logs(cls, root, split: str = "val", camera_names: Sequence[str] = AV2_CAMERAS,
                  **kwargs) -> AV2Dataset:
        """The samples of every log under ``root/split``, read from the sensor files themselves."""
        split_dir = Path(root) / split
        if not split_dir.is_dir():
            raise FrameError("split", f"{split_dir} is not a directory of av2 logs")
        logs = sorted(p for p in split_dir.iterdir() if (p / "sensors" / "lidar").is_dir())
        infos = [info for log in logs for info in log_infos(log, camera_names)]
        return cls(root, split_dir, camera_names=camera_names, infos=infos, **kwargs)

    def frame(self, key: int | str, with_points: bool = True) -> SensorFrame:
        """Sample ``key`` as a validated :class:`SensorFrame` (``frame_id`` = token, no GT)."""
        info, where = self.sample(key)
        cams = field(info, "cams", where)
        images, intr, c2e = {}, {}, {}
        for name in self.camera_names:
            at = f"{where}.cams.{name}"
            if not isinstance(cams, Mapping) or name not in cams:
                have = sorted(cams) if isinstance(cams, Mapping) else type(cams).__name__
                raise FrameError(at, f"camera missing from the info file (it has {have})")
            cam = cams[name]
            k, k_name = self.variant_field(cam, "intrinsics", at)
            intr[name] = array(k, f"{at}.{k_name}", (3, 3))
            ego2cam = check_rigid(array(field(cam, "extrinsics", at), f"{at}.extrinsics", (4, 4)),
                                  f"{at}.extrinsics")
            c2e[name] = rigid_inverse(ego2cam)
            images[name] = read_image(resolve(self.root, field(cam, "img_fpath", at), f"{at}.img_fpath"),
                                      f"{at}.img_fpath")
        if self.pad:
            images = pad_images(images)
        points = np.zeros((0, 5), np.float32)
        if with_points:
            points = points_range_filter(self.points_unfiltered(info, where), self.point_cloud_range)
        frame = SensorFrame(images=images, intrinsics=intr, camera2ego=c2e, lidar2ego=np.eye(4), points=points,
                            frame_id=str(info["token"]))
        return frame.validate(required_cameras=self.camera_names)

    def points_unfiltered(self, info: Mapping, where: str) -> np.ndarray:
        """The sample's sweep as N x 5 float32, before the range filter."""
        path, key_name = self.variant_field(info, "lidar_path", where)
        return read_lidar_feather(resolve(self.root, path, f"{where}.{key_name}"), f"{where}.{key_name}")
