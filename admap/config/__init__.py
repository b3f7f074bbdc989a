"""Model configuration: presets, the safe reader of official configs, and the one resolution rule."""
from admap.config.errors import ConfigError
from admap.config.official import UnsupportedConfigError, config_from_official
from admap.config.presets import PRESETS, ADMapConfig
from admap.config.resolve import resolve_config

__all__ = ["PRESETS", "ADMapConfig", "ConfigError", "UnsupportedConfigError", "config_from_official", "resolve_config"]
