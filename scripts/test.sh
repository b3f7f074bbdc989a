#!/usr/bin/env bash
# Install if needed, then run the test suite (what CI runs).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
. .venv/bin/activate
# golden fixtures: $ADMAP_SHARED, else ../shared (see tests/conftest.py)
exec python -m pytest -q "$@"
