"""Model configuration: one flat, frozen dataclass and the named presets.

The presets reproduce the four published ADMap configs exactly (nuScenes / Argoverse2,
fusion / camera-only), plus two tiny ones for fast tests and the shipped demo model's. Official config files are read by
:mod:`admap.config.official` and mapped onto :class:`ADMapConfig`.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field

from admap.config.constants import AV2_CAMERAS, IMAGENET_MEAN, IMAGENET_STD, MAP_CLASSES, NUSCENES_CAMERAS


def padded_size(source_hw: tuple[int, int], scale: float, divisor: int = 32) -> tuple[int, int]:
    """Network input size: ``int(side * scale)`` (as the official resize) padded up to ``divisor``."""
    return tuple(int(math.ceil(int(s * scale) / divisor) * divisor) for s in source_hw)


@dataclass(frozen=True)
class ADMapConfig:
    """Everything that fixes the architecture and its pre/post-processing."""

    name: str = "custom"
    modality: str = "fusion"
    class_names: tuple[str, ...] = MAP_CLASSES
    camera_names: tuple[str, ...] = NUSCENES_CAMERAS
    # images: raw camera size (H, W), the official resize factor and the padded network size
    source_image_size: tuple[int, int] = (900, 1600)
    image_scale: float = 0.5
    image_size: tuple[int, int] = (480, 800)
    img_mean: tuple[float, float, float] = IMAGENET_MEAN
    img_std: tuple[float, float, float] = IMAGENET_STD
    # camera backbone
    resnet_depth: int = 50
    resnet_base_channels: int = 64
    embed_dims: int = 256
    feat_down_sample: int = 32
    # LSS view transform; pc_range is also the map range of the decoded points
    pc_range: tuple[float, ...] = (-15.0, -30.0, -10.0, 15.0, 30.0, 10.0)
    lss_voxel_size: tuple[float, float, float] = (0.15, 0.15, 20.0)
    dbound: tuple[float, float, float] = (1.0, 35.0, 0.5)
    lss_downsample: int = 2
    bev_h: int = 200
    bev_w: int = 100
    # lidar branch (fusion only)
    lidar_range: tuple[float, ...] = (-15.0, -30.0, -5.0, 15.0, 30.0, 3.0)
    lidar_voxel_size: tuple[float, float, float] = (0.15, 0.15, 0.2)
    lidar_in_channels: int = 5
    max_points_per_voxel: int = 10
    max_voxels: tuple[int, int] = (90000, 120000)
    sparse_shape: tuple[int, int, int] = (200, 400, 41)
    sparse_base_channels: int = 16
    sparse_output_channels: int = 128
    sparse_encoder_channels: tuple = ((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128))
    sparse_encoder_paddings: tuple = ((0, 0, 1), (0, 0, 1), (0, 0, (1, 1, 0)), (0, 0))
    # MPN neck
    mpn_out_channels: tuple[int, ...] = (256, 512)
    mpn_layer_nums: tuple[int, ...] = (5, 5)
    mpn_layer_strides: tuple[int, ...] = (1, 2)
    mpn_test_mode: bool = False
    # decoder and head
    num_heads: int = 8
    ffn_dims: int = 512
    num_decoder_layers: int = 6
    num_vec: int = 50
    num_pts: int = 20
    msda_points: int = 4
    dropout: float = 0.1
    post_center_range: tuple[float, ...] = (-20.0, -35.0, -20.0, -35.0, 20.0, 35.0, 20.0, 35.0)
    max_num: int = 50
    # training losses (official weights)
    loss_cls_weight: float = 2.0
    loss_pts_weight: float = 5.0
    loss_dir_weight: float = 0.005
    loss_vddl_weight: float = 1.0

    def __post_init__(self):
        if self.modality not in ("fusion", "camera"):
            raise ValueError(f"modality must be 'fusion' or 'camera', got {self.modality!r}")
        if len(self.camera_names) < 1:
            raise ValueError("camera_names must name at least one camera")
        h, w = self.image_size
        if h % self.feat_down_sample or w % self.feat_down_sample:
            raise ValueError(f"image_size {self.image_size} must be a multiple of "
                             f"feat_down_sample={self.feat_down_sample}")
        nx = round((self.pc_range[3] - self.pc_range[0]) / self.lss_voxel_size[0])
        ny = round((self.pc_range[4] - self.pc_range[1]) / self.lss_voxel_size[1])
        if (ny // self.lss_downsample, nx // self.lss_downsample) != (self.bev_h, self.bev_w):
            raise ValueError(f"bev_h x bev_w = {self.bev_h}x{self.bev_w} does not match the LSS grid "
                             f"{ny}x{nx} downsampled by {self.lss_downsample}")
        if self.embed_dims % self.num_heads:
            raise ValueError(f"embed_dims={self.embed_dims} must be divisible by num_heads={self.num_heads}")
        if len(self.mpn_out_channels) != len(self.mpn_layer_nums) or \
                len(self.mpn_out_channels) != len(self.mpn_layer_strides):
            raise ValueError("mpn_out_channels, mpn_layer_nums and mpn_layer_strides must have equal length")

    @property
    def fusion(self) -> bool:
        return self.modality == "fusion"

    @property
    def num_cams(self) -> int:
        return len(self.camera_names)

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def resnet_out_channels(self) -> int:
        return self.resnet_base_channels * (8 if self.resnet_depth in (18, 34) else 32)

    @property
    def sparse_out_depth(self) -> int:
        """Z size of the sparse encoder output: three stride-2 stages and the (1,1,2) conv_out."""
        z = self.sparse_shape[2]
        for pads in self.sparse_encoder_paddings[:-1]:
            p = pads[-1]
            pz = p[2] if isinstance(p, (tuple, list)) else p
            z = (z + 2 * pz - 3) // 2 + 1
        return (z - 3) // 2 + 1

    @property
    def lidar_bev_channels(self) -> int:
        return self.sparse_output_channels * self.sparse_out_depth

    @property
    def num_decoders(self) -> int:
        """Decoder stacks built (one per MPN output in training structure)."""
        return len(self.mpn_out_channels) + 1

    @property
    def final_decoder_index(self) -> int:
        """The stack official inference decodes: the compressed map's decoder."""
        return 0 if self.mpn_test_mode else len(self.mpn_out_channels)

    def replace(self, **changes) -> "ADMapConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> "ADMapConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown config field(s): {unknown}")

        def tup(v):
            return tuple(tup(x) for x in v) if isinstance(v, (list, tuple)) else v

        return cls(**{k: tup(v) for k, v in d.items()})


def _nuscenes(name: str, modality: str, mpn_test_mode: bool) -> ADMapConfig:
    return ADMapConfig(name=name, modality=modality, mpn_test_mode=mpn_test_mode)


def _av2(name: str, modality: str) -> ADMapConfig:
    return ADMapConfig(
        name=name, modality=modality, camera_names=AV2_CAMERAS,
        source_image_size=(2048, 2048), image_scale=0.3, image_size=padded_size((2048, 2048), 0.3),
        pc_range=(-30.0, -15.0, -10.0, 30.0, 15.0, 10.0),
        lidar_range=(-30.0, -15.0, -5.0, 30.0, 15.0, 3.0), lidar_in_channels=4,
        sparse_shape=(400, 200, 41), bev_h=100, bev_w=200, mpn_test_mode=True,
        post_center_range=(-35.0, -20.0, -35.0, -20.0, 35.0, 20.0, 35.0, 20.0))


_TINY = dict(
    source_image_size=(900, 1600), image_scale=0.16, image_size=padded_size((900, 1600), 0.16), resnet_depth=18,
    embed_dims=32, ffn_dims=64, num_decoder_layers=2, num_vec=10, num_pts=20,
    lss_voxel_size=(0.5, 0.5, 20.0), bev_h=60, bev_w=30,
    lidar_voxel_size=(0.5, 0.5, 0.2), sparse_shape=(60, 120, 41),
    max_voxels=(4000, 6000), sparse_base_channels=8, sparse_output_channels=16,
    sparse_encoder_channels=((8, 8, 16), (16, 16, 16), (16, 16, 16), (16, 16)),
    mpn_out_channels=(32, 64), mpn_layer_nums=(1, 1), max_num=10,
)

# The shipped demo model: tiny_fusion with a quarter-width ResNet-18 (mmdet's
# ``base_channels=16``), 30 queries, and a finer lidar path (0.3 m voxels, one stride-2
# stage: the lidar BEV has 0.6 m cells, where tiny_fusion's has 4 m); 1.4 M parameters,
# trainable on 2 CPU cores and small enough (6 MB) to ship in the package.
_DEMO = dict(_TINY, resnet_base_channels=16, num_vec=30, max_num=50, num_heads=4, dropout=0.0,
             lidar_voxel_size=(0.3, 0.3, 0.2), sparse_shape=(100, 200, 41), max_voxels=(16000, 20000),
             sparse_encoder_channels=((8, 8, 16), (16, 16)), sparse_encoder_paddings=((0, 0, 1), (0, 0)))

PRESETS: dict[str, ADMapConfig] = {
    "nuscenes_fusion": _nuscenes("nuscenes_fusion", "fusion", mpn_test_mode=False),
    "nuscenes_camera": _nuscenes("nuscenes_camera", "camera", mpn_test_mode=True),
    "av2_fusion": _av2("av2_fusion", "fusion"),
    "av2_camera": _av2("av2_camera", "camera"),
    "tiny_fusion": ADMapConfig(name="tiny_fusion", modality="fusion", **_TINY),
    "tiny_camera": ADMapConfig(name="tiny_camera", modality="camera", **_TINY),
    "demo_fusion": ADMapConfig(name="demo_fusion", modality="fusion", **_DEMO),
}


def get_config(name_or_config: "str | ADMapConfig | dict") -> ADMapConfig:
    """A preset by name, a config dict, or a config as is (files: :func:`admap.config.resolve_config`)."""
    if isinstance(name_or_config, ADMapConfig):
        return name_or_config
    if isinstance(name_or_config, dict):
        return ADMapConfig.from_dict(name_or_config)
    if name_or_config in PRESETS:
        return PRESETS[name_or_config]
    raise KeyError(f"unknown config {name_or_config!r}; presets: {sorted(PRESETS)}")
