"""Service settings: environment variables (``ADMAP_*``) with command-line overrides.

Every limit that protects the process is here, so a deployment can tune it without code.
"""
from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass

from admap.deploy.runtime import BACKENDS as RUNTIME_BACKENDS

BACKENDS = tuple(RUNTIME_BACKENDS)      # the runtime's backends, one list (ort, ts, openvino, openvino-int8)
LOG_LEVELS = ("critical", "error", "warning", "info", "debug")


class SettingsError(ValueError):
    """A setting has an unusable value; the message names the variable."""


@dataclass(frozen=True)
class Settings:
    """What the service needs to start. Defaults are the documented ones."""

    model_dir: str = ""
    backend: str = "ort"
    host: str = "127.0.0.1"
    port: int = 8000
    threads: int | None = None
    workers: int = 2
    max_queue: int = 8
    retry_after_s: int = 1
    max_body_bytes: int = 64 * 1024 * 1024
    max_points: int = 2_000_000
    max_image_pixels: int = 4096 * 4096
    body_timeout_s: float = 60.0
    header_timeout_s: float = 10.0
    keep_alive_s: float = 5.0
    max_requests: int = 64
    max_connections: int = 512
    score_threshold: float = 0.3
    api_token: str | None = None
    log_level: str = "info"

    def check(self) -> Settings:
        if not self.model_dir:
            raise SettingsError("no model directory: pass --model DIR or set ADMAP_MODEL_DIR")
        if self.backend not in BACKENDS:
            raise SettingsError(f"ADMAP_BACKEND / --backend must be one of {list(BACKENDS)}, got {self.backend!r}")
        if not 0 < self.port < 65536:
            raise SettingsError(f"ADMAP_PORT / --port must be in 1..65535, got {self.port}")
        for name in ("workers", "max_queue", "retry_after_s", "max_body_bytes", "max_points", "max_image_pixels",
                     "max_requests", "max_connections"):
            if getattr(self, name) < 1:
                raise SettingsError(f"{ENV_NAMES[name]} must be >= 1, got {getattr(self, name)}")
        if self.threads is not None and self.threads < 1:
            raise SettingsError(f"ADMAP_THREADS must be >= 1, got {self.threads}")
        for name in ("body_timeout_s", "header_timeout_s", "keep_alive_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise SettingsError(f"{ENV_NAMES[name]} must be > 0, got {value}")
        if self.max_requests < self.max_queue:
            raise SettingsError(f"ADMAP_MAX_REQUESTS ({self.max_requests}) must be >= ADMAP_MAX_QUEUE "
                                f"({self.max_queue}): every queued frame is also an open request")
        if not (math.isfinite(self.score_threshold) and 0.0 <= self.score_threshold <= 1.0):
            raise SettingsError(f"ADMAP_SCORE_THRESHOLD must be in [0, 1], got {self.score_threshold}")
        if self.log_level.lower() not in LOG_LEVELS:
            raise SettingsError(f"ADMAP_LOG_LEVEL / --log-level must be one of {list(LOG_LEVELS)}, "
                                f"got {self.log_level!r}")
        if self.api_token is not None and not self.api_token.strip():
            raise SettingsError("ADMAP_API_TOKEN is set but empty; unset it to disable authentication")
        return self

    def replace(self, **changes) -> Settings:
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})


ENV_NAMES = {
    "model_dir": "ADMAP_MODEL_DIR", "backend": "ADMAP_BACKEND", "host": "ADMAP_HOST", "port": "ADMAP_PORT",
    "threads": "ADMAP_THREADS", "workers": "ADMAP_WORKERS", "max_queue": "ADMAP_MAX_QUEUE",
    "retry_after_s": "ADMAP_RETRY_AFTER_S", "max_body_bytes": "ADMAP_MAX_BODY_BYTES",
    "max_points": "ADMAP_MAX_POINTS", "max_image_pixels": "ADMAP_MAX_IMAGE_PIXELS",
    "body_timeout_s": "ADMAP_BODY_TIMEOUT_S", "header_timeout_s": "ADMAP_HEADER_TIMEOUT_S",
    "keep_alive_s": "ADMAP_KEEP_ALIVE_S", "max_requests": "ADMAP_MAX_REQUESTS",
    "max_connections": "ADMAP_MAX_CONNECTIONS", "score_threshold": "ADMAP_SCORE_THRESHOLD",
    "api_token": "ADMAP_API_TOKEN", "log_level": "ADMAP_LOG_LEVEL",
}


def from_env(env: Mapping[str, str] | None = None, **overrides) -> Settings:
    """Settings from ``env`` (default ``os.environ``), then ``overrides`` that are not None."""
    env = os.environ if env is None else env
    values = {}
    for f in dataclasses.fields(Settings):
        raw = env.get(ENV_NAMES[f.name])
        if raw is None or (raw == "" and f.name != "api_token"):
            continue
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        try:
            if "int" in kind:
                values[f.name] = int(raw)
            elif "float" in kind:
                values[f.name] = float(raw)
            else:
                values[f.name] = raw
        except ValueError:
            raise SettingsError(f"{ENV_NAMES[f.name]}={raw!r} is not a number") from None
    return Settings(**values).replace(**overrides).check()
