"""The one rule that turns what a user names as a config into an :class:`ADMapConfig`.

Every consumer (export, training, checkpoint loading, benchmarks, evaluation) resolves
through :func:`resolve_config`, so a name means the same thing everywhere.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from admap.config.errors import ConfigError
from admap.config.official import config_from_official
from admap.config.presets import PRESETS, ADMapConfig

__all__ = ["ConfigError", "resolve_config"]


def resolve_config(spec: Any) -> ADMapConfig:
    """An :class:`ADMapConfig` from ``spec``, which is one of:

    - an ``ADMapConfig`` (returned as is) or a config dict (``ADMapConfig.to_dict()`` form);
    - a preset name (:data:`PRESETS`);
    - a path to a ``.json`` file holding a config dict;
    - a path to an official mmdet3d config (``.py``), or its text; parsed, never executed.
    """
    if isinstance(spec, ADMapConfig):
        return spec
    if isinstance(spec, dict):
        try:
            return ADMapConfig.from_dict(spec)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"config dict: {exc}") from None
    if isinstance(spec, str) and spec in PRESETS:
        return PRESETS[spec]
    if isinstance(spec, str) and "\n" in spec:
        return config_from_official(spec)
    if isinstance(spec, (str, Path)):
        path = Path(spec)
        if path.is_file():
            if path.suffix == ".json":
                try:
                    return resolve_config(json.loads(path.read_text()))
                except json.JSONDecodeError as exc:
                    raise ConfigError(f"{path}: not valid JSON ({exc})") from None
            return config_from_official(path)
        raise ConfigError(f"config {str(spec)!r}: neither a preset ({', '.join(sorted(PRESETS))}) "
                          "nor an existing .py / .json file")
    raise ConfigError(f"config: expected a preset name, a file path, a dict or an ADMapConfig, "
                      f"got {type(spec).__name__}")
