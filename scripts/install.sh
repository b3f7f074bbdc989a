#!/usr/bin/env bash
# Create .venv (Python 3.11) and install admap with every extra, pinned. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
if ! python -c "import admap, onnxruntime, fastapi, cv2, shapely, pytest, schemathesis, xdist, pyarrow, openvino" 2>/dev/null \
   || ! command -v ruff >/dev/null \
   || [ "$(python -c 'import torch; print(torch.__version__)' 2>/dev/null)" != "2.13.0+cpu" ]; then
  python -m pip install -q --upgrade pip
  # torch first and alone: the CPU wheel; nothing after it may pull another build
  python -m pip install -q torch==2.13.0
  python -m pip install -q -e '.[all]'
fi
python -c "import torch; assert torch.__version__.startswith('2.13.0'), torch.__version__"
