#!/usr/bin/env bash
# Create .venv (Python 3.11) and install admap with every extra at the versions of constraints.txt,
# torch as its CPU build. Idempotent: nothing is installed when what is there already matches.
#   ADMAP_TORCH_INDEX   where the CPU torch wheel comes from (default: PyTorch's CPU index; pip's own
#                       find-links / indexes are searched too; empty: only those)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
TORCH_INDEX=${ADMAP_TORCH_INDEX-https://download.pytorch.org/whl/cpu}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate

# every constraints.txt pin installed at its version (a local label such as +cpu aside), torch a CPU
# build, admap installed from this tree with its console command
installed_ok() {
  python - <<'PY' 2>/dev/null
import importlib.metadata as md, sys
from pathlib import Path
bad = []
for line in Path("constraints.txt").read_text().splitlines():
    line = line.split("#")[0].strip()
    if not line:
        continue
    name, _, want = line.partition("==")
    if name == "spconv":  # the lidar benchmark's optional comparison column, not installed by [all]
        continue
    try:
        have = md.version(name)
    except md.PackageNotFoundError:
        have = None
    if have is None or have.split("+")[0] != want:
        bad.append(f"{name}: {have} (constraints.txt: {want})")
import torch
if torch.version.cuda is not None:
    bad.append(f"torch {torch.__version__} is a CUDA build; admap installs the CPU one")
import admap  # noqa: F401
print("\n".join(bad), file=sys.stderr)
sys.exit(1 if bad else 0)
PY
}

if ! installed_ok || ! command -v admap >/dev/null || ! command -v ruff >/dev/null; then
  python -m pip install -q --upgrade pip
  # an index that cannot be reached (offline, a mirror-only network) would only cost pip's retries
  # for every package: fall back to pip's own sources; the CPU-build check below still holds
  if [ -n "$TORCH_INDEX" ] && ! python -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1], timeout=10)' \
       "$TORCH_INDEX" 2>/dev/null; then
    echo "install.sh: $TORCH_INDEX cannot be reached; torch comes from pip's configured sources" >&2
    TORCH_INDEX=
  fi
  # torch first and alone, the CPU build: nothing after it may pull another build
  python -m pip install -q -c constraints.txt ${TORCH_INDEX:+--extra-index-url "$TORCH_INDEX"} torch
  python -m pip install -q -c constraints.txt -e '.[all]'
  if ! installed_ok; then
    echo "install.sh: the environment does not match constraints.txt:" >&2
    installed_ok || true
    exit 1
  fi
fi
