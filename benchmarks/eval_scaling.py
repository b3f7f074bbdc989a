"""Dataset evaluation over Ray workers against one process (frames/s, phase times and memory
per worker); the harness is ``admap.benchmarks.eval_scaling``, this script only lends it the
writer of the tiny official-layout nuScenes set (``--tiny N``) kept with the tests.

    python benchmarks/eval_scaling.py --model DIR (--tiny N | --nuscenes ROOT --info INFO.pkl --gt ANNS.json)
        [--threads 1] [--repeat 3] [--configs single,ray1,ray2] [--json OUT]
"""
import sys
from pathlib import Path

from admap.benchmarks.eval_scaling import main


def write_tiny(root: Path, count: int):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.data.tiny_datasets import synthetic_frames, write_nuscenes

    tiny = write_nuscenes(root, list(synthetic_frames(1000, count)))
    return tiny.info, tiny.gt


raise SystemExit(main(write_tiny=write_tiny))
