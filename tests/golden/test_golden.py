"""Every golden fixture (the official code's outputs) reproduced by our modules within its tolerance."""
import pytest

from admap.golden import is_module_fixture, run_fixture
from tests.conftest import GOLDEN

FIXTURES = sorted(p.name for p in GOLDEN.iterdir() if is_module_fixture(p)) if GOLDEN.exists() else []


def test_golden_fixtures_present(golden_root):
    assert FIXTURES, f"no golden fixtures (meta.json) under {golden_root}"


@pytest.mark.parametrize("name", FIXTURES)
def test_golden_fixture(name, golden_root):
    _fixture, results = run_fixture(golden_root / name)
    for r in results:
        print(f"{name}: {r.name} max_abs_err={r.max_abs_err:.3e} tol={r.tolerance:g}")
    bad = [r for r in results if not r.ok]
    assert not bad, "; ".join(f"{r.name}: {r.max_abs_err:.3e} > {r.tolerance:g}" for r in bad)


def test_repository_copy_matches_its_checksums():
    """The in-repository fixtures are complete and unmodified (``SHA256SUMS``)."""
    import hashlib

    from tests import REPO

    root = REPO / "tests" / "fixtures" / "golden"
    listed = {}
    for line in (root / "SHA256SUMS").read_text().splitlines():
        digest, name = line.split(maxsplit=1)
        listed[name.removeprefix("./")] = digest
    present = {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()} - {"SHA256SUMS", "PROVENANCE.md"}
    assert present == set(listed)
    assert len(listed) > 50
    assert any(n.startswith("e2e_fusion_small/") for n in listed)
    for name, digest in listed.items():
        assert hashlib.sha256((root / name).read_bytes()).hexdigest() == digest, name


def test_data_fixture_is_not_taken_for_a_module_fixture(tmp_path):
    """A data-loading fixture (meta.json without official_class, like shared/golden/data_nuscenes)
    is left to the reader tests; a module fixture without it would be malformed."""
    import json

    (tmp_path / "data_x").mkdir()
    (tmp_path / "data_x" / "meta.json").write_text(json.dumps({"fixture": "data_x"}))
    (tmp_path / "mod").mkdir()
    (tmp_path / "mod" / "meta.json").write_text(json.dumps({"official_class": "X"}))
    assert not is_module_fixture(tmp_path / "data_x")
    assert is_module_fixture(tmp_path / "mod")
    assert not is_module_fixture(tmp_path)
