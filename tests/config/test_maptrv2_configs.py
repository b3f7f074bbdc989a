"""MapTRv2 / ADMapv2 configs: presets == the official texts, new fields, validation, round trips."""
import dataclasses

import pytest

from admap import PRESETS, UnsupportedConfigError, config_from_official
from admap.config.official import parse_config_text
from admap.config.presets import MAP_CLASSES_CENTERLINE, ADMapConfig
from admap.config.translate import DECOUPLED_LAYER, head_kwargs, head_training_settings, lss_kwargs
from tests.config.official_configs import (
    ADMAPV2,
    PUBLISHED,
    PUBLISHED_MAPTRV2,
    admapv2_config_text,
    config_text,
    maptrv2_config_text,
)

NEW_FIELDS = ("depthnet_dcn", "aspp_mid_channels", "use_mpn", "decoder_layer", "num_vec_one2many",
              "k_one2many", "lambda_one2many", "code_size", "aux_bev_seg", "aux_pv_seg", "seg_classes",
              "use_depth_loss", "loss_seg_weight", "seg_pos_weight", "loss_pv_seg_weight",
              "pv_seg_pos_weight", "loss_depth_weight")
_LIDAR = ("lidar_", "sparse_", "max_points_per_voxel", "max_voxels")


def _diff(a: ADMapConfig, b: ADMapConfig) -> dict:
    skip_lidar = not (a.fusion or b.fusion)
    return {f.name: (getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
            if not (skip_lidar and f.name.startswith(_LIDAR)) and getattr(a, f.name) != getattr(b, f.name)}


@pytest.mark.parametrize("preset", sorted(PUBLISHED_MAPTRV2))
def test_maptrv2_text_gives_the_preset(preset):
    cfg = config_from_official(maptrv2_config_text(*PUBLISHED_MAPTRV2[preset]), name=preset)
    assert _diff(cfg, PRESETS[preset]) == {}


@pytest.mark.parametrize("preset", sorted(ADMAPV2))
def test_admapv2_text_gives_the_preset(preset):
    dataset, modality = ADMAPV2[preset]
    cfg = config_from_official(admapv2_config_text(dataset, modality), name=preset)
    assert _diff(cfg, PRESETS[preset]) == {}
    # ADMapv2 = a published ADMap model plus the auxiliary training parts, nothing else
    base = PRESETS[{"nuscenes": "nuscenes_", "av2": "av2_"}[dataset] + modality]
    assert set(_diff(cfg, base)) == {"name", "num_vec_one2many", "k_one2many", "aux_bev_seg",
                                     "aux_pv_seg", "use_depth_loss"}


def test_every_admapv2_row_of_the_paper():
    """nuScenes and Argoverse2, camera-only and camera + lidar; k = 3, 150 one-to-many queries,
    both segmentation heads and depth supervision on every one; ADMap's 2-D points and MPN."""
    assert sorted(n for n in PRESETS if n.startswith("admapv2_")) == sorted(ADMAPV2)
    for name, (dataset, modality) in ADMAPV2.items():
        cfg = PRESETS[name]
        assert (cfg.family, cfg.use_mpn, cfg.modality, cfg.code_size) == ("admap", True, modality, 2), name
        assert (cfg.num_vec, cfg.num_vec_one2many, cfg.k_one2many, cfg.num_vec_total) == (50, 150, 3, 200), name
        assert cfg.aux_bev_seg, name
        assert cfg.aux_pv_seg, name
        assert cfg.seg_classes == 1, name
        assert cfg.use_depth_loss, name
        assert cfg.num_cams == (6 if dataset == "nuscenes" else 7), name
        assert (cfg.bev_h, cfg.bev_w) == ((200, 100) if dataset == "nuscenes" else (100, 200)), name
        # the published ADMap configs: only nuScenes fusion decodes the compressed map's stack
        assert cfg.mpn_test_mode == (name != "admapv2_nuscenes_fusion"), name
        assert cfg.depthnet_dcn, name
        assert cfg.aspp_mid_channels == -1, name
        assert cfg.loss_vddl_weight == 1.0, name


def test_published_maptrv2_values():
    v2 = PRESETS["maptrv2_nuscenes"]
    assert (v2.family, v2.decoder_layer, v2.use_mpn, v2.modality) == ("maptrv2", "decoupled", False, "camera")
    assert (v2.num_vec, v2.num_vec_one2many, v2.k_one2many, v2.num_vec_total) == (50, 300, 6, 350)
    assert (v2.aux_bev_seg, v2.aux_pv_seg, v2.seg_classes, v2.use_depth_loss) == (True, True, 1, True)
    assert (v2.depthnet_dcn, v2.aspp_mid_channels, v2.code_size) == (False, 96, 2)
    assert (v2.loss_cls_weight, v2.loss_pts_weight, v2.loss_dir_weight, v2.loss_vddl_weight) == (2.0, 5.0, 0.005, 0.0)
    assert (v2.seg_pos_weight, v2.loss_seg_weight, v2.pv_seg_pos_weight, v2.loss_pv_seg_weight,
            v2.loss_depth_weight) == (4.0, 1.0, 1.0, 2.0, 3.0)
    assert (v2.num_decoders, v2.final_decoder_index, v2.image_size, v2.bev_h, v2.bev_w) == (1, 0, (480, 800), 200, 100)
    cl = PRESETS["maptrv2_nuscenes_centerline"]
    assert cl.class_names == MAP_CLASSES_CENTERLINE
    assert cl.num_vec == 70
    assert cl.num_classes == 4
    a3 = PRESETS["maptrv2_av2_3d"]
    assert (a3.code_size, a3.num_cams, a3.bev_h, a3.bev_w, a3.use_depth_loss) == (3, 7, 100, 200, False)
    assert a3.pc_range == (-30.0, -15.0, -5.0, 30.0, 15.0, 3.0)
    assert a3.lss_voxel_size == (0.15, 0.15, 8.0)
    assert PRESETS["maptrv2_av2_3d_centerline"].num_classes == 4


def test_defaults_keep_the_admap_presets():
    """The new fields' defaults are the ADMap configs' values: nothing changes for them."""
    defaults = ADMapConfig()
    for name in ("nuscenes_fusion", "nuscenes_camera", "av2_fusion", "av2_camera", "tiny_fusion",
                 "tiny_camera", "demo_fusion"):
        cfg = PRESETS[name]
        assert {f: getattr(cfg, f) for f in NEW_FIELDS} == {f: getattr(defaults, f) for f in NEW_FIELDS}, name
        assert cfg.family == "admap"
        assert cfg.num_vec_total == cfg.num_vec
        assert not cfg.aux_seg
    for preset, args in PUBLISHED.items():
        assert _diff(config_from_official(config_text(*args), name=preset), PRESETS[preset]) == {}


def test_tiny_presets_have_every_auxiliary_part():
    for name, family in (("tiny_maptrv2", "maptrv2"), ("tiny_admapv2", "admap")):
        cfg = PRESETS[name]
        assert cfg.family == family
        assert cfg.embed_dims == 32
        assert cfg.resnet_depth == 18
        assert cfg.num_vec_one2many > 0
        assert cfg.k_one2many > 0
        assert cfg.aux_bev_seg
        assert cfg.aux_pv_seg
        assert cfg.use_depth_loss
    assert PRESETS["tiny_maptrv2"].modality == "camera"
    assert not PRESETS["tiny_maptrv2"].depthnet_dcn
    assert PRESETS["tiny_admapv2"].modality == "fusion"
    assert PRESETS["tiny_admapv2"].use_mpn


def test_old_config_dicts_still_load():
    """Manifests written before the new fields store config dicts without them."""
    for name in ("nuscenes_fusion", "tiny_camera", "demo_fusion"):
        old = {k: v for k, v in PRESETS[name].to_dict().items() if k not in NEW_FIELDS}
        assert ADMapConfig.from_dict(old) == PRESETS[name]
    for cfg in PRESETS.values():
        assert ADMapConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(("changes", "match"), [
    (dict(decoder_layer="detr"), "decoder_layer"),
    (dict(decoder_layer="decoupled"), "use_mpn=False"),
    (dict(num_vec_one2many=20), "k_one2many"),
    (dict(num_vec_one2many=-1), "num_vec_one2many"),
    (dict(code_size=4), "code_size"),
    (dict(seg_classes=0), "seg_classes"),
    (dict(aspp_mid_channels=0), "aspp_mid_channels"),
    (dict(seg_pos_weight=-1.0), "seg_pos_weight"),
    (dict(class_names=("divider", "divider")), "unique"),
    (dict(max_num=31), "max_num"),
    (dict(lss_voxel_size=(0.5, 0.5, 10.0)), "one z cell"),
])
def test_invalid_combinations_fail_clearly(changes, match):
    with pytest.raises(ValueError, match=match):
        PRESETS["tiny_camera"].replace(**changes)


def test_valid_combinations():
    tiny = PRESETS["tiny_camera"]
    assert tiny.replace(use_mpn=False).num_decoders == 1  # ADMap head without the MPN
    assert tiny.replace(use_mpn=False).final_decoder_index == 0
    assert tiny.replace(num_vec_one2many=5, k_one2many=1).num_vec_total == 15
    assert PRESETS["tiny_maptrv2"].replace(code_size=3, modality="fusion").fusion


def test_maptrv2_reader_details():
    text = maptrv2_config_text("nuscenes")
    env = parse_config_text(text)
    head = env["model"]["pts_bbox_head"]
    hk = head_kwargs(head)
    assert hk["layer_type"] == DECOUPLED_LAYER
    assert hk["neck"] is None
    assert hk["num_decoders"] == 1
    assert (hk["num_vec"], hk["num_vec_one2many"], hk["code_size"]) == (50, 300, 2)
    assert (hk["aux_bev_seg"], hk["aux_pv_seg"], hk["seg_classes"]) == (True, True, 1)
    assert head_training_settings(head)["k_one2many"] == 6
    lss = lss_kwargs(head["transformer"]["encoder"])
    assert lss["depthnet_cfg"] == dict(use_dcn=False, aspp_mid_channels=96, with_cp=False)
    # MapTRv2's depth loss follows the train pipeline: without gt_depth there is none
    no_depth = text.replace("keys=['img', 'gt_depth']", "keys=['img']")
    assert not config_from_official(no_depth).use_depth_loss
    # aux heads one at a time; off altogether
    only_bev = config_from_official(text.replace("    pv_seg=True,", "    pv_seg=False,"))
    assert only_bev.aux_bev_seg
    assert not only_bev.aux_pv_seg
    off = config_from_official(text.replace("use_aux_seg=True", "use_aux_seg=False"))
    assert not off.aux_seg
    a3 = parse_config_text(maptrv2_config_text("av2"))["model"]["pts_bbox_head"]
    assert head_kwargs(a3)["code_size"] == 3


def test_admap_reader_with_aux_switches():
    cfg = config_from_official(admapv2_config_text())
    assert (cfg.num_vec_one2many, cfg.k_one2many, cfg.use_depth_loss, cfg.aux_bev_seg, cfg.aux_pv_seg) == \
        (150, 3, True, True, True)
    # no one-to-many queries: k has no effect and is stored as 0 (the published configs say 2)
    assert config_from_official(config_text("nuscenes", "fusion")).k_one2many == 0
    no_neck = config_text("nuscenes", "camera").replace("use_fast_perception_neck = True",
                                                       "use_fast_perception_neck = False")
    cfg = config_from_official(no_neck)
    assert not cfg.use_mpn
    assert cfg.decoder_layer == "admap"
    assert cfg.num_decoders == 1


@pytest.mark.parametrize(("text", "old", "new", "match"), [
    ("v2", "type='MapTRv2Head'", "type='MapTRHead'", "pts_bbox_head.type"),
    ("v2", "type='MapTRv2',", "type='MapTRv3',", "model.type"),
    ("av2", "pred_z_flag=True,\n    gt_z_flag=True", "pred_z_flag=True,\n    gt_z_flag=False", "z_cfg"),
    ("v2", "aspp_mid_channels=96)", "aspp_mid_channels=96, use_aspp=False)", "use_aspp"),
    ("v2", "'depth': [1.0, 35.0, 0.5]", "'depth': [1.0, 60.0, 0.5]", "grid_config"),
    ("v2", "pv_thickness=1", "pv_thickness=2", "pv_thickness"),
    ("v2", "type='DecoupledDetrTransformerDecoderLayer'", "type='CustomDetrTransformerDecoderLayer'",
     "operation_order|decoder layers"),
    ("admapv2", "num_instance=num_vec_one2one + num_vec_one2many", "num_instance=num_vec_one2one",
     "num_instance"),
    ("admapv2", "k_one2many=3", "k_one2many=0", "k_one2many"),
])
def test_unsupported_maptrv2_settings_fail_clearly(text, old, new, match):
    src = {"v2": maptrv2_config_text("nuscenes"), "av2": maptrv2_config_text("av2"),
           "admapv2": admapv2_config_text()}[text]
    assert old in src
    with pytest.raises(UnsupportedConfigError, match=match):
        config_from_official(src.replace(old, new))
