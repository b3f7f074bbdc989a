"""Response shapes, for the OpenAPI schema and the docs (the app writes the JSON itself)."""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class Element(BaseModel):
    model_config = ConfigDict(populate_by_name=True)

    class_: str = Field(alias="class", description="class name, e.g. divider, ped_crossing, boundary")
    label: int = Field(description="class index into the model's class_names")
    score: float = Field(description="sigmoid score in [0, 1]")
    points: list[list[float]] = Field(description="polyline [[x, y], ...] in metres, lidar frame (x right, "
                                                  "y forward), num_pts points; [[x, y, z], ...] for 3-D models")


class Timing(BaseModel):
    receive: float = Field(description="reading and splitting the multipart body, ms")
    decode: float = Field(description="image decoding, calibration and point checks, ms")
    preprocess: float = Field(description="resize, normalise, pad, matrices, input validation, ms")
    queue: float = Field(description="waiting for a worker or the inference thread, ms")
    inference: float = Field(description="the model (backend run), ms")
    postprocess: float = Field(description="threshold, sort, JSON elements, ms")
    total: float = Field(description="request handler wall time, ms")


class PredictResponse(BaseModel):
    model_id: str
    score_threshold: float
    num_elements: int
    elements: list[Element] = Field(description="best score first")
    coordinate_frame: str = Field("lidar")
    units: str = Field("m")
    num_points: int | None = Field(None, description="lidar points received (fusion models)")
    warnings: list[str] = Field(default_factory=list)
    timing_ms: Timing


class ErrorDetail(BaseModel):
    code: str = Field(description="machine-readable reason, e.g. invalid_field, body_too_large")
    field: str = Field(description="the part (CAM_FRONT, calibration, points), a path inside one "
                                   "(calibration.cameras.CAM_FRONT.intrinsics), a query parameter or "
                                   "body / content-type / authorization / server")
    message: str
    expected: str | None = Field(None, description="what the field should be")


class ErrorResponse(BaseModel):
    error: ErrorDetail


class Health(BaseModel):
    status: Literal["alive"] = Field(description="always \"alive\": the process answers")


class Readiness(BaseModel):
    ready: bool
    model_id: str
    warmed: bool
    in_flight: int = Field(description="complete frames admitted now (queued or running)")
    max_queue: int
    uploading: int = Field(description="requests still receiving their body (hold no queue slot)")
    open_requests: int = Field(description="open requests other than /healthz and /readyz")
    max_requests: int
    served: int = Field(description="frames answered with 200 since start")


class ModelSummary(BaseModel):
    model_config = ConfigDict(extra="allow")

    model_id: str
    config_name: str
    modality: str
    backend: str
    class_names: list[str]
    camera_names: list[str]
    inputs: list[dict[str, Any]]
    outputs: list[dict[str, Any]]
    request: dict[str, Any]
