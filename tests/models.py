"""The tiny exported models the suite shares, made once per test run.

Each is exported with seeded random weights into one directory per run, under a file lock, so
that pytest-xdist workers (and the background process below) never export the same model
twice. With workers, the controller starts ``python -m tests.models ROOT`` as the run begins:
it exports the models in the background while the workers run tests that need none, instead
of a worker exporting while the other waits for it.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

MODELS_ENV = "ADMAP_TEST_MODELS_DIR"


def _maptrv2_3d() -> dict:
    """A tiny MapTRv2 with the AV2 3-D head (x, y, z points) and the centerline class."""
    from admap.config.constants import MAP_CLASSES_CENTERLINE
    from admap.config.presets import PRESETS

    return PRESETS["tiny_maptrv2"].replace(name="tiny_maptrv2_3d_centerline", code_size=3,
                                           class_names=MAP_CLASSES_CENTERLINE).to_dict()


# name -> export_model keyword arguments (config: a preset name, or a function giving a config dict)
MODELS = {
    "tiny_fusion": dict(config="tiny_fusion"),
    "tiny_camera": dict(config="tiny_camera"),
    "tiny_admapv2": dict(config="tiny_admapv2", trace_points=9_000, parity_points=(20_000, 31_000)),
    "tiny_maptrv2_3d_centerline": dict(config=_maptrv2_3d),
}


def shared_model(name: str, root: Path) -> Path:
    """``root/name``, exported unless an earlier call (any process) has finished it."""
    from filelock import FileLock

    from admap.deploy.export import export_model

    out = root / name
    done = root / f"{name}.done"
    root.mkdir(parents=True, exist_ok=True)
    with FileLock(str(root / f"{name}.lock")):
        if not done.exists():
            kwargs = dict(MODELS[name])
            if callable(kwargs["config"]):
                kwargs["config"] = kwargs["config"]()
            export_model(init="random", seed=0, out=out, **kwargs)
            done.touch()
    return out


def shared_export(name: str, env_var: str | None = None) -> Path:
    """:func:`shared_model` in this run's directory (``$ADMAP_TEST_MODELS_DIR``, set by
    tests/conftest.py); ``env_var`` may point at an already exported directory instead, to skip
    the export while developing."""
    given = os.environ.get(env_var) if env_var else None
    if given:
        return Path(given)
    return shared_model(name, Path(os.environ[MODELS_ENV]))


def main(argv: list[str]) -> int:
    import torch

    torch.set_num_threads(1)
    root = Path(argv[0])
    for name in argv[1:] or MODELS:
        shared_model(name, root)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
