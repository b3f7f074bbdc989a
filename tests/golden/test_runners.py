"""Every golden runner module is loaded; one that cannot be imported is an error, not a skip."""
import pytest

from admap.golden import runners


def test_every_runner_module_is_loaded():
    import sys

    assert all(f"admap.golden.runners_{n}" in sys.modules for n in runners.RUNNER_MODULES)


def test_a_runner_module_that_fails_to_import_fails_loudly():
    with pytest.raises(ModuleNotFoundError, match=r"admap\.golden\.runners_missing"):
        runners.load_runners(("missing",))
