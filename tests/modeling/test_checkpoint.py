"""Official checkpoint loading: every key loaded or explained; errors name the key."""
import os
import pickle
from pathlib import Path

import pytest
import torch

from admap import build_model
from admap.config.official import config_from_official
from admap.modeling.checkpoint import CheckpointError, load_checkpoint, load_model, read_checkpoint, save_checkpoint
from tests.config.official_configs import config_text

KEY_LISTS = {"ADMap_fusion_24e": "nuscenes_fusion", "ADMap_cam_24e": "nuscenes_camera",
             "ADMap_fusion_av2_6e": "av2_fusion", "ADMap_cam_av2_6e": "av2_camera"}
_DTYPES = {"float32": torch.float32, "int64": torch.int64}


def _fabricate(tsv: Path) -> dict[str, torch.Tensor]:
    sd = {}
    for line in tsv.read_text().splitlines():
        key, shape, dtype = line.split("\t")
        dims = tuple(int(x) for x in shape.strip("()").split(",") if x.strip())
        sd[key] = torch.zeros(dims, dtype=_DTYPES[dtype])
    return sd


@pytest.mark.parametrize("keys_name", sorted(KEY_LISTS))
def test_published_key_lists_load_completely(keys_name, golden_root):
    tsv = golden_root / "keys" / f"{keys_name}.tsv"
    sd = _fabricate(tsv)
    model = build_model(KEY_LISTS[keys_name])
    report = load_checkpoint(model, {"state_dict": {f"module.{k}": v for k, v in sd.items()},
                                     "meta": {"config": "x = 1"}})
    assert set(report.loaded) | set(report.unused) == set(sd)
    assert set(report.loaded) == set(model.state_dict())
    assert all(report.unused.values())
    print(keys_name, report.summary())


@pytest.fixture(scope="module")
def tiny():
    return build_model("tiny_fusion", seed=0)


def test_errors_name_the_key(tiny):
    sd = {k: v.clone() for k, v in tiny.state_dict().items()}
    k = next(k for k in sd if k.endswith("weight") and sd[k].dim() == 4)
    bad = dict(sd)
    bad[k] = torch.zeros(1)
    with pytest.raises(CheckpointError, match=k.replace(".", r"\.")):
        load_checkpoint(tiny, bad)
    extra = dict(sd, **{"pts_bbox_head.something_new.weight": torch.zeros(2)})
    with pytest.raises(CheckpointError, match="something_new"):
        load_checkpoint(tiny, extra)
    missing = dict(sd)
    del missing[k]
    with pytest.raises(CheckpointError, match=k.replace(".", r"\.")):
        load_checkpoint(tiny, missing)


def test_dead_keys_are_explained(tiny):
    sd = dict(tiny.state_dict())
    sd["pts_bbox_head.transformer.can_bus_mlp.0.weight"] = torch.zeros(3, 3)
    sd["pts_bbox_head.backbone.blocks.0.0.weight"] = torch.zeros(3, 3)
    report = load_checkpoint(tiny, sd)
    assert "CAN-bus" in report.unused["pts_bbox_head.transformer.can_bus_mlp.0.weight"]
    assert len(report.loaded) == len(tiny.state_dict())


def test_roundtrip_and_embedded_config(tiny, tmp_path):
    p = tmp_path / "ours.pth"
    save_checkpoint(tiny, p)
    model, report = load_model(p)
    assert model.cfg == tiny.cfg
    assert len(report.loaded) == len(tiny.state_dict())
    for k, v in tiny.state_dict().items():
        assert torch.equal(model.state_dict()[k], v)


def test_official_checkpoint_with_meta_config(tmp_path):
    text = config_text("nuscenes", "camera", depth=18, num_layers=1)
    cfg = config_from_official(text)
    src = build_model(cfg, seed=3)
    p = tmp_path / "official.pth"
    torch.save({"meta": {"config": text, "mmcv_version": "1.4.0", "epoch": 24},
                "state_dict": {f"module.{k}": v for k, v in src.state_dict().items()}}, p)
    model, report = load_model(p)
    assert model.cfg.resnet_depth == 18
    assert model.cfg.num_decoder_layers == 1
    assert len(report.loaded) == len(src.state_dict())


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {os.environ.get('ADMAP_EVIL_MARK', '/tmp/admap_evil')}",))


def test_checkpoint_code_is_never_executed(tmp_path, monkeypatch):
    mark = tmp_path / "executed"
    monkeypatch.setenv("ADMAP_EVIL_MARK", str(mark))
    p = tmp_path / "evil.pth"
    with open(p, "wb") as f:
        pickle.dump({"state_dict": {"a": _Evil()}}, f)
    with pytest.raises(CheckpointError, match="weights-only"):
        read_checkpoint(p)
    assert not mark.exists()
    with pytest.raises(CheckpointError, match="not found"):
        read_checkpoint(tmp_path / "nope.pth")
    (tmp_path / "text.pth").write_text("hello")
    with pytest.raises(CheckpointError):
        read_checkpoint(tmp_path / "text.pth")
