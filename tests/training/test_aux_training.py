"""Training with MapTRv2's auxiliary losses on synthetic frames: every auxiliary loss falls.

Each config trains a few dozen seeded steps on 2 synthetic frames (auxiliary GT from
:func:`admap.training.aux_gt.aux_gt`, cached in ``tmp_path``); the mean of the first logged
steps' values is compared with the mean of the last ones for the BEV / PV segmentation
losses, the depth loss and the one-to-many set loss.
"""
import numpy as np
import pytest
import torch

from admap.config.resolve import resolve_config
from admap.modeling.model import build_model
from admap.training.loop import TrainConfig, train
from admap.training.samples import AUX_ARRAYS, load_samples

STEPS = 16
WINDOW = 4
AUX_LOSSES = ("loss_seg", "loss_pv_seg", "loss_depth", "loss_one2many")


def one2many_total(rec):
    return sum(v for k, v in rec.items() if k.startswith("step_loss_") and k.endswith("_one2many"))


@pytest.fixture(scope="module", params=["tiny_admapv2", "tiny_maptrv2"])
def run(request, tmp_path_factory):
    cfg = resolve_config(request.param)
    cache = tmp_path_factory.mktemp("cache")
    samples = load_samples(cfg, 0, range(2), cache_dir=cache, progress=False)
    model = build_model(cfg, seed=0)
    records = []
    threads = torch.get_num_threads()
    try:
        train(model, samples, TrainConfig(steps=STEPS, lr=2e-3, warmup=2, seed=0, log_every=1),
              progress=False, log=records.append)
    finally:
        torch.set_num_threads(threads)
    steps = [r for r in records if "step_loss" in r]
    curves = {k: np.array([r[f"step_{k}"] for r in steps]) for k in AUX_LOSSES if k != "loss_one2many"}
    curves["loss_one2many"] = np.array([one2many_total(r) for r in steps])
    return cfg, samples, cache, curves


def test_samples_carry_the_aux_gt(run):
    cfg, samples, cache, _ = run
    s = samples[0]
    fh, fw = (v // cfg.feat_down_sample for v in cfg.image_size)
    n = len(cfg.camera_names)
    assert s.aux["bev_seg"].shape == (1, cfg.seg_classes, cfg.bev_h, cfg.bev_w)
    assert s.aux["pv_seg"].shape == (1, n, cfg.seg_classes, fh, fw)
    assert s.aux["depth"].shape == (1, n, fh, fw)
    assert s.aux["depth"].dtype == torch.int64
    assert 0 < float(s.aux["bev_seg"].mean()) < 1
    assert float(s.aux["pv_seg"].max()) == 1.0
    assert int((s.aux["depth"] >= 0).sum()) > 0
    # cached frames hold them, and reloading gives the same GT
    files = list(cache.rglob("*.npz"))
    assert len(files) == 2
    with np.load(files[0]) as z:
        assert set(AUX_ARRAYS.values()) <= set(z.files)
    again = load_samples(cfg, 0, range(2), cache_dir=cache, progress=False)
    for k in s.aux:
        assert torch.equal(again[0].aux[k], s.aux[k])


@pytest.mark.parametrize("name", AUX_LOSSES)
def test_aux_loss_falls(run, name):
    cfg, _, _, curves = run
    c = curves[name]
    assert len(c) == STEPS
    assert np.all(np.isfinite(c))
    assert c[0] > 0
    first, last = c[:WINDOW].mean(), c[-WINDOW:].mean()
    assert last < 0.95 * first, f"{cfg.name} {name}: first {c[:WINDOW]} last {c[-WINDOW:]}"


def test_cached_frames_without_aux_gt_are_not_reused(tmp_path):
    plain, aux = resolve_config("tiny_fusion"), resolve_config("tiny_admapv2")
    load_samples(plain, 0, [0], cache_dir=tmp_path, progress=False)
    samples = load_samples(aux, 0, [0], cache_dir=tmp_path, progress=False)
    assert set(samples[0].aux) == {"bev_seg", "pv_seg", "depth"}
    assert len({p.parent for p in tmp_path.rglob("*.npz")}) == 2
    assert load_samples(plain, 0, [0], cache_dir=tmp_path, progress=False)[0].aux == {}
