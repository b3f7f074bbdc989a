"""Model configuration: the presets, the safe reader of official configs, and resolution."""
from admap.config.official import UnsupportedConfigError, config_from_official
from admap.config.presets import PRESETS, ADMapConfig, get_config

__all__ = ["ADMapConfig", "PRESETS", "get_config", "config_from_official", "UnsupportedConfigError"]
