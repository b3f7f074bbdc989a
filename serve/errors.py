"""Client errors as JSON: every 4xx/5xx body is ``{"error": {code, field, message, expected}}``.

``field`` names the multipart part (``CAM_FRONT``, ``calibration``, ``points``), a path inside
one (``calibration.cameras.CAM_FRONT.intrinsics``), a query parameter, or the request itself
(``body``, ``content-type``, ``authorization``).
"""
from __future__ import annotations

from admap.structures.specs import MAX_ABS

CALIBRATION_FORMAT = ('JSON {"cameras": {NAME: {"intrinsics": 3x3 pinhole K (fx, fy > 0, last row [0, 0, 1]), '
                      '"camera2ego": 4x4 rigid transform}}, "lidar2ego": 4x4 rigid transform}, one entry '
                      f'per camera part, finite numbers (translations within +-{MAX_ABS["translation"]:g} m, '
                      f'intrinsics within +-{MAX_ABS["camera_intrinsics"]:g})')
POINTS_FORMAT = ("raw little-endian float32, N x 5 (x, y, z, intensity, time lag; 20 bytes per point), finite, "
                 f"every value within +-{MAX_ABS['points']:g}")
IMAGE_FORMAT = "a JPEG or PNG image (8-bit, any resolution)"


class ApiError(Exception):
    """An error answer: HTTP status, machine-readable code, the offending field, what was expected."""

    def __init__(self, status: int, code: str, field: str, message: str, expected: str | None = None,
                 headers: dict | None = None):
        super().__init__(f"{field}: {message}")
        self.status, self.code, self.field = status, code, field
        self.message, self.expected, self.headers = message, expected, headers or {}

    def body(self) -> dict:
        err = {"code": self.code, "field": self.field, "message": self.message}
        if self.expected:
            err["expected"] = self.expected
        return {"error": err}


def invalid(field: str, message: str, expected: str | None = None, camera_names=()) -> ApiError:
    """422: the request is well-formed but a field's content is not acceptable."""
    return ApiError(422, "invalid_field", field, message,
                    expected if expected is not None else expected_for(field, camera_names))


def expected_for(field: str, camera_names=()) -> str | None:
    """The documented form of a field, from its name."""
    if field.startswith("calibration"):
        return CALIBRATION_FORMAT
    if field.startswith("points"):
        return POINTS_FORMAT
    if field in camera_names:
        return IMAGE_FORMAT
    return None


def frame_field(field: str) -> str:
    """Map an ``admap.data.FrameError`` field to the multipart part (or path) the client sent."""
    if field in ("calibration.json", "calibration.cameras"):
        return "calibration" if field == "calibration.json" else field
    if field.startswith("cameras."):
        return "calibration." + field
    if field == "lidar2ego":
        return "calibration.lidar2ego"
    if field in ("points", "points.bin"):
        return "points"
    if field.startswith("images."):
        return field[len("images."):]
    return field
