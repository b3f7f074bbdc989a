"""python -m admap.golden DIR [DIR ...]: check our modules against golden fixtures.

DIR is a fixture directory (holding meta.json) or a folder of fixture directories.
Prints the max abs error per output and exits 1 when a bound is exceeded, 2 when a
fixture names something we cannot build.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from admap.golden import FixtureError, is_module_fixture, run_fixture


def _fixture_dirs(paths: list[str]) -> list[Path]:
    out = []
    for p in map(Path, paths):
        if (p / "meta.json").exists():
            if not is_module_fixture(p):
                raise FixtureError(f"{p}: a data-loading fixture (no official_class), checked by "
                                   "tests/data/test_official_loader_fixture.py, not a module fixture")
            out.append(p)
        elif p.is_dir():
            for d in sorted(d for d in p.iterdir() if (d / "meta.json").exists()):
                if is_module_fixture(d):
                    out.append(d)
                else:
                    print(f"{d.name}: data-loading fixture, checked by the dataset reader tests "
                          "(tests/data/test_official_loader_fixture.py)")
        else:
            raise FixtureError(f"{p}: not a fixture directory")
    return out


def main(argv: list[str] | None = None, prog: str = "python -m admap.golden") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+", help="fixture directory or folder of fixtures")
    args = ap.parse_args(argv)
    status = 0
    try:
        dirs = _fixture_dirs(args.dirs)
    except FixtureError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not dirs:
        print("error: no fixture directory found", file=sys.stderr)
        return 2
    for d in dirs:
        try:
            fixture, results = run_fixture(d)
        except FixtureError as exc:
            print(f"{d.name}: ERROR {exc}")
            status = max(status, 2)
            continue
        cls = fixture.meta["official_class"]
        worst = all(r.ok for r in results)
        print(f"{d.name} ({cls}): {'OK' if worst else 'FAIL'}")
        for r in results:
            bound = "exact" if r.exact else f"tol {r.tolerance:g}" + (
                f", float32 noise bound; fixture tol {fixture.tolerance:g}" if r.noise_bound else "")
            print(f"  {r.name:<32} max_abs_err={r.max_abs_err:.3e}  ({bound})"
                  f"{'' if r.ok else '  <-- exceeds'}")
        if not worst:
            status = max(status, 1)
    return status


if __name__ == "__main__":
    sys.exit(main())
