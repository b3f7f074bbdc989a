"""Training plumbing: schedule, optimiser groups, exact point reduction, a real step, the CLI."""
import itertools
import json
import math

import numpy as np
import pytest
import torch

from admap.config.presets import padded_size
from admap.config.resolve import resolve_config
from admap.data import MapElement
from admap.modeling.checkpoint import load_model
from admap.modeling.lidar.voxelize import hard_voxelize
from admap.modeling.model import build_model
from admap.training.cli import main
from admap.training.evaluation import predict_elements
from admap.training.loop import TrainConfig, lr_factor, param_groups, train
from admap.training.samples import augment_inputs, load_samples, voxel_kept_points


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


SMALL = resolve_config("tiny_fusion").replace(
    name="test_small", image_scale=0.1, image_size=padded_size((900, 1600), 0.1), num_vec=12, max_num=20,
    num_heads=4, num_decoder_layers=1, dropout=0.0)


def test_lr_schedule():
    total, warm = 1000, 100
    assert lr_factor(0, total, warm) == pytest.approx(1 / 3)
    assert lr_factor(50, total, warm) == pytest.approx((1 - 0.5 * (2 / 3)) * lr_factor(50, total, 0), rel=1e-9)
    assert lr_factor(100, total, warm) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.1)) * (1 - 1e-3) + 1e-3)
    assert lr_factor(total, total, warm) == pytest.approx(1e-3)
    values = [lr_factor(s, total, warm) for s in range(warm, total + 1)]
    assert all(a >= b for a, b in itertools.pairwise(values))
    assert TrainConfig(steps=300).warmup_steps() == 30
    assert TrainConfig(steps=100000).warmup_steps() == 500


def test_backbone_group_gets_a_tenth():
    model = build_model("tiny_camera", seed=0)
    groups = param_groups(model, 6e-4)
    sizes = sorted((g["lr"], sum(p.numel() for p in g["params"])) for g in groups)
    backbone = sum(p.numel() for n, p in model.named_parameters() if n.startswith("img_backbone."))
    assert [lr for lr, _ in sizes] == pytest.approx([6e-5, 6e-4])
    assert sizes[0][1] == backbone
    assert sum(n for _, n in sizes) == sum(p.numel() for p in model.parameters() if p.requires_grad)


def test_voxel_reduction_is_exact():
    g = np.random.default_rng(0)
    pts = np.concatenate([g.uniform([-16, -31, -6, 0, 0], [16, 31, 4, 80, 0.5], (30000, 5)),
                          g.uniform([-1, -1, -2, 0, 0], [1, 1, -1.5, 9, 0.5], (5000, 5))]).astype(np.float32)
    cfg = SMALL.replace(max_voxels=(900, 1200))
    kept = voxel_kept_points(pts, cfg)
    assert len(kept) < len(pts)
    for cap in cfg.max_voxels:
        a = hard_voxelize(torch.from_numpy(pts), cfg.lidar_voxel_size, cfg.lidar_range, cfg.max_points_per_voxel, cap)
        b = hard_voxelize(torch.from_numpy(kept), cfg.lidar_voxel_size, cfg.lidar_range, cfg.max_points_per_voxel, cap)
        for x, y in zip(a, b):
            assert torch.equal(x, y)


def test_augmentation_keeps_geometry():
    inputs = {"img": torch.zeros((1, 6, 3, 8, 8)), "points": torch.ones((1000, 5)), "lidar2ego": torch.eye(4)[None]}
    out = augment_inputs(inputs, torch.Generator().manual_seed(0))
    assert out["lidar2ego"] is inputs["lidar2ego"]
    assert 800 < len(out["points"]) < 1000
    assert torch.equal(out["points"][:, :3], torch.ones((len(out["points"]), 3)))
    assert not torch.equal(out["img"], inputs["img"])


@pytest.fixture(scope="module")
def frame_sample(tmp_path_factory):
    return load_samples(SMALL, 3, [0], tmp_path_factory.mktemp("cache"), progress=False)


def test_cached_sample_round_trip(frame_sample, tmp_path):
    s = frame_sample[0]
    assert s.targets.num_gt == len(s.gt) > 0
    assert s.inputs["img"].shape == (1, 6, 3, *SMALL.image_size)
    again = load_samples(SMALL, 3, [0], tmp_path, progress=False)[0]
    fresh = load_samples(SMALL, 3, [0], None, progress=False)[0]
    for k in s.inputs:
        assert torch.equal(again.inputs[k], fresh.inputs[k])
    assert torch.equal(again.targets.perms, fresh.targets.perms)


def test_training_steps_lower_the_loss_and_save(frame_sample, tmp_path):
    from admap.training.losses import MapCriterion

    model = build_model(SMALL, seed=0)
    crit = MapCriterion.from_config(SMALL)
    s = frame_sample[0]

    def loss():
        model.eval()
        with torch.no_grad():
            return float(crit(model.forward_full(**s.inputs), [s.targets])["loss"])

    before = loss()
    out = tmp_path / "ckpt.pth"
    hist = train(model, frame_sample, TrainConfig(steps=12, lr=1e-3, warmup=2), frame_sample, out=out,
                 progress=False)
    assert loss() < before
    assert hist[-1]["step"] == 12
    assert "mAP" in hist[-1]
    loaded, _ = load_model(out)
    assert loaded.cfg == SMALL
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)
    elements = predict_elements(loaded, s.inputs)
    assert len(elements) == SMALL.max_num
    assert all(isinstance(e, MapElement) for e in elements)


def test_cli_trains_and_evaluates(tmp_path, capsys):
    cfg_path = tmp_path / "small.json"
    cfg_path.write_text(json.dumps(SMALL.to_dict()))
    out = tmp_path / "cli.pth"
    rc = main(["--config", str(cfg_path), "--steps", "2", "--out", str(out), "--train-frames", "1",
               "--eval-frames", "1", "--data-seed", "3", "--eval-seed", "3", "--cache-dir", str(tmp_path / "c"),
               "--vddl-mode", "official", "--no-progress", "--log", str(tmp_path / "log.jsonl")])
    assert rc == 0
    assert out.exists()
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["step"] == 2
    ckpt = torch.load(out, weights_only=True)
    assert ckpt["train"]["vddl_mode"] == "official"
    assert ckpt["train"]["step"] == 2
    rc = main(["--eval", str(out), "--eval-frames", "1", "--eval-seed", "3", "--cache-dir", str(tmp_path / "c"),
               "--no-progress"])
    assert rc == 0
    assert "mAP" in json.loads(capsys.readouterr().out.strip().splitlines()[-1])
