"""The shipped demo model (admap/assets/demo_fusion.pth) and the README's demo command.

The checkpoint must be small, load safely and completely, map frames it never saw far
better than its own random initialisation, and drive ``scripts/demo.py`` (export -> serve
-> POST a frame -> picture) end to end.
"""
import importlib.util
import json
import shlex
import subprocess
import sys

import pytest
import torch

from admap import PRESETS
from admap.modeling.checkpoint import DEMO_CHECKPOINT, demo_checkpoint, load_model, read_checkpoint
from admap.modeling.model import build_model
from admap.training import cli as training_cli
from admap.training.evaluation import evaluate_model, summary
from admap.training.samples import load_samples
from tests import REPO

# Unseen frames: training used seed 0 (frames 0-299), its evaluation seed 1000.
HELD_OUT_SEED, HELD_OUT_FRAMES = 3000, range(8)
MIN_MAP = 0.12  # measured 0.176 on these frames (held-out seed 1000: 0.126)


@pytest.fixture(scope="module")
def demo():
    model, report = load_model(demo_checkpoint())
    return model.eval(), report


def test_checkpoint_is_small_and_loads_completely(demo):
    model, report = demo
    assert DEMO_CHECKPOINT.stat().st_size <= 20 * 2**20
    assert model.cfg == PRESETS["demo_fusion"]
    assert report.unused == {}
    assert len(report.loaded) == len(model.state_dict())
    record = read_checkpoint(DEMO_CHECKPOINT)["train"]
    assert record["step"] >= 1000
    assert record["history"]
    assert "mAP" in record["history"][-1]


def test_training_record_names_a_real_command():
    """Both recorded runs name a command that exists and accepts the recorded arguments."""
    record = read_checkpoint(DEMO_CHECKPOINT)["train"]
    for rec in (record, record["init"]["train"]):
        words = shlex.split(rec["command"])
        assert words[:3] == ["python", "-m", "admap.training"], rec["command"]
        assert importlib.util.find_spec("admap.training.__main__") is not None
        args = training_cli.parser().parse_args(words[3:])  # SystemExit on an unknown option
        assert args.steps == rec["steps"]
        assert args.lr == rec["lr"]
        assert args.seed == rec["seed"]


def test_maps_held_out_frames(demo):
    model, _ = demo
    torch.manual_seed(0)
    samples = load_samples(model.cfg, HELD_OUT_SEED, HELD_OUT_FRAMES, cache_dir=None, progress=False)
    trained = summary(evaluate_model(model, samples))
    untrained = summary(evaluate_model(build_model(model.cfg, seed=0).eval(), samples))
    assert trained["mAP"] >= MIN_MAP, trained
    assert trained["mAP"] >= untrained["mAP"] + 0.1, (trained, untrained)
    assert trained["ACD"] is not None
    assert trained["ACD"] < 1.0
    assert untrained["ACD"] is None or trained["ACD"] < untrained["ACD"]


def test_demo_command_end_to_end(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "scripts/demo.py", "--out", str(out)], cwd=REPO,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    response = json.loads((out / "response.json").read_text())
    assert response["elements"]
    assert all(e["score"] >= 0.3 for e in response["elements"])
    assert {e["class"] for e in response["elements"]} <= set(PRESETS["demo_fusion"].class_names)
    assert (out / "demo.png").stat().st_size > 10_000
    assert "map elements from model" in proc.stdout
