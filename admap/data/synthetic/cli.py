"""``python -m admap.data.synthetic`` / ``admap synth``: write synthetic frames and their ground truth.

    python -m admap.data.synthetic --out DIR --seed 0 --count 4 [--layout straight|curved|junction]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from admap.data.synthetic.frames import write_frames
from admap.data.synthetic.scene import LAYOUTS


def main(argv=None, prog: str = "python -m admap.data.synthetic") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, type=Path, help="output directory")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--count", type=int, default=1)
    ap.add_argument("--format", default="jpg", choices=["jpg", "png"], help="camera image format")
    ap.add_argument("--layout", choices=LAYOUTS, help="force one road layout (default: drawn per frame)")
    args = ap.parse_args(argv)
    if args.count < 1:
        ap.error("--count must be at least 1")
    write_frames(args.out, args.seed, args.count, args.format, args.layout, log=lambda m: print(m, file=sys.stderr))
    return 0
