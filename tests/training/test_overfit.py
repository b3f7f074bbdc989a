"""A tiny fusion model memorises two synthetic frames: chamfer AP at 1.5 m reaches 0.9.

Exercises the whole training path (targets, permutation-aware matching of lines and a
polygon, every loss with VDDL in paper mode, all MPN stacks, AdamW schedule, BN
recalibration, deploy-path decoding, chamfer-AP evaluation). Two cameras (front, back) at a
tenth of the source resolution keep the image branch cheap; one camera would not do: the
DepthNet's camera BatchNorm1d needs more than one camera per batch in training. Passes after
about 300 steps (model seeds 0 and 1); at most 600. Runs single-threaded: two busy cores
make OpenMP barriers stall.
"""
import pytest
import torch

from admap.config.presets import padded_size
from admap.config.resolve import resolve_config
from admap.modeling.model import build_model
from admap.training.evaluation import evaluate_model, summary
from admap.training.loop import TrainConfig, train
from admap.training.samples import load_samples

CFG = resolve_config("tiny_fusion").replace(
    name="overfit", image_scale=0.1, image_size=padded_size((900, 1600), 0.1), num_vec=8, max_num=16,
    num_heads=4, dropout=0.0, num_decoder_layers=1, camera_names=("CAM_FRONT", "CAM_BACK"))
FRAMES = [(8, 11, "straight"), (8, 8, "straight")]
MAX_STEPS = 600
TARGET_AP = 0.9


@pytest.fixture
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_overfit_two_frames(one_thread):
    torch.manual_seed(0)
    samples = [load_samples(CFG, seed, [index], None, layout=layout, progress=False)[0]
               for seed, index, layout in FRAMES]
    classes = {e.cls for s in samples for e in s.gt}
    assert classes == set(CFG.class_names)
    assert any(bool(s.targets.closed.any()) for s in samples)

    tc = TrainConfig(steps=MAX_STEPS, lr=1e-3, warmup=20, seed=0, vddl_mode="paper", eval_every=25,
                     precise_bn=len(samples))
    model = build_model(CFG, seed=0)
    assert summary(evaluate_model(model, samples))["AP_thr"]["1.5"] < 0.2
    history = train(model, samples, tc, samples, progress=False,
                    stop_when=lambda rec: rec["AP_thr"]["1.5"] >= TARGET_AP)
    best = max(history, key=lambda rec: rec["AP_thr"]["1.5"])
    trace = [(rec["step"], round(rec["AP_thr"]["1.5"], 3)) for rec in history]
    assert best["AP_thr"]["1.5"] >= TARGET_AP, f"AP@1.5 by step: {trace}"
    assert best["ACD"] is not None
    assert best["ACD"] < 1.0
