"""The one error type for a config that cannot be resolved or read (shared by every config module)."""


class ConfigError(ValueError):
    """What was given as a config is not a preset, a config dict or a readable config file."""
