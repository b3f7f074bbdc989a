import os
from pathlib import Path

import pytest
import torch

from tests import REPO

pytest_plugins = ["tests.serve.support"]

torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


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


def _export_tiny(config: str, out: Path, env_var: str) -> Path:
    """Export a tiny preset with seeded random weights once per session.

    ``env_var`` may point at an already exported directory to skip the export while developing.
    """
    given = os.environ.get(env_var)
    if given:
        return Path(given)
    from admap.deploy.export import export_model

    export_model(config=config, init="random", seed=0, out=out)
    return out


@pytest.fixture(scope="session")
def fusion_model(tmp_path_factory) -> Path:
    return _export_tiny("tiny_fusion", tmp_path_factory.mktemp("models") / "tiny_fusion",
                        "ADMAP_TEST_FUSION_DIR")


@pytest.fixture(scope="session")
def camera_model(tmp_path_factory) -> Path:
    return _export_tiny("tiny_camera", tmp_path_factory.mktemp("models") / "tiny_camera",
                        "ADMAP_TEST_CAMERA_DIR")
