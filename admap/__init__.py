"""admap: ADMap / MapTR vectorized HD-map models in plain PyTorch, ready to deploy."""
from admap.config.errors import ConfigError
from admap.config.official import UnsupportedConfigError, config_from_official
from admap.config.presets import PRESETS, ADMapConfig
from admap.config.resolve import resolve_config

__version__ = "0.1.0"

__all__ = [
    "PRESETS",
    "ADMapConfig",
    "ConfigError",
    "UnsupportedConfigError",
    "__version__",
    "build_model",
    "config_from_official",
    "demo_checkpoint",
    "load_checkpoint",
    "load_model",
    "resolve_config",
    "save_checkpoint",
]


def __getattr__(name):
    if name == "build_model":
        from admap.modeling.model import build_model
        return build_model
    if name in ("load_checkpoint", "load_model", "save_checkpoint", "demo_checkpoint"):
        from admap.modeling import checkpoint
        return getattr(checkpoint, name)
    raise AttributeError(f"module 'admap' has no attribute {name!r}")
