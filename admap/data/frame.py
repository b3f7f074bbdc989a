"""One multi-sensor sample (six cameras + lidar + optional map ground truth) and its files.

Directory layout (the same one the service client posts)::

    <CAM_NAME>.jpg | <CAM_NAME>.png   one RGB image per camera
    calibration.json                  {"cameras": {NAME: {"intrinsics": 3x3, "camera2ego": 4x4}},
                                       "lidar2ego": 4x4}
    points.bin                        raw little-endian float32, N x 5 (x, y, z, intensity, time lag)
    gt.json                           optional {"id": str, "elements": [{"class", "points"}]}

:func:`encode_frame` / :func:`decode_frame` map a frame to and from these files as bytes,
so a server can validate an upload without touching the disk.
"""
from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from admap.config.constants import MAP_CLASSES_CENTERLINE
from admap.config.constants import NUSCENES_CAMERAS as CAMERA_NAMES
from admap.data.image_stream import ImageStreamError, check_image_stream

POINT_DIMS = 5
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")
CALIBRATION_FILE = "calibration.json"
POINTS_FILE = "points.bin"
GT_FILE = "gt.json"
RIGID_TOL = 1e-3


class FrameError(ValueError):
    """A frame field is missing or malformed; ``field`` names it (e.g. ``cameras.CAM_FRONT.intrinsics``)."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name


@dataclass
class MapElement:
    """A map element polyline in the lidar frame (metres), K x 2 (x, y) or K x 3 (x, y, z: the
    AV2 3-D configs); ``score`` only for predictions."""

    cls: str
    points: np.ndarray
    score: float | None = None

    def to_json(self) -> dict:
        out = {"class": self.cls, "points": np.asarray(self.points, dtype=float).round(4).tolist()}
        if self.score is not None:
            out["score"] = float(self.score)
        return out

    @classmethod
    def from_json(cls, obj: Mapping, where: str = "element") -> MapElement:
        if not isinstance(obj, Mapping) or "class" not in obj or "points" not in obj:
            raise FrameError(where, 'expected an object {"class": str, "points": [[x, y(, z)], ...]}')
        score = obj.get("score")
        if score is not None and not (isinstance(score, (int, float)) and math.isfinite(score)):
            raise FrameError(f"{where}.score", f"expected a finite number, got {score!r}")
        try:
            pts = np.asarray(obj["points"], dtype=np.float64)
        except (TypeError, ValueError):
            raise FrameError(f"{where}.points", "expected a list of [x, y] or [x, y, z] numbers") from None
        el = cls(str(obj["class"]), pts, None if score is None else float(score))
        el.validate(where)
        return el

    def validate(self, where: str = "element") -> None:
        if self.cls not in MAP_CLASSES_CENTERLINE:
            raise FrameError(f"{where}.class", f"expected one of {list(MAP_CLASSES_CENTERLINE)}, got {self.cls!r}")
        pts = np.asarray(self.points)
        if pts.ndim != 2 or pts.shape[1] not in (2, 3) or pts.shape[0] < 2:
            raise FrameError(f"{where}.points", f"expected K x 2 or K x 3 points with K >= 2, got shape {pts.shape}")
        if not np.isfinite(pts).all():
            raise FrameError(f"{where}.points", "contains NaN or inf")


@dataclass
class SensorFrame:
    """Camera images (H x W x 3 uint8 RGB) and calibration by camera name, lidar points, GT."""

    images: dict[str, np.ndarray]
    intrinsics: dict[str, np.ndarray]
    camera2ego: dict[str, np.ndarray]
    lidar2ego: np.ndarray
    points: np.ndarray
    gt: list[MapElement] | None = None
    frame_id: str = ""

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.images)

    def validate(self, required_cameras: Iterable[str] | None = CAMERA_NAMES) -> SensorFrame:
        """Raise :class:`FrameError` on the first malformed field; return ``self`` when all is well."""
        validate_frame(self, required_cameras)
        return self

    def lidar2camera(self, name: str) -> np.ndarray:
        """4x4 transform from the lidar frame to camera ``name`` (x right, y down, z forward)."""
        return rigid_inverse(self.camera2ego[name]) @ self.lidar2ego

    def lidar2image(self, name: str) -> np.ndarray:
        """4x4 projection lidar -> raw image pixels (homogeneous; divide by row 2)."""
        k = np.eye(4)
        k[:3, :3] = self.intrinsics[name]
        return k @ self.lidar2camera(name)

    def save(self, directory, image_format: str = "jpg", jpeg_quality: int = 95) -> Path:
        """Write the frame in the directory layout of this module; returns the directory."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        for name, data in encode_frame(self, image_format, jpeg_quality).items():
            (out / name).write_bytes(data)
        return out

    @classmethod
    def load(cls, directory, required_cameras: Iterable[str] | None = CAMERA_NAMES) -> SensorFrame:
        """Read and validate a frame directory."""
        d = Path(directory)
        if not d.is_dir():
            raise FrameError("frame", f"{d} is not a directory")
        wanted = {CALIBRATION_FILE, POINTS_FILE, GT_FILE}
        files = {p.name: p.read_bytes() for p in sorted(d.iterdir())
                 if p.is_file() and (p.name in wanted or p.suffix.lower() in IMAGE_EXTENSIONS)}
        return decode_frame(files, required_cameras, default_id=d.name)


def rigid_inverse(t: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform without a general matrix inverse."""
    t = np.asarray(t, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def _numbers_only(value) -> bool:
    """Whether nested lists / tuples hold only real numbers (no strings, booleans, None)."""
    stack = [value]
    while stack:
        node = stack.pop()
        if isinstance(node, (list, tuple)):
            stack.extend(node)
        elif isinstance(node, bool) or not isinstance(node, (int, float, np.integer, np.floating)):
            return False
    return True


def _matrix(value, where: str, shape: tuple[int, int]) -> np.ndarray:
    what = f"a {shape[0]}x{shape[1]} matrix of finite numbers"
    if isinstance(value, np.ndarray):
        if not (np.issubdtype(value.dtype, np.integer) or np.issubdtype(value.dtype, np.floating)):
            raise FrameError(where, f"expected {what}, got dtype {value.dtype}")
    elif not _numbers_only(value):
        raise FrameError(where, f"expected {what} (JSON numbers, not strings, booleans or null)")
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise FrameError(where, f"expected {what} (at most ~1.8e308 in magnitude)") from None
    if m.shape != shape:
        raise FrameError(where, f"expected {what}, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise FrameError(where, f"expected {what}, it contains NaN or inf")
    return m


def check_intrinsics(value, where: str) -> np.ndarray:
    """A pinhole K: 3x3, finite, fx > 0, fy > 0, last row [0, 0, 1]."""
    k = _matrix(value, where, (3, 3))
    if not np.allclose(k[2], [0.0, 0.0, 1.0], atol=1e-9):
        raise FrameError(where, f"expected a pinhole K with last row [0, 0, 1], got {k[2].tolist()}")
    if k[0, 0] <= 0 or k[1, 1] <= 0 or abs(np.linalg.det(k)) < 1e-9:
        raise FrameError(where, f"expected an invertible K with fx > 0 and fy > 0, got fx={k[0, 0]}, fy={k[1, 1]}")
    return k


def check_rigid(value, where: str) -> np.ndarray:
    """A 4x4 rigid transform: rotation block with R R^T = I and det 1, last row [0, 0, 0, 1]."""
    t = _matrix(value, where, (4, 4))
    if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise FrameError(where, f"expected a rigid 4x4 transform with last row [0, 0, 0, 1], got {t[3].tolist()}")
    r = t[:3, :3]
    if np.abs(r @ r.T - np.eye(3)).max() > RIGID_TOL or abs(np.linalg.det(r) - 1.0) > RIGID_TOL:
        raise FrameError(where, "expected a rigid 4x4 transform: [:3,:3] must be a rotation (R R^T = I, det = 1)")
    return t


def check_points(value, where: str = "points") -> np.ndarray:
    """Lidar points as a C-contiguous float32 N x 5 array of finite numbers."""
    p = np.asarray(value)
    if p.ndim != 2 or p.shape[1] != POINT_DIMS:
        raise FrameError(where, f"expected an N x {POINT_DIMS} array (x, y, z, intensity, time lag), "
                                f"got shape {p.shape}")
    if not np.issubdtype(p.dtype, np.number):
        raise FrameError(where, f"expected numbers, got dtype {p.dtype}")
    p = np.ascontiguousarray(p, dtype=np.float32)
    if not np.isfinite(p).all():
        raise FrameError(where, "contains NaN or inf")
    return p


def check_image(value, where: str) -> np.ndarray:
    img = np.asarray(value)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise FrameError(where, f"expected an H x W x 3 RGB image, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise FrameError(where, f"expected dtype uint8, got {img.dtype}")
    return img


def validate_frame(frame: SensorFrame, required_cameras: Iterable[str] | None = CAMERA_NAMES) -> None:
    """Check every field of ``frame`` (in place: points become float32, matrices float64)."""
    names = set(frame.images)
    if not names:
        raise FrameError("cameras", "a frame needs at least one camera image")
    if required_cameras is not None:
        missing = [n for n in required_cameras if n not in names]
        if missing:
            raise FrameError("cameras", f"missing camera images {missing}; expected {list(required_cameras)}")
    for label, table in (("intrinsics", frame.intrinsics), ("camera2ego", frame.camera2ego)):
        lacking = sorted(names - set(table))
        if lacking:
            raise FrameError("calibration.cameras", f"no {label} for cameras {lacking}")
        extra = sorted(set(table) - names)
        if extra:
            raise FrameError("calibration.cameras", f"{label} for cameras without an image: {extra}")
    for name in frame.images:
        frame.images[name] = check_image(frame.images[name], f"images.{name}")
        frame.intrinsics[name] = check_intrinsics(frame.intrinsics[name], f"cameras.{name}.intrinsics")
        frame.camera2ego[name] = check_rigid(frame.camera2ego[name], f"cameras.{name}.camera2ego")
    frame.lidar2ego = check_rigid(frame.lidar2ego, "lidar2ego")
    frame.points = check_points(frame.points)
    for i, el in enumerate(frame.gt or []):
        el.validate(f"gt.elements[{i}]")


def calibration_to_json(frame: SensorFrame) -> dict:
    return {
        "cameras": {n: {"intrinsics": np.asarray(frame.intrinsics[n], dtype=float).tolist(),
                        "camera2ego": np.asarray(frame.camera2ego[n], dtype=float).tolist()}
                    for n in frame.images},
        "lidar2ego": np.asarray(frame.lidar2ego, dtype=float).tolist(),
    }


def gt_to_json(elements: Sequence[MapElement], frame_id: str = "") -> dict:
    return {"id": frame_id, "elements": [e.to_json() for e in elements]}


def gt_from_json(obj, where: str = "gt") -> list[MapElement]:
    if not isinstance(obj, Mapping) or not isinstance(obj.get("elements"), list):
        raise FrameError(where, 'expected {"elements": [{"class": ..., "points": ...}, ...]}')
    return [MapElement.from_json(e, f"{where}.elements[{i}]") for i, e in enumerate(obj["elements"])]


def encode_image(img: np.ndarray, image_format: str = "jpg", jpeg_quality: int = 95) -> bytes:
    import cv2

    fmt = image_format.lower().lstrip(".")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if fmt in ("jpg", "jpeg") else []
    ok, buf = cv2.imencode("." + fmt, np.ascontiguousarray(img[..., ::-1]), params)
    if not ok:
        raise FrameError("images", f"could not encode an image as {fmt}")
    return buf.tobytes()


def decode_image(data: bytes, where: str) -> np.ndarray:
    """RGB uint8 (H, W, 3) of a JPEG or PNG; :class:`FrameError` for any other format and for a
    corrupt or truncated stream (checked first: the decoders only warn and fill it in grey)."""
    import cv2

    try:
        check_image_stream(data)
    except ImageStreamError as exc:
        raise FrameError(where, f"not a readable JPEG or PNG image ({exc})") from None
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise FrameError(where, "not a readable JPEG or PNG image")
    return np.ascontiguousarray(img[..., ::-1])


def encode_points(points: np.ndarray) -> bytes:
    return np.ascontiguousarray(points, dtype="<f4").tobytes()


def decode_points(data: bytes, where: str = POINTS_FILE) -> np.ndarray:
    row = 4 * POINT_DIMS
    if len(data) % row:
        raise FrameError(where, f"expected raw little-endian float32 N x {POINT_DIMS} ({row} bytes per point), "
                                f"got {len(data)} bytes")
    return np.frombuffer(data, dtype="<f4").reshape(-1, POINT_DIMS).astype(np.float32)


def encode_frame(frame: SensorFrame, image_format: str = "jpg", jpeg_quality: int = 95) -> dict[str, bytes]:
    """The frame as ``{file name: bytes}`` in the directory layout (validates first)."""
    validate_frame(frame, required_cameras=None)
    ext = "." + image_format.lower().lstrip(".")
    if ext not in IMAGE_EXTENSIONS:
        raise FrameError("image_format", f"expected one of {list(IMAGE_EXTENSIONS)}, got {image_format!r}")
    files = {n + ext: encode_image(img, ext, jpeg_quality) for n, img in frame.images.items()}
    files[CALIBRATION_FILE] = json.dumps(calibration_to_json(frame), indent=1).encode()
    files[POINTS_FILE] = encode_points(frame.points)
    if frame.gt is not None:
        files[GT_FILE] = json.dumps(gt_to_json(frame.gt, frame.frame_id)).encode()
    return files


def _load_json(data: bytes, where: str):
    try:
        return json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FrameError(where, f"not valid JSON ({e})") from None


def parse_calibration(obj) -> tuple[dict, dict, np.ndarray]:
    """``calibration.json`` -> (intrinsics by camera, camera2ego by camera, lidar2ego)."""
    if not isinstance(obj, Mapping) or not isinstance(obj.get("cameras"), Mapping) or "lidar2ego" not in obj:
        raise FrameError(CALIBRATION_FILE, 'expected {"cameras": {NAME: {"intrinsics": 3x3, '
                                           '"camera2ego": 4x4}}, "lidar2ego": 4x4}')
    intr, c2e = {}, {}
    for name, cam in obj["cameras"].items():
        if not isinstance(cam, Mapping) or "intrinsics" not in cam or "camera2ego" not in cam:
            raise FrameError(f"cameras.{name}", 'expected {"intrinsics": 3x3, "camera2ego": 4x4}')
        intr[name] = check_intrinsics(cam["intrinsics"], f"cameras.{name}.intrinsics")
        c2e[name] = check_rigid(cam["camera2ego"], f"cameras.{name}.camera2ego")
    return intr, c2e, check_rigid(obj["lidar2ego"], "lidar2ego")


def decode_frame(files: Mapping[str, bytes], required_cameras: Iterable[str] | None = CAMERA_NAMES,
                 default_id: str = "") -> SensorFrame:
    """Build and validate a frame from ``{file name: bytes}`` (directory layout of this module)."""
    for needed in (CALIBRATION_FILE, POINTS_FILE):
        if needed not in files:
            raise FrameError(needed, "file missing")
    intr, c2e, lidar2ego = parse_calibration(_load_json(files[CALIBRATION_FILE], CALIBRATION_FILE))
    images = {}
    for fname, data in files.items():
        stem, ext = Path(fname).stem, Path(fname).suffix.lower()
        if ext in IMAGE_EXTENSIONS:
            if stem in images:
                raise FrameError(f"images.{stem}", "more than one image file for this camera")
            images[stem] = decode_image(data, f"images.{stem}")
    order = [n for n in intr if n in images] + [n for n in images if n not in intr]
    gt, frame_id = None, default_id
    if GT_FILE in files:
        obj = _load_json(files[GT_FILE], GT_FILE)
        gt = gt_from_json(obj)
        frame_id = str(obj.get("id") or default_id)
    frame = SensorFrame(images={n: images[n] for n in order}, intrinsics=intr, camera2ego=c2e,
                        lidar2ego=lidar2ego, points=decode_points(files[POINTS_FILE]), gt=gt,
                        frame_id=frame_id)
    return frame.validate(required_cameras)
