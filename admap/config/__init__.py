"""Model configuration: presets, the safe reader of official configs, and the one resolution rule."""
from admap.config.official import UnsupportedConfigError, config_from_official
from admap.config.presets import PRESETS, ADMapConfig, get_config
from admap.config.resolve import ConfigError, resolve_config

__all__ = ["ADMapConfig", "PRESETS", "get_config", "config_from_official", "UnsupportedConfigError",
           "ConfigError", "resolve_config"]
