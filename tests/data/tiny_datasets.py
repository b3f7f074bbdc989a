"""Tiny nuScenes / Argoverse 2 datasets in the official on-disk layouts, made from synthetic scenes.

nuScenes: ``samples/<CAM>/*.jpg``, ``samples/LIDAR_TOP/*.pcd.bin`` (float32 x 5, column 4 a
ring index as in the real files), ``sweeps/LIDAR_TOP/*.pcd.bin``, an info pickle with the
converter's keys (paths prefixed ``./data/nuscenes/`` as the converter writes them) and
``nuscenes_map_anns_val.json``. The synthetic cloud's ten sweeps (time lag 0, 0.05, ...)
become the key frame and nine sweep files, each stored in its own sensor frame: rotated by a
multiple of 90 degrees about z with no translation, which float arithmetic inverts exactly.

Argoverse 2: ``<split>/<log>/sensors/cameras/<ring>/<ts>.jpg``, and when pyarrow is importable
``sensors/lidar/<ts>.feather``, ``calibration/{intrinsics,egovehicle_SE3_sensor}.feather`` and
``city_SE3_egovehicle.feather``; the MapTRv2 converter's ``{"samples": [...]}`` pickle and a GT
JSON.

Each writer also returns the frames as the official loaders will read them (images decoded
from the JPEGs, sweep points the loader removes left out, then the official range filter:
``lo < p < hi`` on x, y, z), so a test can compare a reader with the synthetic frames it came
from. ``variant="admap"`` writes the spellings of ADMap's dataset class instead of MapTR's
converter (``camera_intrinsics`` / ``location`` / ``annotation``; AV2: ``cam_intrinsics``).
"""
from __future__ import annotations

import functools
import pickle
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from admap.config.constants import AV2_CAMERAS, NUSCENES_CAMERAS
from admap.data.frame import SensorFrame, decode_image, encode_image, rigid_inverse
from admap.data.official_format import write_gt

PREFIX = "./data/nuscenes"
SWEEP_US = 50_000
SAMPLE_US = 500_000
T0_US = 1_533_151_603_547_590
JPEG_QUALITY = 90
NUSCENES_RANGE = (-15.0, -30.0, -5.0, 15.0, 30.0, 3.0)
AV2_RANGE = (-30.0, -15.0, -5.0, 30.0, 15.0, 3.0)


@dataclass
class TinyDataset:
    root: Path
    info: Path
    gt: Path
    frames: list[SensorFrame]   # as the official loaders read them, with GT
    infos: list[dict]


def matrix_quaternion(r: np.ndarray) -> list[float]:
    """(w, x, y, z) of a rotation matrix (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    return [float(v) for v in q]


def yaw90(k: int) -> np.ndarray:
    """Rotation by ``k`` x 90 degrees about z, entries exactly 0 / +-1."""
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][k % 4]
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def write_bin(path: Path, points: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.ascontiguousarray(points, dtype="<f4").tofile(path)


def write_jpeg(path: Path, img: np.ndarray) -> np.ndarray:
    """Write ``img`` as JPEG; return it as decoded from the file."""
    data = encode_image(img, "jpg", JPEG_QUALITY)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return decode_image(data, str(path))


def write_pickle(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(obj, protocol=2))
    return path


def in_range(points: np.ndarray, pc_range) -> np.ndarray:
    """The points strictly inside ``pc_range`` (mmdet3d ``in_range_3d``), order kept."""
    xyz = points[:, :3].astype(np.float32)
    lo, hi = np.float32(pc_range[:3]), np.float32(pc_range[3:])
    return points[np.all((xyz > lo) & (xyz < hi), axis=1)]


def close_mask(points: np.ndarray, radius: float = 1.0) -> np.ndarray:
    return (np.abs(points[:, 0]) < radius) & (np.abs(points[:, 1]) < radius)


def nuscenes_sample(root: Path, frame: SensorFrame, index: int, variant: str = "maptr") -> tuple[dict, SensorFrame]:
    """Write one synthetic frame's files; (info dict, frame as the loader reads it)."""
    token = f"{index:032x}"
    ts = T0_US + index * SAMPLE_US
    lidar2ego = np.asarray(frame.lidar2ego, dtype=np.float64)
    cams, images = {}, {}
    for name in NUSCENES_CAMERAS:
        rel = f"samples/{name}/n008__{name}__{ts}.jpg"
        images[name] = write_jpeg(root / rel, frame.images[name])
        c2e = np.asarray(frame.camera2ego[name], dtype=np.float64)
        s2l = rigid_inverse(lidar2ego) @ c2e
        cams[name] = {
            "data_path": f"{PREFIX}/{rel}", "type": name, "sample_data_token": f"{token}{name}",
            "sensor2ego_translation": c2e[:3, 3].tolist(), "sensor2ego_rotation": matrix_quaternion(c2e[:3, :3]),
            "ego2global_translation": [0.0, 0.0, 0.0], "ego2global_rotation": [1.0, 0.0, 0.0, 0.0],
            "timestamp": ts, "sensor2lidar_rotation": s2l[:3, :3], "sensor2lidar_translation": s2l[:3, 3],
            ("camera_intrinsics" if variant == "admap" else "cam_intrinsic"):
                np.asarray(frame.intrinsics[name], dtype=np.float64),
        }
    pts = np.asarray(frame.points, dtype=np.float32)
    lags = np.unique(pts[:, 4])
    ring = (np.arange(len(pts)) % 32).astype(np.float32)
    key = pts[pts[:, 4] == lags[0]].copy()
    key_file = key.copy()
    key_file[:, 4] = ring[:len(key)]
    lidar_rel = f"samples/LIDAR_TOP/n008__LIDAR_TOP__{ts}.pcd.bin"
    write_bin(root / lidar_rel, key_file)
    expected, sweeps = [key], []
    for k, lag in enumerate(lags[1:], start=1):
        sweep = pts[pts[:, 4] == lag]
        sweep = sweep[~close_mask(sweep)]
        r = yaw90(k)
        stored = sweep.copy()
        stored[:, :3] = sweep[:, :3] @ r    # R^T p, row-wise
        stored[:, 4] = ring[:len(sweep)]
        sweep_ts = ts - k * SWEEP_US
        sweep = sweep.copy()
        sweep[:, 4] = ts / 1e6 - sweep_ts / 1e6    # the loader's lag: float64 seconds, stored as float32
        expected.append(sweep)
        rel = f"sweeps/LIDAR_TOP/n008__LIDAR_TOP__{sweep_ts}.pcd.bin"
        write_bin(root / rel, stored)
        sweeps.append({
            "data_path": f"{PREFIX}/{rel}", "type": "lidar", "sample_data_token": f"{token}sweep{k}",
            "sensor2ego_translation": lidar2ego[:3, 3].tolist(),
            "sensor2ego_rotation": matrix_quaternion(lidar2ego[:3, :3]),
            "ego2global_translation": [0.0, 0.0, 0.0], "ego2global_rotation": [1.0, 0.0, 0.0, 0.0],
            "timestamp": sweep_ts, "sensor2lidar_rotation": r, "sensor2lidar_translation": np.zeros(3),
        })
    info = {
        "lidar_path": f"{PREFIX}/{lidar_rel}", "token": token, "prev": "", "next": "", "can_bus": np.zeros(18),
        "frame_idx": index, "sweeps": sweeps, "cams": cams, "scene_token": "scene-tiny",
        "lidar2ego_translation": lidar2ego[:3, 3].tolist(), "lidar2ego_rotation": matrix_quaternion(lidar2ego[:3, :3]),
        "ego2global_translation": [600.0 + index, 1600.0, 0.0], "ego2global_rotation": [1.0, 0.0, 0.0, 0.0],
        "timestamp": ts, ("location" if variant == "admap" else "map_location"): "singapore-onenorth",
        "gt_boxes": np.zeros((0, 7)), "gt_names": np.array([], dtype="<U1"), "gt_velocity": np.zeros((0, 2)),
        "num_lidar_pts": np.zeros(0, dtype=np.int64), "num_radar_pts": np.zeros(0, dtype=np.int64),
        "valid_flag": np.zeros(0, dtype=bool),
    }
    if variant == "admap":
        info["annotation"] = _annotation(frame)
    read = SensorFrame(images=images, intrinsics=dict(frame.intrinsics), camera2ego=dict(frame.camera2ego),
                       lidar2ego=frame.lidar2ego, points=in_range(np.concatenate(expected), NUSCENES_RANGE),
                       gt=frame.gt, frame_id=token)
    return info, read


def _annotation(frame: SensorFrame) -> dict[str, list[np.ndarray]]:
    """The frame's GT as the converters' ``annotation``: ``{class name: [polyline arrays]}``."""
    out: dict[str, list[np.ndarray]] = {"divider": [], "ped_crossing": [], "boundary": []}
    for el in frame.gt or []:
        out.setdefault(el.cls, []).append(np.asarray(el.points, dtype=np.float64))
    return out


def write_nuscenes(root: Path, frames: list[SensorFrame], variant: str = "maptr") -> TinyDataset:
    root.mkdir(parents=True, exist_ok=True)
    infos, read = [], []
    for i, frame in enumerate(frames):
        info, fr = nuscenes_sample(root, frame, i, variant)
        infos.append(info)
        read.append(fr)
    info_path = write_pickle(root / "nuscenes_map_infos_temporal_val.pkl",
                             {"infos": infos[::-1], "metadata": {"version": "v1.0-trainval"}})
    gt_path = write_gt(root / "nuscenes_map_anns_val.json", {f.frame_id: f.gt for f in read})
    return TinyDataset(root, info_path, gt_path, read, infos)


def write_av2(root: Path, frames: list[SensorFrame], split: str = "val", variant: str = "maptr") -> TinyDataset:
    """Seven ring cameras from the six synthetic ones (``ring_side_left`` repeats ``CAM_BACK_LEFT``;
    ``ring_front_center`` cropped to 900 x 700 so the padding shows)."""
    source = [*NUSCENES_CAMERAS, "CAM_BACK_LEFT"]
    samples, read = [], []
    for i, frame in enumerate(frames):
        log = f"00000000-0000-0000-0000-{i:012d}"
        ts = T0_US * 1000 + i * 100_000_000
        base = root / split / log / "sensors"
        cams, images, intr, c2e = {}, {}, {}, {}
        for ring, src in zip(AV2_CAMERAS, source):
            img = frame.images[src]
            if ring == "ring_front_center":
                img = np.ascontiguousarray(img[:, :700])
            path = base / "cameras" / ring / f"{ts + 1000 * len(cams)}.jpg"
            images[ring] = write_jpeg(path, img)
            intr[ring] = np.asarray(frame.intrinsics[src], dtype=np.float64)
            cam2lidar = rigid_inverse(frame.lidar2ego) @ frame.camera2ego[src]
            c2e[ring] = cam2lidar
            k_key = "cam_intrinsics" if variant == "admap" else "intrinsics"
            cams[ring] = {"img_fpath": str(path), k_key: intr[ring], "extrinsics": rigid_inverse(cam2lidar),
                          "e2g_translation": np.zeros(3), "e2g_rotation": np.eye(3)}
        lidar = base / "lidar" / f"{ts}.feather"
        pts = np.asarray(frame.points, dtype=np.float32)
        try:
            import pyarrow as pa
            import pyarrow.feather as feather
        except ImportError:
            pass
        else:
            lidar.parent.mkdir(parents=True, exist_ok=True)
            table = pa.table({"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2],
                              "intensity": np.clip(pts[:, 3], 0, 255).astype(np.uint8),
                              "laser_number": (np.arange(len(pts)) % 32).astype(np.uint8),
                              "offset_ns": (pts[:, 4] * 1e9).astype(np.int32)})
            feather.write_feather(table, str(lidar))
            _write_av2_calibration(root / split / log, ts, intr, c2e, {r: im.shape for r, im in images.items()})
        expected = np.zeros_like(pts)
        expected[:, :3] = pts[:, :3]
        expected[:, 3] = np.clip(pts[:, 3], 0, 255).astype(np.uint8)
        token = f"{log}_{ts}"
        samples.append({"e2g_translation": np.array([10.0 * i, 0.0, 0.0]), "e2g_rotation": np.eye(3), "cams": cams,
                        "lidar_path": str(lidar), "timestamp": str(ts), "log_id": log, "token": token,
                        "sample_idx": i, "annotation": _annotation(frame)})
        read.append(SensorFrame(images=images, intrinsics=intr, camera2ego=c2e, lidar2ego=np.eye(4),
                                points=in_range(expected, AV2_RANGE), gt=frame.gt, frame_id=token))
    info_path = write_pickle(root / f"av2_map_infos_{split}.pkl", {"samples": samples[::-1]})
    gt_path = write_gt(root / f"av2_gt_map_anns_{split}.json", {f.frame_id: f.gt for f in read})
    return TinyDataset(root, info_path, gt_path, read, samples)


def _write_av2_calibration(log_dir: Path, ts: int, intr: dict, cam2ego: dict, shapes: dict) -> None:
    """``calibration/*.feather`` and ``city_SE3_egovehicle.feather`` in the av2 sensor layout."""
    import pyarrow as pa
    import pyarrow.feather as feather

    names = list(intr)
    (log_dir / "calibration").mkdir(parents=True, exist_ok=True)
    feather.write_feather(pa.table({
        "sensor_name": names, "fx_px": [intr[n][0, 0] for n in names], "fy_px": [intr[n][1, 1] for n in names],
        "cx_px": [intr[n][0, 2] for n in names], "cy_px": [intr[n][1, 2] for n in names],
        "k1": [0.0] * len(names), "k2": [0.0] * len(names), "k3": [0.0] * len(names),
        "height_px": [shapes[n][0] for n in names], "width_px": [shapes[n][1] for n in names]}),
        str(log_dir / "calibration" / "intrinsics.feather"))
    quats = [matrix_quaternion(cam2ego[n][:3, :3]) for n in names]
    feather.write_feather(pa.table({
        "sensor_name": names, **{k: [q[i] for q in quats] for i, k in enumerate(("qw", "qx", "qy", "qz"))},
        **{k: [float(cam2ego[n][i, 3]) for n in names] for i, k in enumerate(("tx_m", "ty_m", "tz_m"))}}),
        str(log_dir / "calibration" / "egovehicle_SE3_sensor.feather"))
    feather.write_feather(pa.table({"timestamp_ns": [ts], "qw": [1.0], "qx": [0.0], "qy": [0.0], "qz": [0.0],
                                    "tx_m": [5.0], "ty_m": [0.0], "tz_m": [0.0]}),
                          str(log_dir / "city_SE3_egovehicle.feather"))


@functools.cache
def synthetic_frames(seed: int = 1000, count: int = 2) -> tuple[SensorFrame, ...]:
    from admap.data.synthetic import generate_frame

    return tuple(generate_frame(seed, k) for k in range(count))


_TMP: list[Path] = []


def _tmpdir(name: str) -> Path:
    import atexit

    d = Path(tempfile.mkdtemp(prefix=f"admap_{name}_"))
    if not _TMP:
        atexit.register(lambda: [shutil.rmtree(p, ignore_errors=True) for p in _TMP])
    _TMP.append(d)
    return d


@functools.cache
def shared_nuscenes() -> TinyDataset:
    """One tiny nuScenes dataset (two synthetic frames) per test process."""
    return write_nuscenes(_tmpdir("nuscenes"), list(synthetic_frames()))


@functools.cache
def shared_av2() -> TinyDataset:
    return write_av2(_tmpdir("av2"), list(synthetic_frames()))
