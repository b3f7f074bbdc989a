"""Peak RSS of one runtime backend in a fresh process: the FPS harness's memory column.

    python -m admap.benchmarks.rss_probe --backend ort|ort-int8|openvino|openvino-int8|ts --model DIR
        --inputs NPZ [--threads T]

The process imports only what that backend needs, as a deployment of it does: the ONNX
Runtime and OpenVINO backends run without torch (so does the service that serves them), the
TorchScript backend loads it. Prints one JSON line ``{"peak_rss_mb": ...}`` after two runs.
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from admap.deploy.memory import peak_rss_mb
from admap.deploy.runtime import ModelDir, OpenVinoBackend, OrtBackend, open_backend

RUNTIME_BACKENDS = ("ort", "ort-int8", "openvino", "openvino-int8", "ts")


def open_runtime(backend: str, model: ModelDir, threads: int | None, geometry_cache: bool = True):
    """The harness's runtime backend ``backend`` over ``model`` (the int8 directory for
    ort-int8); ONNX Runtime without busy-waiting, since the harness times backends interleaved.
    ``geometry_cache``: keep the LSS plan per calibration (off: make it every frame)."""
    if backend in ("ort", "ort-int8"):
        return OrtBackend(model, threads, spin=False, geometry_cache=geometry_cache)
    if backend == "openvino":
        return OpenVinoBackend(model, threads, geometry_cache=geometry_cache)
    return open_backend(model, backend, threads, geometry_cache=geometry_cache)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backend", required=True, choices=RUNTIME_BACKENDS)
    ap.add_argument("--model", required=True, help="model directory (the int8 one for ort-int8 / openvino-int8)")
    ap.add_argument("--inputs", required=True, help=".npz of deploy inputs")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    with np.load(args.inputs) as z:
        inputs = {k: z[k] for k in z.files}
    runner = open_runtime(args.backend, ModelDir.open(args.model), args.threads)
    for _ in range(2):
        runner.run(inputs)
    print(json.dumps({"peak_rss_mb": peak_rss_mb()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
