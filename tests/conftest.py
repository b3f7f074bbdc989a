import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest_plugins = ["tests.serve.support"]

torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))

from tests import REPO


def _shared_root() -> Path:
    """``$ADMAP_SHARED``, else ``../shared`` beside this checkout, else ``../shared`` beside
    the local repository it was cloned from (a clone made elsewhere, e.g. in a temp dir)."""
    env = os.environ.get("ADMAP_SHARED")
    if env:
        return Path(env)
    here = REPO.parent / "shared"
    if here.exists():
        return here
    try:
        origin = subprocess.run(["git", "-C", str(REPO), "config", "--get", "remote.origin.url"],
                                capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        origin = ""
    if origin and Path(origin).is_dir() and (Path(origin).resolve().parent / "shared").exists():
        return Path(origin).resolve().parent / "shared"
    return here


SHARED = _shared_root()
GOLDEN = SHARED / "golden"


@pytest.fixture(scope="session")
def golden_root() -> Path:
    if not GOLDEN.exists():
        pytest.fail(f"golden fixtures not found at {GOLDEN}; set ADMAP_SHARED")
    return GOLDEN


def _export_tiny(config: str, out: Path, env_var: str) -> Path:
    """Export a tiny preset with seeded random weights once per session.

    ``env_var`` may point at an already exported directory to skip the export while developing.
    """
    given = os.environ.get(env_var)
    if given:
        return Path(given)
    sys.path.insert(0, str(REPO))
    from export.to_onnx import export_model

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
