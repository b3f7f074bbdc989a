"""Turn an ADMap/MapTR checkpoint into a deployable model directory: the command line of
:mod:`admap.deploy.export_cli` (also ``admap export``).

    python export/to_onnx.py CKPT [--config NAME|FILE] [--out DIR] [--opset N]
    python export/to_onnx.py --init random --seed 0 --config nuscenes_fusion --out DIR
"""
import sys

from admap.deploy.export_cli import main

if __name__ == "__main__":
    sys.exit(main())
