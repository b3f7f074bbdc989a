import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import torch

from tests import REPO
from tests.models import MODELS_ENV, shared_export

pytest_plugins = ["tests.serve.support"]
_ROOT = pytest.StashKey[Path]()
_BACKGROUND = pytest.StashKey[subprocess.Popen]()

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


# the longest test files go first, so that pytest-xdist workers start on them (not last)
FIRST = ("tests/training/test_overfit.py", "tests/test_demo.py", "tests/training/test_aux_training.py")


def pytest_configure(config):
    """One directory of shared tiny exports per run (``tests.models``); with xdist workers, a
    background process starts exporting them at once."""
    if hasattr(config, "workerinput") or os.environ.get(MODELS_ENV):
        return
    root = Path(tempfile.mkdtemp(prefix="admap-test-models-"))
    os.environ[MODELS_ENV] = str(root)
    config.stash[_ROOT] = root
    if config.getoption("numprocesses", default=None):
        log = open(root / "background-export.log", "wb")
        config.stash[_BACKGROUND] = subprocess.Popen(
            [sys.executable, "-m", "tests.models", str(root)], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)


def pytest_unconfigure(config):
    proc = config.stash.get(_BACKGROUND, None)
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()
    root = config.stash.get(_ROOT, None)
    if root is not None:
        shutil.rmtree(root, ignore_errors=True)
        os.environ.pop(MODELS_ENV, None)


def pytest_collection_modifyitems(config, items):
    rank = {path: i for i, path in enumerate(FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(FIRST)))


@pytest.fixture(scope="session")
def fusion_model() -> Path:
    return shared_export("tiny_fusion", "ADMAP_TEST_FUSION_DIR")


@pytest.fixture(scope="session")
def camera_model() -> Path:
    return shared_export("tiny_camera", "ADMAP_TEST_CAMERA_DIR")
