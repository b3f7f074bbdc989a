"""``python export/to_onnx.py`` / ``admap export``: an ADMap/MapTR checkpoint -> a deployable model
directory (the command line over :mod:`admap.deploy.export`).

    python export/to_onnx.py CKPT [--config NAME|FILE] [--out DIR] [--opset N]
    python export/to_onnx.py --init random --seed 0 --config nuscenes_fusion --out DIR
    python export/to_onnx.py CKPT --precision int8 [--calibration FRAMES_DIR] [--calibration-frames N]

Exits non-zero, with one line on stderr, when the export fails or PyTorch, TorchScript and ONNX
Runtime (and OpenVINO where installed) disagree beyond 1e-4 on ``cls_logits`` / ``pts_norm`` or
on any label. The directory is built beside ``--out`` and replaces it only when every check
passed: a failed or killed export leaves the old model as it was.
``--precision int8`` also writes ``DIR_int8``: the graph statically quantized (QDQ, int8
per-channel weights) on calibration frames, its drift against fp32 in its manifest.
"""
from __future__ import annotations

import argparse
import json
import sys

from admap.config.presets import PRESETS
from admap.deploy.export import PRECISIONS, ExportError, export_model, worst_parity_error


def main(argv: list[str] | None = None, prog: str = "export/to_onnx.py") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", nargs="?", help="official mmdet3d checkpoint or admap checkpoint (.pth)")
    ap.add_argument("--config", help="preset name (" + ", ".join(sorted(PRESETS)) + "), an official config "
                    "file or a JSON config; default: the config embedded in the checkpoint (nuscenes_fusion "
                    "with --init random)")
    ap.add_argument("--out", default="model", help="output model directory (default: ./model)")
    ap.add_argument("--opset", type=int, default=18, help="ONNX opset, >= 18 (default 18)")
    ap.add_argument("--init", choices=["random"], help="no checkpoint: seeded random weights (marked in the manifest)")
    ap.add_argument("--seed", type=int, default=0, help="seed for --init random and the parity frames")
    ap.add_argument("--trace-points", type=int, default=13_000, help="point count of the tracing frame")
    ap.add_argument("--parity-points", type=int, nargs="+", default=[60_000, 0],
                    help="point counts of the parity frames, 0 = the synthetic frame's whole cloud; "
                         "must differ from --trace-points")
    ap.add_argument("--precision", choices=PRECISIONS, default="fp32",
                    help="fp32 (default); int8 also writes OUT_int8, statically quantized (bf16: says why not)")
    ap.add_argument("--calibration", help="int8: a directory of saved frames (python -m admap.data.synthetic "
                    "layout) to calibrate on; default: synthetic frames")
    ap.add_argument("--calibration-frames", type=int, default=8, help="int8: number of calibration frames (default 8)")
    args = ap.parse_args(argv)
    try:
        m = export_model(args.checkpoint, args.config, args.out, args.opset, args.init, args.seed,
                         args.trace_points, tuple(args.parity_points), precision=args.precision,
                         calibration=args.calibration, calibration_frames=args.calibration_frames)
    except ExportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({"out": str(args.out), "model_id": m["model_id"], "params": m["params"],
                      "gflops": m["gflops"], "parity_worst_max_abs_err": worst_parity_error(m),
                      "export": m["export"], **({"variants": m["variants"]} if "variants" in m else {})},
                     indent=1))
    return 0

