"""The model behind the service: checks a posted frame, turns it into deploy inputs, runs the
backend and turns its outputs into map elements.

Decoding is ``admap.data.decode_frame``, frame -> inputs ``admap.deploy.frame_inputs`` (with
the image size rule), outputs -> elements ``admap.deploy.elements``; this module only adds
what an HTTP upload needs on top: which parts must be there, header checks before decoding,
limits and the field names the client recognises.
"""
from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from admap.config.constants import deploy_input_names
from admap.config.presets import ADMapConfig
from admap.data import FrameError, SensorFrame, decode_frame, encode_frame
from admap.deploy.elements import element_json, elements_for
from admap.deploy.frame_inputs import frame_inputs
from admap.deploy.runtime import ModelDir, ModelDirError, open_backend
from admap.structures.specs import InputError

from .errors import IMAGE_FORMAT, POINTS_FORMAT, ApiError, frame_field, invalid
from .images import ImageHeaderError, sniff_image
from .multipart import Part
from .settings import Settings

POINT_BYTES = 20
CALIBRATION_PART = "calibration"
POINTS_PART = "points"
MAX_CALIBRATION_BYTES = 1 << 20
IMAGE_TYPES = {"image/jpeg", "image/jpg", "image/pjpeg", "image/png", "application/octet-stream"}
CALIBRATION_TYPES = {"application/json", "text/json", "text/plain", "application/octet-stream"}
POINTS_TYPES = {"application/octet-stream", "binary/octet-stream"}


def _ms(seconds: float) -> float:
    return round(seconds * 1000.0, 2)


@dataclass
class Prepared:
    """Deploy inputs of one frame plus what the answer should say about it."""

    inputs: dict
    timing_ms: dict
    warnings: list = field(default_factory=list)
    num_points: int | None = None


class Predictor:
    """One verified, loaded model directory. Thread-safe for concurrent ``prepare`` calls;
    ``infer`` is meant to be called from one thread at a time (the app does so)."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.model_dir = ModelDir.open(settings.model_dir)
        m = self.manifest = self.model_dir.manifest
        where = f"{self.model_dir.path}/manifest.json"
        try:
            self.cfg = ADMapConfig.from_dict(m["config"])
        except (TypeError, ValueError, KeyError) as exc:
            raise ModelDirError(f"{where}: config is not usable ({exc})") from None
        self.camera_names = tuple(m["camera_names"])
        self.class_names = tuple(m["class_names"])
        if self.camera_names != tuple(self.cfg.camera_names) or self.class_names != tuple(self.cfg.class_names):
            raise ModelDirError(f"{where}: camera_names / class_names disagree with the config")
        wanted = list(deploy_input_names(self.cfg.fusion))
        if sorted(self.model_dir.input_names) != sorted(wanted):
            raise ModelDirError(f"{where}: inputs {self.model_dir.input_names} are not the deploy inputs {wanted}")
        if not {"scores", "labels", "pts"} <= set(self.model_dir.output_names):
            raise ModelDirError(f"{where}: outputs {self.model_dir.output_names} lack scores / labels / pts")
        self.precision = str(m.get("precision", "fp32"))
        if settings.backend == "ts" and "torchscript" not in m:
            raise ModelDirError(f"{where}: no TorchScript file listed"
                                + (f" (a {self.precision} directory holds only its ONNX graph)"
                                   if self.precision != "fp32" else "") + "; use --backend ort")
        self.model_id = str(m.get("model_id") or f"admap_{self.cfg.name}")
        self.fusion = self.cfg.fusion
        self.expected_parts = (*self.camera_names, CALIBRATION_PART, POINTS_PART)
        self.backend_name = settings.backend
        try:
            import onnxruntime

            onnxruntime.set_default_logger_severity(3)
            self.backend = open_backend(self.model_dir, settings.backend, settings.threads)
        except Exception as exc:  # whatever the loader raises becomes one line
            key = "torchscript" if settings.backend == "ts" else "onnx"
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModelDirError(f"{self.model_dir.path}: cannot load {m.get(key, {}).get('file')} with "
                                f"backend {settings.backend!r} ({type(exc).__name__}: {first[:300]})") from None
        # the ONNX graph's inputs: the sensors, then the LSS cell plan its backend makes per
        # calibration (model.ts takes the sensors alone)
        planned = getattr(self.backend, "geometry", None) is not None
        graph = self.model_dir.graph_input_names if planned else wanted
        if sorted(self.backend.input_names) != sorted(graph):
            raise ModelDirError(f"{self.model_dir.path}: the {settings.backend} graph takes "
                                f"{self.backend.input_names}, the manifest says {graph}")
        self.warm_ms: float | None = None

    # ------------------------------------------------------------------ request side

    def part_limits(self) -> dict[str, tuple[int, str]]:
        """Per-part byte caps for the multipart reader."""
        return {CALIBRATION_PART: (MAX_CALIBRATION_BYTES, f"calibration JSON of at most {MAX_CALIBRATION_BYTES} bytes"),
                POINTS_PART: (self.settings.max_points * POINT_BYTES,
                              f"at most {self.settings.max_points} points (ADMAP_MAX_POINTS), "
                              f"{POINT_BYTES} bytes each")}

    def check_parts(self, parts: Mapping[str, Part]) -> tuple[dict[str, bytes], dict[str, tuple[int, int]]]:
        """Which parts, their declared types and image headers; returns the frame files for
        ``decode_frame`` and each image's (H, W) from its header. Cheap: nothing is decoded."""
        s = self.settings
        unknown = [n for n in parts if n not in self.expected_parts]
        if unknown:
            raise invalid(unknown[0], f"unexpected part {unknown[0]!r}",
                          f"parts {list(self.camera_names)} (images), {CALIBRATION_PART!r} (JSON)"
                          + (f" and {POINTS_PART!r} (binary)" if self.fusion else f", optionally {POINTS_PART!r}"))
        files: dict[str, bytes] = {}
        dims: dict[str, tuple[int, int]] = {}
        for cam in self.camera_names:
            part = parts.get(cam)
            if part is None:
                raise invalid(cam, f"camera image part {cam!r} is missing "
                                   f"(this model needs {len(self.camera_names)}: {', '.join(self.camera_names)})",
                              camera_names=self.camera_names)
            if part.content_type is not None and part.content_type not in IMAGE_TYPES:
                raise ApiError(415, "unsupported_media_type", cam,
                               f"part {cam!r} has Content-Type {part.content_type!r}", "image/jpeg or image/png")
            try:
                fmt, h, w = sniff_image(part.data)
            except ImageHeaderError as exc:
                raise ApiError(422, "undecodable_image", cam, f"not a readable JPEG or PNG image: {exc}",
                               IMAGE_FORMAT) from None
            if h * w > s.max_image_pixels:
                raise ApiError(413, "image_too_large", cam, f"image is {w}x{h} = {h * w} pixels",
                               f"at most {s.max_image_pixels} pixels (ADMAP_MAX_IMAGE_PIXELS)")
            files[f"{cam}.{'png' if fmt == 'png' else 'jpg'}"] = bytes(part.data)
            dims[cam] = (h, w)
        cal = parts.get(CALIBRATION_PART)
        if cal is None:
            raise invalid(CALIBRATION_PART, "calibration part is missing")
        if cal.content_type is not None and cal.content_type not in CALIBRATION_TYPES:
            raise ApiError(415, "unsupported_media_type", CALIBRATION_PART,
                           f"part 'calibration' has Content-Type {cal.content_type!r}", "application/json")
        files["calibration.json"] = bytes(cal.data)
        pts = parts.get(POINTS_PART)
        if pts is None:
            if self.fusion:
                raise invalid(POINTS_PART, "points part is missing (this is a camera + lidar model)")
            files["points.bin"] = b""
        else:
            if pts.content_type is not None and pts.content_type not in POINTS_TYPES:
                raise ApiError(415, "unsupported_media_type", POINTS_PART,
                               f"part 'points' has Content-Type {pts.content_type!r}", "application/octet-stream")
            if len(pts.data) // POINT_BYTES > s.max_points:
                raise ApiError(413, "too_many_points", POINTS_PART,
                               f"{len(pts.data) // POINT_BYTES} points",
                               f"at most {s.max_points} points (ADMAP_MAX_POINTS)")
            files["points.bin"] = bytes(pts.data)
        return files, dims

    def prepare(self, files: Mapping[str, bytes], dims: Mapping[str, tuple[int, int]] | None = None) -> Prepared:
        """Decode and validate the frame, then build the deploy inputs (runs in a worker thread)."""
        t0 = time.perf_counter()
        try:
            json.loads(files["calibration.json"])
        except (RecursionError, ValueError) as exc:
            raise invalid("calibration", f"not valid JSON ({type(exc).__name__}: {str(exc)[:200]})") from None
        try:
            frame = decode_frame(files, required_cameras=self.camera_names)
        except FrameError as exc:
            fld = frame_field(exc.field)
            raise invalid(fld, str(exc).split(": ", 1)[-1], camera_names=self.camera_names) from None
        for cam, hw in (dims or {}).items():
            if frame.images[cam].shape[:2] != hw:
                raise invalid(cam, f"decodes to {frame.images[cam].shape[1]}x{frame.images[cam].shape[0]} but its "
                                   f"header says {hw[1]}x{hw[0]} (EXIF rotation?)", camera_names=self.camera_names)
        t1 = time.perf_counter()
        prepared = self.frame_inputs(frame)
        prepared.timing_ms.update(decode=_ms(t1 - t0), preprocess=_ms(time.perf_counter() - t1))
        return prepared

    def frame_inputs(self, frame: SensorFrame) -> Prepared:
        """Deploy inputs of a decoded frame (``admap.deploy.frame_inputs``), with its errors
        named by the parts and fields the client sent."""
        try:
            fi = frame_inputs(frame, self.cfg)
        except FrameError as exc:
            fld = frame_field(exc.field)
            raise invalid(fld, str(exc).split(": ", 1)[-1], camera_names=self.camera_names) from None
        except InputError as exc:
            fld = {"camera2ego": "calibration.cameras", "camera_intrinsics": "calibration.cameras",
                   "lidar2ego": "calibration.lidar2ego", "points": "points"}.get(exc.field)
            if fld is None:
                raise RuntimeError(f"preprocessing produced an invalid input: {exc}") from None
            raise invalid(fld, str(exc)) from None
        return Prepared(fi.arrays, {}, fi.warnings, fi.num_points)

    # ------------------------------------------------------------------ model side

    def infer(self, inputs: dict) -> tuple[dict, float]:
        t = time.perf_counter()
        out = self.backend.run(inputs)
        return out, _ms(time.perf_counter() - t)

    def elements(self, outputs: Mapping[str, np.ndarray], score_threshold: float) -> list[dict]:
        """Elements with score >= threshold, best first, as answered (``admap.deploy.elements``);
        raises ``OutputError`` on outputs that are not what the manifest promises."""
        return [element_json(e, self.class_names) for e in elements_for(self.cfg, outputs, score_threshold)]

    def warm_up(self) -> float:
        """One full pass (encode -> decode -> preprocess -> model -> elements) on a synthetic
        frame built from the manifest; raises if anything in it fails. Returns ms. TorchScript
        gets a second model call: its profiling executor optimises the graph on that one."""
        t = time.perf_counter()
        files = encode_frame(self.warmup_frame())
        prepared = self.prepare(files)
        for _ in range(2 if self.backend_name == "ts" else 1):
            outputs, _ = self.infer(prepared.inputs)
        self.elements(outputs, 0.0)
        self.warm_ms = _ms(time.perf_counter() - t)
        return self.warm_ms

    def warmup_frame(self) -> SensorFrame:
        h, w = self.cfg.source_image_size
        rng = np.random.default_rng(0)
        images, intr, c2e = {}, {}, {}
        for i, cam in enumerate(self.camera_names):
            yaw = 2 * math.pi * i / len(self.camera_names)
            c, s = math.cos(yaw), math.sin(yaw)
            t = np.eye(4)
            t[:3, :3] = np.array([[s, 0, c], [-c, 0, s], [0, -1, 0]])
            t[:3, 3] = (1.0, 0.0, 1.5)
            images[cam] = rng.integers(60, 200, size=(h, w, 3), dtype=np.uint8)
            intr[cam] = np.array([[w * 0.8, 0, w / 2], [0, w * 0.8, h / 2], [0, 0, 1.0]])
            c2e[cam] = t
        lo, hi = np.asarray(self.cfg.lidar_range[:3]), np.asarray(self.cfg.lidar_range[3:])
        pts = np.zeros((20_000, 5), dtype=np.float32)
        pts[:, :3] = rng.uniform(lo, hi, size=(20_000, 3))
        pts[:, 3] = rng.uniform(0, 50, 20_000)
        return SensorFrame(images=images, intrinsics=intr, camera2ego=c2e, lidar2ego=np.eye(4), points=pts)

    # ------------------------------------------------------------------ description

    def summary(self) -> dict:
        """What /v1/model returns: the manifest without hashes and export internals."""
        m, cfg, s = self.manifest, self.cfg, self.settings
        return {
            "model_id": self.model_id, "config_name": m.get("config_name", cfg.name), "modality": cfg.modality,
            "backend": self.backend_name, "precision": self.precision, "class_names": list(self.class_names),
            "camera_names": list(self.camera_names), "inputs": m["inputs"], "outputs": m["outputs"],
            "preprocessing": m.get("preprocessing"),
            "image_size_rule": "source-size images are resized by image_scale; an H x W image by "
                               "image_scale * min(H0/H, W0/W), padded bottom/right to the network size",
            "source_image_size_hw": list(cfg.source_image_size), "image_scale": cfg.image_scale,
            "network_image_size_hw": list(cfg.image_size),
            "map_range": m.get("map_range"), "point_cloud_range": m.get("point_cloud_range"),
            "weights": m.get("weights"), "versions": m.get("versions"), "warm_up_ms": self.warm_ms,
            **({"quantization": {k: m["quantization"].get(k) for k in ("format", "calibration", "nodes_per_stage")},
                "drift_vs_fp32": m.get("parity", {}).get("frames")} if "quantization" in m else {}),
            "request": {
                "parts": {**{c: IMAGE_FORMAT for c in self.camera_names},
                          CALIBRATION_PART: "JSON, see calibration format",
                          POINTS_PART: (POINTS_FORMAT if self.fusion else "optional; validated and ignored "
                                        "(camera-only model)")},
                "required_parts": list(self.camera_names) + [CALIBRATION_PART] + ([POINTS_PART] if self.fusion else []),
                "default_score_threshold": s.score_threshold,
                "limits": {"max_body_bytes": s.max_body_bytes, "max_points": s.max_points,
                           "max_image_pixels": s.max_image_pixels, "max_calibration_bytes": MAX_CALIBRATION_BYTES,
                           "max_queue": s.max_queue},
                "auth": "bearer" if s.api_token else "none",
            },
        }
