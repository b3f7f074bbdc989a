"""Presets and the non-executing reader of official config files."""
import dataclasses
from pathlib import Path

import pytest

from admap import PRESETS, ConfigError, UnsupportedConfigError, config_from_official, resolve_config
from admap.config.official import parse_config_text
from admap.config.presets import ADMapConfig, padded_size
from tests.config.official_configs import PUBLISHED, config_text

_LIDAR_FIELDS = {"lidar_range", "lidar_voxel_size", "lidar_in_channels", "max_points_per_voxel", "max_voxels",
                 "sparse_shape", "sparse_base_channels", "sparse_output_channels", "sparse_encoder_channels",
                 "sparse_encoder_paddings"}


def _diff(a: ADMapConfig, b: ADMapConfig) -> dict:
    """Fields that differ; lidar fields do not shape a camera-only model."""
    skip = _LIDAR_FIELDS if not (a.fusion or b.fusion) else set()
    return {f.name: (getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
            if f.name not in skip and getattr(a, f.name) != getattr(b, f.name)}


@pytest.mark.parametrize("preset", sorted(PUBLISHED))
def test_official_text_gives_the_preset(preset):
    cfg = config_from_official(config_text(*PUBLISHED[preset]), name=preset)
    assert _diff(cfg, PRESETS[preset]) == {}


def test_paper_sizes():
    c = PRESETS["nuscenes_fusion"]
    assert c.image_size == (480, 800)
    assert (c.bev_h, c.bev_w) == (200, 100)
    assert c.lidar_bev_channels == 256
    assert c.num_decoders == 3
    assert c.final_decoder_index == 2
    assert PRESETS["nuscenes_camera"].final_decoder_index == 0
    a = PRESETS["av2_fusion"]
    assert (a.bev_h, a.bev_w) == (100, 200)
    assert a.num_cams == 7
    assert a.lidar_in_channels == 4
    assert padded_size((900, 1600), 0.5) == (480, 800)


def test_edited_copies():
    cfg = config_from_official(config_text("nuscenes", "fusion", depth=18, num_layers=2, scale=0.25))
    assert cfg.resnet_depth == 18
    assert cfg.num_decoder_layers == 2
    assert cfg.image_size == padded_size((900, 1600), 0.25) == (256, 416)
    wide = config_from_official(config_text("nuscenes", "camera", pc_range=[-15.0, -45.0, -10.0, 15.0, 45.0, 10.0]))
    assert (wide.bev_h, wide.bev_w) == (300, 100)
    assert wide.pc_range[1] == -45.0
    assert config_from_official(config_text("nuscenes", "fusion", vddl=2.0)).loss_vddl_weight == 2.0


def test_golden_e2e_config(golden_root):
    cfg = config_from_official(golden_root / "e2e_fusion_small" / "config.py")
    assert _diff(cfg, PRESETS["nuscenes_fusion"]).keys() == {"name", "resnet_depth", "num_decoder_layers"}


def test_config_code_is_never_executed(tmp_path):
    marker = tmp_path / "pwned"
    text = config_text("nuscenes", "camera", extra=f"\nx = __import__('os').system('touch {marker}')\n"
                                                   f"exec('open(\"{marker}\", \"w\")')\n")
    cfg = config_from_official(text)
    assert not marker.exists()
    assert cfg.modality == "camera"


@pytest.mark.parametrize(("old", "new", "field"), [
    ("depth=50", "depth=77", "img_backbone.depth"),
    # one-to-many queries and aux seg are supported now (test_maptrv2_configs.py); what
    # stays unsupported about them: a negative query count, aux seg without a head
    ("num_vec_one2many = 0", "num_vec_one2many = -3", "num_vec_one2many"),
    ("use_aux_seg=False, bev_seg=True, pv_seg=True", "use_aux_seg=True, bev_seg=False, pv_seg=False",
     "aux_seg"),
    ("num_levels=1)", "num_levels=4)", "num_levels"),
    ("type='FastPN'", "type='SECONDFPN'", "neck.type"),
    ("block_type='basicblock'", "block_type='conv_module'", "block_type"),
    ("modality='fusion',\n    lidar", "modality='radar',\n    lidar", "modality"),
    ("in_channels=[_dim_, 256]", "in_channels=[_dim_, 128]", "fuser.in_channels"),
    ("bev_h_ = 200", "bev_h_ = 150", "bev_h"),
    ("to_rgb=True", "to_rgb=False", "to_rgb"),
])
def test_unsupported_settings_fail_clearly(old, new, field):
    text = config_text("nuscenes", "fusion")
    assert old in text
    with pytest.raises(UnsupportedConfigError, match=field.split(".")[-1]):
        config_from_official(text.replace(old, new))


def test_model_built_from_a_function_call_is_reported():
    text = config_text("nuscenes", "camera").replace("num_vec_one2one = 50", "num_vec_one2one = compute()")
    with pytest.raises(UnsupportedConfigError, match=r"num_vec_one2one|compute"):
        config_from_official(text)


def test_parser_arithmetic():
    env = parse_config_text("a = 3\nb = a * 2 + 1\nc = [a, b][1] // 2\nd = dict(x=-a, **dict(y=b))\n"
                            "e = len([1, 2]) if a > 2 else 0\nf = (1, 2) + (3,)\n")
    assert (env["b"], env["c"], env["d"], env["e"], env["f"]) == (7, 3, {"x": -3, "y": 7}, 2, (1, 2, 3))


def test_config_roundtrip_and_errors(tmp_path):
    for cfg in PRESETS.values():
        assert ADMapConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match=r"nuscenes_fusionn.*neither a preset"):
        resolve_config("nuscenes_fusionn")
    with pytest.raises(ValueError, match="unknown config field"):
        ADMapConfig.from_dict({"embed_dim": 3})
    with pytest.raises(ValueError, match="multiple of"):
        PRESETS["tiny_fusion"].replace(image_size=(100, 352))
    with pytest.raises(FileNotFoundError):
        config_from_official(Path(tmp_path / "missing.py"))
    with pytest.raises(UnsupportedConfigError, match="not valid Python"):
        config_from_official("model = dict(\n")
