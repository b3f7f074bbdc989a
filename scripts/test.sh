#!/usr/bin/env bash
# Install if needed, then run the test suite (what CI runs).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
. .venv/bin/activate
# lint first (pyproject.toml [tool.ruff]); golden fixtures: tests/fixtures/golden, or $ADMAP_SHARED/golden
ruff check .
# the layer order and the torch-free serving path (.importlinter)
lint-imports --no-cache
# two pytest-xdist workers by test file, longest files first (ADMAP_TEST_WORKERS=0: one process); each
# worker runs torch on one thread; the shared tiny exports are made once per run, in the background
# (tests/models.py, tests/conftest.py)
exec python -m pytest -q -n "${ADMAP_TEST_WORKERS:-2}" --dist loadfile --no-loadscope-reorder "$@"
