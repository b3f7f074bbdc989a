"""Imports every module that registers golden runners. A runner module that fails to import
fails the golden check with its import error: a fixture never goes unchecked silently."""
from importlib import import_module

RUNNER_MODULES = ("camera", "lidar", "transformer", "model")


def load_runners(names=RUNNER_MODULES) -> None:
    """Import ``admap.golden.runners_<name>`` for every name (each registers its runners)."""
    for name in names:
        import_module(f"admap.golden.runners_{name}")


load_runners()
