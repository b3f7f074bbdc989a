"""Official checkpoints of the MapTRv2 / ADMapv2 presets load with every key used or named.

No MapTRv2 key list is published with these fixtures; the official key set is derived here
from the official module structure: the camera backbone, FPN and the shared LSS / head parts
from the published ADMap camera checkpoint's list, the parts MapTRv2 builds differently
(DepthNet without DCN and ASPP mid 96, decoupled decoder layers, 350 instance queries, the
aux segmentation heads) written out from the official constructors.
"""
import warnings
from pathlib import Path

import pytest
import torch

from admap import build_model
from admap.config.presets import PRESETS
from admap.modeling.checkpoint import CheckpointError, load_checkpoint
from admap.modeling.model import ADMap
from tests.conftest import GOLDEN

H = "pts_bbox_head."
DN = H + "transformer.encoder.depth_net."
BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def _tsv(name: str) -> dict[str, tuple]:
    keys = {}
    for line in (GOLDEN / "keys" / f"{name}.tsv").read_text().splitlines():
        key, shape, _ = line.split("\t")
        keys[key] = tuple(int(s) for s in shape.strip("()").split(",") if s.strip())
    return keys


def _bn(prefix: str, c: int) -> dict[str, tuple]:
    return {f"{prefix}.{n}": (() if n == "num_batches_tracked" else (c,)) for n in BN}


def _seg_heads(e: int = 256, s: int = 1) -> dict[str, tuple]:
    out = {}
    for head in ("seg_head", "pv_seg_head"):
        out.update({f"{H}{head}.0.weight": (e, e, 3, 3), f"{H}{head}.2.weight": (s, e, 1, 1),
                    f"{H}{head}.2.bias": (s,)})
    return out


def _decoupled_layer(prefix: str, e: int = 256, heads: int = 8, points: int = 4, ffn: int = 512) -> dict:
    out = {}
    for a in (0, 1):  # mmcv MultiheadAttention wraps nn.MultiheadAttention as .attn
        out.update({f"{prefix}.attentions.{a}.attn.in_proj_weight": (3 * e, e),
                    f"{prefix}.attentions.{a}.attn.in_proj_bias": (3 * e,),
                    f"{prefix}.attentions.{a}.attn.out_proj.weight": (e, e),
                    f"{prefix}.attentions.{a}.attn.out_proj.bias": (e,)})
    msda = {"sampling_offsets": heads * points * 2, "attention_weights": heads * points,
            "value_proj": e, "output_proj": e}
    for name, n in msda.items():
        out.update({f"{prefix}.attentions.2.{name}.weight": (n, e), f"{prefix}.attentions.2.{name}.bias": (n,)})
    for i in range(4):
        out.update({f"{prefix}.norms.{i}.weight": (e,), f"{prefix}.norms.{i}.bias": (e,)})
    out.update({f"{prefix}.ffns.0.layers.0.0.weight": (ffn, e), f"{prefix}.ffns.0.layers.0.0.bias": (ffn,),
                f"{prefix}.ffns.0.layers.1.weight": (e, ffn), f"{prefix}.ffns.0.layers.1.bias": (e,)})
    return out


def maptrv2_nuscenes_official_keys() -> dict[str, tuple]:
    """The key set (with shapes) of an official ``maptrv2_nusc_r50_24ep`` checkpoint."""
    cam = _tsv("ADMap_cam_24e")  # same backbone, FPN, LSS (apart from the DepthNet variant), BEV size
    keep = ("img_backbone.", "img_neck.", H + "code_weights", H + "positional_encoding.",
            H + "transformer.level_embeds", H + "transformer.cams_embeds", H + "transformer.can_bus_mlp.",
            H + "transformer.reference_points.", H + "loss_seg.", H + "loss_pv_seg.",
            H + "cls_branches.", H + "reg_branches.", H + "pts_embedding.", H + "transformer.encoder.")
    keys = {k: v for k, v in cam.items() if k.startswith(keep)
            and not k.startswith((DN + "depth_conv.3.", DN + "depth_conv.4.", DN + "depth_conv.5."))}
    # DepthNet(use_dcn=False, aspp_mid_channels=96): ASPP at depth_conv.3, the 1x1 conv at .4
    aspp, mid = DN + "depth_conv.3.", 96
    for i, k in ((1, 1), (2, 3), (3, 3), (4, 3)):
        keys[f"{aspp}aspp{i}.atrous_conv.weight"] = (mid, 256, k, k)
        keys.update(_bn(f"{aspp}aspp{i}.bn", mid))
    keys[f"{aspp}global_avg_pool.1.weight"] = (mid, 256, 1, 1)
    keys.update(_bn(f"{aspp}global_avg_pool.2", mid))
    keys[f"{aspp}conv1.weight"] = (256, 5 * mid, 1, 1)
    keys.update(_bn(f"{aspp}bn1", 256))
    keys[DN + "depth_conv.4.weight"], keys[DN + "depth_conv.4.bias"] = (68, 256, 1, 1), (68,)
    for layer in range(6):  # one stack of DecoupledDetrTransformerDecoderLayer
        keys.update(_decoupled_layer(f"{H}transformer.decoder.layers.{layer}"))
    keys[H + "instance_embedding.weight"] = (50 + 300, 512)
    keys.update(_seg_heads())
    return keys


def admapv2_official_keys() -> dict[str, tuple]:
    """The published ADMap fusion key set with ADMapv2's additions: 150 one-to-many instance
    queries and the two aux segmentation heads."""
    keys = _tsv("ADMap_fusion_24e")
    keys[H + "instance_embedding.weight"] = (50 + 150, 512)
    keys.update(_seg_heads())
    return keys


# what an official checkpoint holds that the model does not build, by key prefix
DEAD = (H + "code_weights", H + "positional_encoding.", H + "transformer.level_embeds",
        H + "transformer.cams_embeds", H + "transformer.can_bus_mlp.", H + "loss_seg.",
        H + "loss_pv_seg.", H + "backbone.", H + "transformer.compress_layer.")


def _fake(keys: dict[str, tuple]) -> dict[str, torch.Tensor]:
    """Zero tensors of the given shapes without allocating them (expanded scalars)."""
    return {k: torch.zeros((), dtype=torch.int64 if k.endswith("num_batches_tracked") else torch.float32)
            .expand(shape) for k, shape in keys.items()}


@pytest.mark.parametrize(("preset", "official"), [("maptrv2_nuscenes", maptrv2_nuscenes_official_keys),
                                             ("admapv2_nuscenes_fusion", admapv2_official_keys)])
def test_official_key_set_loads_completely(preset, official):
    keys = official()
    with torch.device("meta"):
        model = ADMap(PRESETS[preset])
    ours = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    live = {k: v for k, v in keys.items() if not k.startswith(DEAD)}
    assert sorted(set(live) - set(ours)) == []
    assert sorted(set(ours) - set(live)) == []
    assert {k: v for k, v in ours.items() if live[k] != v} == {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # copying into meta parameters is a no-op
        report = load_checkpoint(model, {"state_dict": {f"module.{k}": v for k, v in _fake(keys).items()}})
    assert set(report.loaded) == set(ours)
    assert set(report.unused) == set(keys) - set(ours)
    assert all(report.unused.values())
    assert report.unused[H + "loss_seg.loss_fn.pos_weight"].startswith("BEV segmentation loss")
    assert report.unused[H + "loss_pv_seg.loss_fn.pos_weight"].startswith("PV segmentation loss")


def test_spec_key_names():
    with torch.device("meta"):
        sd = ADMap(PRESETS["maptrv2_nuscenes"]).state_dict()
    assert tuple(sd[H + "transformer.decoder.layers.0.attentions.0.attn.in_proj_weight"].shape) == (768, 256)
    assert tuple(sd[H + "seg_head.0.weight"].shape) == (256, 256, 3, 3)
    assert tuple(sd[H + "instance_embedding.weight"].shape) == (350, 512)
    assert tuple(sd[DN + "depth_conv.3.conv1.weight"].shape) == (256, 480, 1, 1)
    assert tuple(sd[DN + "depth_conv.4.weight"].shape) == (68, 256, 1, 1)
    assert not any(k.startswith(DN + "depth_conv.5") for k in sd)


@pytest.mark.parametrize("name", ["tiny_maptrv2", "tiny_admapv2"])
def test_official_layout_checkpoint_roundtrip(name, tmp_path: Path):
    """Our state_dict plus what the official head also saves (the loss pos_weight buffers and
    the other dead keys) loads into a differently seeded model: nothing unexpected, every
    weight taken."""
    src = build_model(name, seed=1)
    e = src.cfg.embed_dims
    extra = {H + "loss_seg.loss_fn.pos_weight": torch.tensor([4.0]),
             H + "loss_pv_seg.loss_fn.pos_weight": torch.tensor([1.0]),
             H + "code_weights": torch.ones(4), H + "transformer.level_embeds": torch.zeros(4, e),
             H + "transformer.cams_embeds": torch.zeros(src.cfg.num_cams, e),
             H + "positional_encoding.row_embed.weight": torch.zeros(src.cfg.bev_h, e // 2)}
    p = tmp_path / "official.pth"
    torch.save({"meta": {"epoch": 24}, "state_dict": {f"module.{k}": v for k, v in
                                                      {**src.state_dict(), **extra}.items()}}, p)
    dst = build_model(name, seed=2)
    report = load_checkpoint(dst, p)
    assert set(report.unused) == set(extra)
    assert len(report.loaded) == len(src.state_dict())
    for k, v in src.state_dict().items():
        assert torch.equal(dst.state_dict()[k], v), k
    # a MapTRv2 checkpoint is no ADMapv2 checkpoint and vice versa: the report names the key
    other = build_model("tiny_admapv2" if name == "tiny_maptrv2" else "tiny_maptrv2", seed=0)
    with pytest.raises(CheckpointError, match=r"shape mismatch|unexpected key|lacks"):
        load_checkpoint(other, p)
