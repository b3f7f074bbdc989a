"""FastAPI app: ``POST /predict`` a sensor frame, get map vectors; health, readiness, model info.

    uvicorn serve.app:create_app --factory [--host 127.0.0.1 --port 8000]   (settings from ADMAP_*)

The model directory is verified (manifest, sha256 of every file), loaded and warmed once in
:func:`create_app`, before the server accepts a connection; any problem there prints one
line and exits non-zero. A request first uploads its body (under its own deadline,
``ADMAP_BODY_TIMEOUT_S``, holding no inference slot); only a complete and checked frame takes
one of ``ADMAP_MAX_QUEUE`` slots (503 with ``Retry-After`` beyond), is decoded and
preprocessed on a small thread pool and run through the model on one dedicated inference
thread, so the event loop only moves bytes and slow uploads cannot lock good clients out.
"""
from __future__ import annotations

import asyncio
import hmac
import logging
import math
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException as StarletteHTTPException

from admap.deploy.runtime import ModelDirError
from admap.structures.specs import MAX_ABS

from . import __version__
from .admission import RequestLimit
from .errors import CALIBRATION_FORMAT, IMAGE_FORMAT, POINTS_FORMAT, ApiError
from .multipart import drain_unread, read_multipart
from .predictor import CALIBRATION_PART, MAX_CALIBRATION_BYTES, POINTS_PART, Predictor
from .schemas import ErrorResponse, Health, ModelSummary, PredictResponse, Readiness
from .settings import Settings, SettingsError, from_env

log = logging.getLogger("serve")


class StartupError(RuntimeError):
    """The service cannot start: bad settings, or a model directory that fails its checks."""


class ServiceState:
    """Per-app mutable state; touched only from the event loop thread."""

    def __init__(self, settings: Settings, predictor: Predictor):
        self.settings, self.predictor = settings, predictor
        self.in_flight = 0
        self.uploading = 0
        self.open_requests = 0
        self.served = 0
        self.ready = predictor.warm_ms is not None
        self.prep_pool = ThreadPoolExecutor(settings.workers, thread_name_prefix="admap-prep")
        self.infer_pool = ThreadPoolExecutor(1, thread_name_prefix="admap-infer")

    def close(self) -> None:
        self.ready = False
        self.prep_pool.shutdown(wait=True, cancel_futures=True)
        self.infer_pool.shutdown(wait=True, cancel_futures=True)


def load_predictor(settings: Settings) -> Predictor:
    """Verify, load and warm the model; :class:`StartupError` with a one-line reason otherwise."""
    try:
        predictor = Predictor(settings)
    except ModelDirError as exc:
        raise StartupError(str(exc)) from None
    try:
        ms = predictor.warm_up()
    except Exception as exc:  # any failure here means the model cannot serve
        raise StartupError(f"{settings.model_dir}: warm-up inference failed ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    log.info("model %s (%s backend) warmed in %.0f ms", predictor.model_id, settings.backend, ms)
    return predictor


def frame_format_doc(p: Predictor) -> str:
    cams = ", ".join(p.camera_names)
    return (
        "One sensor frame as `multipart/form-data`, each part exactly once:\n\n"
        f"* one image part per camera, named {cams}: {IMAGE_FORMAT}, RGB content as captured "
        "(EXIF orientation is ignored). "
        f"Images of the source size {p.cfg.source_image_size[0]}x{p.cfg.source_image_size[1]} (HxW) are "
        f"resized by {p.cfg.image_scale}; an HxW image of another size by "
        f"`{p.cfg.image_scale} * min({p.cfg.source_image_size[0]}/H, {p.cfg.source_image_size[1]}/W)`, keeping "
        f"the aspect ratio; then zero-padded bottom/right to the network size "
        f"{p.cfg.image_size[0]}x{p.cfg.image_size[1]} and normalised with mean {list(p.cfg.img_mean)}, "
        f"std {list(p.cfg.img_std)}. `img_aug_matrix` is built by the service from the scale.\n"
        f"* `{CALIBRATION_PART}`: {CALIBRATION_FORMAT} (at most {MAX_CALIBRATION_BYTES} bytes). Intrinsics "
        "are those of the image as sent.\n"
        f"* `{POINTS_PART}`: {POINTS_FORMAT}, lidar frame; "
        + ("required. An empty part (0 points) is answered with the lidar branch seeing no points, "
           "and a warning in the response."
           if p.fusion else "optional for this camera-only model: validated, then ignored.")
        + f"\n\nLimits: body {p.settings.max_body_bytes} bytes, {p.settings.max_points} points, "
        f"{p.settings.max_image_pixels} pixels per image."
        + "\n\nElements are polylines in metres in the lidar frame, best score first, those with "
        "`score >= score_threshold`. Errors are JSON `{\"error\": {code, field, message, expected}}`: "
        "400 malformed body, 401 bad token, 408 body too slow, 413 over a limit, 415 wrong content type, "
        "422 a field is invalid, 503 queue or request limit full (with `Retry-After`)."
    )


def _number(**bounds) -> dict:
    return {"type": "number", **bounds}


def _matrix(rows: list, what: str) -> dict:
    """A JSON Schema for a square matrix given row by row (``prefixItems`` per row)."""
    return {"type": "array", "description": what, "minItems": len(rows), "maxItems": len(rows),
            "prefixItems": rows, "items": False}


def _row(*cells) -> dict:
    return {"type": "array", "minItems": len(cells), "maxItems": len(cells), "prefixItems": list(cells),
            "items": False}


def calibration_schema(camera_names) -> dict:
    """The calibration part as JSON Schema: what the service checks that JSON Schema can say
    (shapes, fx, fy > 0, the value bounds of translations and K, the constant last rows, one
    entry per camera part); the rest (finite,
    K invertible, rotation blocks orthonormal) is in the descriptions and answered with 422."""
    t, k = MAX_ABS["translation"], MAX_ABS["camera_intrinsics"]
    rigid = _matrix([_row(_number(), _number(), _number(), _number(minimum=-t, maximum=t)) for _ in range(3)]
                    + [{"const": [0, 0, 0, 1]}], "4x4 rigid transform: [:3,:3] a rotation (R R^T = I, det 1), "
                                                 "last row [0, 0, 0, 1]")
    intrinsics = _matrix([_row(_number(exclusiveMinimum=0, maximum=k), _number(minimum=-k, maximum=k),
                               _number(minimum=-k, maximum=k)),
                          _row(_number(minimum=-k, maximum=k), _number(exclusiveMinimum=0, maximum=k),
                               _number(minimum=-k, maximum=k)), {"const": [0, 0, 1]}],
                         "3x3 pinhole K of the image as sent: fx, fy > 0, invertible, last row [0, 0, 1]")
    camera = {"type": "object", "required": ["intrinsics", "camera2ego"],
              "properties": {"intrinsics": intrinsics, "camera2ego": rigid}}
    return {"type": "object", "description": CALIBRATION_FORMAT, "required": ["cameras", "lidar2ego"],
            "properties": {"cameras": {"type": "object", "required": list(camera_names),
                                       "properties": {c: camera for c in camera_names},
                                       "additionalProperties": False},
                           "lidar2ego": rigid}}


def calibration_example(camera_names, source_hw) -> dict:
    """A valid calibration: a ring of cameras 1.5 m up, pinhole K of a source-size image."""
    h, w = source_hw
    cams = {}
    for i, cam in enumerate(camera_names):
        yaw = 2 * math.pi * i / len(camera_names)
        c, s = round(math.cos(yaw), 6), round(math.sin(yaw), 6)
        cams[cam] = {"intrinsics": [[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1]],
                     "camera2ego": [[s, 0, c, 1.0], [-c, 0, s, 0.0], [0, -1, 0, 1.5], [0, 0, 0, 1]]}
    return {"cameras": cams, "lidar2ego": [[1, 0, 0, 0.94], [0, 1, 0, 0], [0, 0, 1, 1.84], [0, 0, 0, 1]]}


def predict_openapi(p: Predictor) -> dict:
    props = {c: {"type": "string", "format": "binary", "description": f"{IMAGE_FORMAT} from camera {c}"}
             for c in p.camera_names}
    props[CALIBRATION_PART] = {**calibration_schema(p.camera_names),
                               "example": calibration_example(p.camera_names, p.cfg.source_image_size)}
    props[POINTS_PART] = {"type": "string", "format": "binary", "description": POINTS_FORMAT}
    required = list(p.camera_names) + [CALIBRATION_PART] + ([POINTS_PART] if p.fusion else [])
    encoding = {c: {"contentType": "image/jpeg, image/png"} for c in p.camera_names}
    encoding[CALIBRATION_PART] = {"contentType": "application/json"}
    encoding[POINTS_PART] = {"contentType": "application/octet-stream"}
    return {"requestBody": {"required": True, "description": "One sensor frame (see the operation description).",
                            "content": {"multipart/form-data": {
                                "schema": {"type": "object", "required": required, "properties": props,
                                           "additionalProperties": False},
                                "encoding": encoding}}}}


def internal_error(what: str, exc: Exception) -> ApiError:
    """The one 500 a bug costs (logged with its traceback), never the process."""
    log.exception(what)
    return ApiError(500, "internal_error", "server", f"{type(exc).__name__}: {str(exc)[:300]}")


def _error_response(exc: ApiError) -> JSONResponse:
    return JSONResponse(exc.body(), status_code=exc.status, headers=exc.headers)


def build_app(settings: Settings, predictor: Predictor) -> FastAPI:
    """The app around an already loaded and warmed predictor."""
    state = ServiceState(settings, predictor)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        state.close()

    app = FastAPI(
        title="admap map-vector service", version=__version__, lifespan=lifespan,
        description=f"ADMap vectorized HD map from {len(predictor.camera_names)} cameras"
                    + (" + lidar" if predictor.fusion else "") + f". Model `{predictor.model_id}`.\n\n"
                    + frame_format_doc(predictor))
    app.state.serve = state
    app.add_middleware(RequestLimit, counts=state, max_requests=settings.max_requests,
                       retry_after_s=settings.retry_after_s)
    bearer = HTTPBearer(auto_error=False, description="ADMAP_API_TOKEN, enforced on /predict when set")
    error_responses = {code: {"model": ErrorResponse, "description": what} for code, what in (
        (400, "malformed multipart body"), (401, "missing or wrong bearer token"), (408, "body too slow"),
        (413, "body, part, image or point count over a limit"), (415, "not multipart/form-data, or a part of "
         "the wrong Content-Type"), (422, "a part is missing, extra or invalid"),
        (500, "internal error"), (503, "queue or request limit full; retry after Retry-After seconds"))
        if code != 401 or settings.api_token is not None}

    @app.exception_handler(ApiError)
    async def on_api_error(request: Request, exc: ApiError):
        await drain_unread(request, settings.max_body_bytes, min(settings.body_timeout_s, 10.0))
        return _error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def on_validation_error(request: Request, exc: RequestValidationError):
        first = exc.errors()[0] if exc.errors() else {}
        loc = [str(x) for x in first.get("loc", ()) if x not in ("query", "body", "path", "header")]
        fld = ".".join(loc) or "request"
        expected = "a number in [0, 1]" if fld == "score_threshold" else None
        await drain_unread(request, settings.max_body_bytes, min(settings.body_timeout_s, 10.0))
        return _error_response(ApiError(422, "invalid_field", fld, first.get("msg", "invalid value"), expected))

    @app.exception_handler(StarletteHTTPException)
    async def on_http_error(request: Request, exc: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        await drain_unread(request, settings.max_body_bytes, min(settings.body_timeout_s, 10.0))
        return _error_response(ApiError(exc.status_code, code, "path", f"{request.method} {request.url.path}: "
                                        f"{exc.detail}", "GET /healthz, /readyz, /v1/model; POST /predict",
                                        headers=dict(exc.headers or {})))

    @app.exception_handler(Exception)
    async def on_unexpected(request: Request, exc: Exception):
        log.error("unhandled %s on %s %s", type(exc).__name__, request.method, request.url.path)
        return _error_response(ApiError(500, "internal_error", "server", type(exc).__name__))

    # (a Depends default, not Annotated: annotations are strings here and bearer is local)
    async def require_token(creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:  # noqa: B008
        token = settings.api_token
        if token is None:
            return
        given = creds.credentials.encode() if creds is not None else b""
        if not hmac.compare_digest(given, token.encode()):
            raise ApiError(401, "unauthorized", "authorization", "missing or wrong bearer token",
                           "header Authorization: Bearer <ADMAP_API_TOKEN>", headers={"WWW-Authenticate": "Bearer"})

    def prepare(files: dict, dims: dict):
        return predictor.prepare(files, dims)

    @app.get("/healthz", summary="Liveness: the process answers", response_model=Health)
    async def healthz():
        return {"status": "alive"}

    @app.get("/readyz", summary="Readiness: model loaded and warmed, queue not full (uploads do not count)",
             response_model=Readiness, responses={503: {"model": Readiness}})
    async def readyz():
        ok = state.ready and state.in_flight < settings.max_queue
        body = {"ready": ok, "model_id": predictor.model_id, "warmed": state.ready,
                "in_flight": state.in_flight, "max_queue": settings.max_queue, "uploading": state.uploading,
                "open_requests": state.open_requests, "max_requests": settings.max_requests,
                "served": state.served}
        return JSONResponse(body, status_code=200 if ok else 503)

    @app.get("/v1/model", summary="The loaded model: manifest summary, frame format, limits",
             response_model=ModelSummary)
    async def model_info():
        return JSONResponse(predictor.summary())

    @app.post("/predict", summary="Map elements of one sensor frame", response_model=PredictResponse,
              responses=error_responses, openapi_extra=predict_openapi(predictor),
              description=frame_format_doc(predictor),
              # the bearer scheme is in the schema only when a token is enforced
              dependencies=[Depends(require_token)] if settings.api_token is not None else [])
    async def predict(request: Request, score_threshold: float | None = Query(
            None, ge=0.0, le=1.0, allow_inf_nan=False,
            description=f"keep elements with score >= this (default {settings.score_threshold}, "
                        "ADMAP_SCORE_THRESHOLD)")):
        t0 = time.perf_counter()
        deadline = time.monotonic() + settings.body_timeout_s
        if not state.ready:
            raise ApiError(503, "not_ready", "server", "the model is not ready", "retry later",
                           headers={"Retry-After": str(settings.retry_after_s)})
        thr = settings.score_threshold if score_threshold is None else float(score_threshold)
        state.uploading += 1
        try:
            parts = await read_multipart(
                request, max_body=settings.max_body_bytes, deadline=deadline, timeout_s=settings.body_timeout_s,
                max_parts=len(predictor.expected_parts), part_limits=predictor.part_limits(),
                allowed=predictor.expected_parts,
                expected="multipart/form-data with parts " + ", ".join(predictor.expected_parts))
            files, dims = predictor.check_parts(parts)
            del parts
        except ApiError:
            raise
        except Exception as exc:  # a bug must cost one 500, never the process
            raise internal_error("reading the frame failed", exc) from None
        finally:
            state.uploading -= 1
        if state.in_flight >= settings.max_queue:
            raise ApiError(503, "overloaded", "server", f"{state.in_flight} frames in flight, queue is full",
                           f"retry after {settings.retry_after_s} s",
                           headers={"Retry-After": str(settings.retry_after_s)})
        state.in_flight += 1
        try:
            t_recv = time.perf_counter()
            loop = asyncio.get_running_loop()
            prepared = await loop.run_in_executor(state.prep_pool, prepare, files, dims)
            outputs, inference_ms = await loop.run_in_executor(state.infer_pool, predictor.infer, prepared.inputs)
            t_post = time.perf_counter()
            elements = predictor.elements(outputs, thr)
            t_end = time.perf_counter()
        except ApiError:
            raise
        except Exception as exc:
            raise internal_error("predict failed", exc) from None
        finally:
            state.in_flight -= 1
        state.served += 1
        busy = prepared.timing_ms["decode"] + prepared.timing_ms["preprocess"] + inference_ms
        timing = {"receive": round((t_recv - t0) * 1000, 2), **prepared.timing_ms,
                  "queue": round(max(0.0, (t_post - t_recv) * 1000 - busy), 2),
                  "inference": inference_ms, "postprocess": round((t_end - t_post) * 1000, 2),
                  "total": round((t_end - t0) * 1000, 2)}
        return JSONResponse({
            "model_id": predictor.model_id, "score_threshold": thr, "num_elements": len(elements),
            "elements": elements, "coordinate_frame": "lidar", "units": "m",
            "num_points": prepared.num_points, "warnings": prepared.warnings, "timing_ms": timing})

    return app


def create_app(settings: Settings | None = None) -> FastAPI:
    """App factory (``uvicorn serve.app:create_app --factory``): settings from ``ADMAP_*``
    unless given; prints one line and exits 2 when the model cannot be served."""
    _configure_logging(settings.log_level if settings else None)
    try:
        settings = settings or from_env()
        return build_app(settings, load_predictor(settings))
    except (SettingsError, StartupError) as exc:
        print(f"admap serve: error: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


def _configure_logging(level: str | None) -> None:
    import os

    logger = logging.getLogger("serve")
    if not logger.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        logger.addHandler(handler)
        logger.propagate = False
    name = (level or os.environ.get("ADMAP_LOG_LEVEL") or "info").upper()
    logger.setLevel(name if name in logging.getLevelNamesMapping() else "INFO")
