#!/usr/bin/env bash
# Install if needed, then run the test suite (what CI runs).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
. .venv/bin/activate
# lint first (pyproject.toml [tool.ruff]); golden fixtures: tests/fixtures/golden, or $ADMAP_SHARED/golden
ruff check .
exec python -m pytest -q "$@"
