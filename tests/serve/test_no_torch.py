"""The service on ONNX Runtime never loads torch (about 200 MB of RSS it does not need)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests import REPO
from tests.serve.support import calibration_of, error_of, parts_of, post

IMPORT_AND_PREPARE = """
import sys
import numpy as np
import serve.app, serve.predictor
from admap.config.resolve import resolve_config
from admap.data.synthetic import generate_frame
from admap.deploy.frame_inputs import frame_inputs
from admap.structures.specs import InputError, validate_arrays
for name in ("tiny_fusion", "tiny_camera"):
    fi = frame_inputs(generate_frame(0), resolve_config(name))
    assert fi.arrays["img"].shape[:2] == (1, 6), fi.arrays["img"].shape
arrays = dict(fi.arrays)
arrays["camera2ego"] = arrays["camera2ego"].copy()
arrays["camera2ego"][0, 3, :3, :3] *= 2
try:
    validate_arrays(resolve_config("tiny_camera"), arrays)
    raise SystemExit("a non-rigid camera2ego passed")
except InputError as exc:
    assert exc.field == "camera2ego", exc
print(sorted(m for m in sys.modules if m == "torch" or m.startswith("torch.")))
"""


def test_service_imports_and_frame_inputs_load_no_torch():
    run = subprocess.run([sys.executable, "-c", IMPORT_AND_PREPARE], cwd=REPO, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.strip().splitlines()[-1] == "[]", run.stdout[-2000:]


def _torch_libraries(pid: int) -> list[str]:
    maps = Path(f"/proc/{pid}/maps")
    if not maps.exists():
        pytest.skip("needs /proc/PID/maps")
    return sorted({line.split()[-1] for line in maps.read_text().splitlines()
                   if "libtorch" in line or ("/torch/" in line and line.split()[-1].endswith(".so"))})


def test_ort_server_loads_no_torch(fusion_server, frames):
    """After a served and a rejected frame, no torch library is mapped into the server."""
    assert post(fusion_server.url, parts_of(frames[2])).status_code == 200
    cal = calibration_of(frames[2])
    cal["cameras"]["CAM_FRONT"]["camera2ego"] = [[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]]
    bad = post(fusion_server.url, parts_of(frames[2], replace={
        "calibration": ("calibration.json", json.dumps(cal).encode(), "application/json")}))
    assert bad.status_code == 422
    assert error_of(bad)["field"] == "calibration.cameras.CAM_FRONT.camera2ego"
    assert _torch_libraries(fusion_server.proc.pid) == []
