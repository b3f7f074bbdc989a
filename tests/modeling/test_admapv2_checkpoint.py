"""Official-layout checkpoints of every ADMapv2 preset load with every key used or named.

No ADMapv2 checkpoint is published. Its key set is the published ADMap list of the config it
extends (``tests/fixtures/golden/keys``) with what the official constructors add for the
auxiliary parts: 150 more ``instance_embedding`` rows (one-to-many queries) and the BEV / PV
segmentation heads. The loss ``pos_weight`` buffers are in the published lists already (the
official head builds its loss modules with aux seg off too); depth supervision adds no key.
"""
import warnings

import pytest
import torch

from admap.config.presets import PRESETS
from admap.modeling.checkpoint import DEAD_PREFIXES, CheckpointError, load_checkpoint
from admap.modeling.model import ADMap
from tests.conftest import GOLDEN

H = "pts_bbox_head."
# ADMapv2 preset -> (the published ADMap key list it extends, the ADMap preset of that config)
BASE = {
    "admapv2_nuscenes_fusion": ("ADMap_fusion_24e", "nuscenes_fusion"),
    "admapv2_nuscenes_camera": ("ADMap_cam_24e", "nuscenes_camera"),
    "admapv2_av2_fusion": ("ADMap_fusion_av2_6e", "av2_fusion"),
    "admapv2_av2_camera": ("ADMap_cam_av2_6e", "av2_camera"),
}
SEG_HEADS = (H + "seg_head.", H + "pv_seg_head.")


def published_keys(name: str) -> dict[str, tuple]:
    """Key -> shape of a published ADMap checkpoint's key list."""
    keys = {}
    for line in (GOLDEN / "keys" / f"{name}.tsv").read_text().splitlines():
        key, shape, _ = line.split("\t")
        keys[key] = tuple(int(s) for s in shape.strip("()").split(",") if s.strip())
    return keys


def admapv2_official_keys(preset: str, embed_dims: int = 256, seg_classes: int = 1) -> dict[str, tuple]:
    """The key set (with shapes) of an official checkpoint of the ADMapv2 ``preset``."""
    keys = published_keys(BASE[preset][0])
    e = embed_dims
    assert keys[H + "instance_embedding.weight"] == (50, 2 * e)
    keys[H + "instance_embedding.weight"] = (50 + 150, 2 * e)
    for head in ("seg_head", "pv_seg_head"):  # Sequential(Conv2d 3x3 no bias, ReLU, Conv2d 1x1)
        keys.update({f"{H}{head}.0.weight": (e, e, 3, 3), f"{H}{head}.2.weight": (seg_classes, e, 1, 1),
                     f"{H}{head}.2.bias": (seg_classes,)})
    return keys


def fake_state_dict(keys: dict[str, tuple]) -> dict[str, torch.Tensor]:
    """Zero tensors of the given shapes without allocating them (expanded scalars)."""
    return {k: torch.zeros((), dtype=torch.int64 if k.endswith("num_batches_tracked") else torch.float32)
            .expand(shape) for k, shape in keys.items()}


def meta_model(preset: str) -> ADMap:
    with torch.device("meta"):
        return ADMap(PRESETS[preset])


def load_official_layout(model: ADMap, keys: dict[str, tuple], unused_prefixes: dict | None = None):
    """Load a checkpoint-shaped ``{"state_dict": {"module." + key: ...}}`` (mmdet's DDP prefix)."""
    ckpt = {"state_dict": {f"module.{k}": v for k, v in fake_state_dict(keys).items()}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # copying into meta parameters is a no-op
        return load_checkpoint(model, ckpt, unused_prefixes)


@pytest.mark.parametrize("preset", sorted(BASE))
def test_official_key_set_loads_completely(preset):
    keys = admapv2_official_keys(preset)
    model = meta_model(preset)
    ours = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    live = {k: v for k, v in keys.items() if not k.startswith(tuple(DEAD_PREFIXES))}
    assert sorted(set(live) - set(ours)) == []
    assert sorted(set(ours) - set(live)) == []
    assert {k: (v, live[k]) for k, v in ours.items() if live[k] != v} == {}
    report = load_official_layout(model, keys)
    assert set(report.loaded) == set(ours)
    assert set(report.unused) == set(keys) - set(ours)
    assert all(report.unused.values())
    assert report.unused[H + "loss_seg.loss_fn.pos_weight"].startswith("BEV segmentation loss")
    assert report.unused[H + "loss_pv_seg.loss_fn.pos_weight"].startswith("PV segmentation loss")
    assert {k.split(".")[1] for k in report.unused} == {
        "positional_encoding", "code_weights", "transformer", "backbone", "loss_seg", "loss_pv_seg"}


@pytest.mark.parametrize("preset", sorted(BASE))
def test_admapv2_adds_only_the_auxiliary_parts(preset):
    """Against the ADMap model it extends: the two segmentation heads and 150 query rows, all
    else (MPN, three decoder stacks, DCN DepthNet, lidar branch of the fusion ones) the same."""
    v2 = {k: tuple(v.shape) for k, v in meta_model(preset).state_dict().items()}
    v1 = {k: tuple(v.shape) for k, v in meta_model(BASE[preset][1]).state_dict().items()}
    assert set(v1) <= set(v2)
    assert all(k.startswith(SEG_HEADS) for k in set(v2) - set(v1))
    assert len(set(v2) - set(v1)) == 6
    assert {k: (v1[k], v2[k]) for k in v1 if v1[k] != v2[k]} == {
        H + "instance_embedding.weight": ((50, 512), (200, 512))}
    assert any(k.startswith("pts_bbox_head.transformer.decoder.2.") for k in v2)
    assert any(k.startswith("lidar_") for k in v2) == PRESETS[preset].fusion


@pytest.mark.parametrize("preset", ["admapv2_nuscenes_camera", "admapv2_av2_fusion"])
def test_plain_admap_checkpoint_is_refused_by_name(preset):
    """A published ADMap checkpoint (no one-to-many rows, no seg heads) given to an ADMapv2
    preset: the error names the query table whose shape differs."""
    with pytest.raises(CheckpointError, match=r"shape mismatch for pts_bbox_head\.instance_embedding"):
        load_official_layout(meta_model(preset), published_keys(BASE[preset][0]))
    # and with the right query table but no seg heads: the missing weights are named
    keys = {k: v for k, v in admapv2_official_keys(preset).items() if not k.startswith(SEG_HEADS)}
    with pytest.raises(CheckpointError, match=r"lacks 6 model key\(s\), first: 'pts_bbox_head\.(pv_)?seg_head"):
        load_official_layout(meta_model(preset), keys)
