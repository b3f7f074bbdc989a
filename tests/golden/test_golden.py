"""Every shared golden fixture reproduced by our modules within its tolerance."""
import pytest

from admap.golden import run_fixture

from tests.conftest import GOLDEN

FIXTURES = sorted(p.name for p in GOLDEN.iterdir() if (p / "meta.json").exists()) if GOLDEN.exists() else []


def test_golden_fixtures_present(golden_root):
    assert FIXTURES, f"no golden fixtures (meta.json) under {golden_root}"


@pytest.mark.parametrize("name", FIXTURES)
def test_golden_fixture(name, golden_root):
    fixture, results = run_fixture(golden_root / name)
    for r in results:
        print(f"{name}: {r.name} max_abs_err={r.max_abs_err:.3e} tol={r.tolerance:g}")
    bad = [r for r in results if not r.ok]
    assert not bad, "; ".join(f"{r.name}: {r.max_abs_err:.3e} > {r.tolerance:g}" for r in bad)
