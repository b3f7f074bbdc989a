import os
from pathlib import Path

import pytest
import torch

from tests import REPO

pytest_plugins = ["tests.serve.support"]

# one thread per pytest-xdist worker (the workers share the cores), else up to two
torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else max(1, min(2, os.cpu_count() or 1)))


def _golden_root() -> Path:
    """``$ADMAP_SHARED/golden`` when that is set, else the copy in this repository
    (``tests/fixtures/golden``, see its PROVENANCE.md)."""
    env = os.environ.get("ADMAP_SHARED")
    return Path(env) / "golden" if env else REPO / "tests" / "fixtures" / "golden"


GOLDEN = _golden_root()


@pytest.fixture(scope="session")
def golden_root() -> Path:
    if not GOLDEN.exists():
        pytest.fail(f"golden fixtures not found at {GOLDEN} (ADMAP_SHARED={os.environ.get('ADMAP_SHARED')!r})")
    return GOLDEN


def _export_tiny(config: str, tmp_path_factory, env_var: str) -> Path:
    """Export a tiny preset with seeded random weights once per test run.

    Under pytest-xdist the workers share one export (the first one makes it under a file
    lock, the others wait for it). ``env_var`` may point at an already exported directory to
    skip the export while developing.
    """
    given = os.environ.get(env_var)
    if given:
        return Path(given)
    from filelock import FileLock

    from admap.deploy.export import export_model

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent
    out = root / "models" / config
    done = out.with_name(config + ".done")
    out.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(out) + ".lock"):
        if not done.exists():
            export_model(config=config, init="random", seed=0, out=out)
            done.touch()
    return out


@pytest.fixture(scope="session")
def fusion_model(tmp_path_factory) -> Path:
    return _export_tiny("tiny_fusion", tmp_path_factory, "ADMAP_TEST_FUSION_DIR")


@pytest.fixture(scope="session")
def camera_model(tmp_path_factory) -> Path:
    return _export_tiny("tiny_camera", tmp_path_factory, "ADMAP_TEST_CAMERA_DIR")
