"""Model configuration: one flat, frozen dataclass and the named presets.

The presets reproduce the four published ADMap configs exactly (nuScenes / Argoverse2,
fusion / camera-only) and the four published MapTRv2 ones (nuScenes / Argoverse2-3D, with
and without centerlines), add the four ADMapv2 rows of the paper (each ADMap config with
MapTRv2's auxiliary training parts; no published config), tiny ones for fast tests and the
shipped demo model's. Official config
files are read by :mod:`admap.config.official` and mapped onto :class:`ADMapConfig`.

Two model families share the dataclass: ADMap (``decoder_layer="admap"``: IIA decoder
layers, MPN neck with one decoder stack per MPN output) and MapTRv2
(``decoder_layer="decoupled"``, ``use_mpn=False``: one stack of decoupled layers on the
fused BEV). Both can carry the auxiliary training parts: one-to-many queries, BEV / PV
segmentation heads, depth supervision, 3-D points (``code_size=3``).
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass

from admap.config.constants import (
    AV2_CAMERAS,
    AV2_PAD_RGB,
    IMAGENET_MEAN,
    IMAGENET_STD,
    MAP_CLASSES,
    MAP_CLASSES_CENTERLINE,
    NUSCENES_CAMERAS,
)

# the MapTRv2 "w_centerline" configs add a fourth class
DECODER_LAYERS = ("admap", "decoupled")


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
    # colour the official loader pads every raw image with, bottom/right, to the source canvas
    # before the resize (AV2: RGB (0, 0, 128), admap.data.av2); None: no canvas padding
    image_pad_rgb: tuple[int, int, int] | None = None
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
    # DepthNet variant: ADMap = DCN before the depth logits, ASPP mid channels = the DepthNet
    # width (-1); MapTRv2 = no DCN, ASPP mid channels 96
    depthnet_dcn: bool = True
    aspp_mid_channels: int = -1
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
    # MPN neck (use_mpn=False: no FastPN, a single decoder stack on the fused BEV)
    use_mpn: bool = True
    mpn_out_channels: tuple[int, ...] = (256, 512)
    mpn_layer_nums: tuple[int, ...] = (5, 5)
    mpn_layer_strides: tuple[int, ...] = (1, 2)
    mpn_test_mode: bool = False
    # decoder and head; decoder_layer "admap" = CustomDetrTransformerDecoderLayer (IIA),
    # "decoupled" = MapTRv2's DecoupledDetrTransformerDecoderLayer
    decoder_layer: str = "admap"
    num_heads: int = 8
    ffn_dims: int = 512
    num_decoder_layers: int = 6
    num_vec: int = 50  # one-to-one instance queries (the ones inference decodes)
    num_pts: int = 20
    # one-to-many query group (training: GT repeated k_one2many times, loss x lambda_one2many)
    num_vec_one2many: int = 0
    k_one2many: int = 0
    lambda_one2many: float = 1.0
    # point coordinates: 2 = (x, y); 3 = (x, y, z) (MapTRv2 Argoverse2-3D)
    code_size: int = 2
    # auxiliary segmentation heads (aux_seg.use_aux_seg with bev_seg / pv_seg)
    aux_bev_seg: bool = False
    aux_pv_seg: bool = False
    seg_classes: int = 1
    # depth supervision of the LSS DepthNet
    use_depth_loss: bool = False
    msda_points: int = 4
    dropout: float = 0.1
    post_center_range: tuple[float, ...] = (-20.0, -35.0, -20.0, -35.0, 20.0, 35.0, 20.0, 35.0)
    max_num: int = 50
    # training losses (official weights)
    loss_cls_weight: float = 2.0
    loss_pts_weight: float = 5.0
    loss_dir_weight: float = 0.005
    loss_vddl_weight: float = 1.0  # 0 for MapTRv2 (its head has no loss_diff_pts)
    loss_seg_weight: float = 1.0
    seg_pos_weight: float = 4.0
    loss_pv_seg_weight: float = 2.0
    pv_seg_pos_weight: float = 1.0
    loss_depth_weight: float = 3.0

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
        nz = round((self.pc_range[5] - self.pc_range[2]) / self.lss_voxel_size[2])
        if nz != 1:
            raise ValueError(f"the LSS grid must have one z cell (pc_range z span / lss_voxel_size[2]), "
                             f"got {nz}: its downsample convs take embed_dims channels")
        if len(self.class_names) < 1 or len(set(self.class_names)) != len(self.class_names):
            raise ValueError(f"class_names must be non-empty and unique, got {self.class_names}")
        if self.decoder_layer not in DECODER_LAYERS:
            raise ValueError(f"decoder_layer must be one of {DECODER_LAYERS}, got {self.decoder_layer!r}")
        if self.decoder_layer == "decoupled" and self.use_mpn:
            raise ValueError("decoder_layer='decoupled' (MapTRv2) has no MPN neck: set use_mpn=False")
        if self.num_vec < 1 or self.num_pts < 1:
            raise ValueError(f"num_vec and num_pts must be positive, got {self.num_vec}, {self.num_pts}")
        if self.max_num > self.num_vec * self.num_classes:
            raise ValueError(f"max_num={self.max_num} exceeds num_vec x classes = "
                             f"{self.num_vec * self.num_classes} (the decoder's top-k pool)")
        if self.num_vec_one2many < 0:
            raise ValueError(f"num_vec_one2many must be >= 0, got {self.num_vec_one2many}")
        if self.num_vec_one2many and self.k_one2many < 1:
            raise ValueError(f"num_vec_one2many={self.num_vec_one2many} needs k_one2many >= 1 "
                             f"(GT repetitions of the one-to-many loss), got {self.k_one2many}")
        if self.k_one2many < 0 or self.lambda_one2many < 0:
            raise ValueError("k_one2many and lambda_one2many must be >= 0")
        if self.code_size not in (2, 3):
            raise ValueError(f"code_size must be 2 (x, y) or 3 (x, y, z), got {self.code_size}")
        if self.seg_classes < 1:
            raise ValueError(f"seg_classes must be >= 1, got {self.seg_classes}")
        if self.aspp_mid_channels != -1 and self.aspp_mid_channels < 1:
            raise ValueError(f"aspp_mid_channels must be -1 (= DepthNet width) or positive, "
                             f"got {self.aspp_mid_channels}")
        weights = {k: getattr(self, k) for k in ("loss_cls_weight", "loss_pts_weight", "loss_dir_weight",
                                                  "loss_vddl_weight", "loss_seg_weight", "seg_pos_weight",
                                                  "loss_pv_seg_weight", "pv_seg_pos_weight",
                                                  "loss_depth_weight")}
        negative = sorted(k for k, v in weights.items() if v < 0)
        if negative:
            raise ValueError(f"loss weights must be >= 0: {negative}")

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
        """Decoder stacks built (one per MPN output in training structure; 1 without MPN)."""
        return len(self.mpn_out_channels) + 1 if self.use_mpn else 1

    @property
    def final_decoder_index(self) -> int:
        """The stack official inference decodes: the compressed map's decoder (0 without MPN)."""
        return 0 if (self.mpn_test_mode or not self.use_mpn) else len(self.mpn_out_channels)

    @property
    def num_vec_total(self) -> int:
        """Instance queries of the training structure: one-to-one + one-to-many."""
        return self.num_vec + self.num_vec_one2many

    @property
    def aux_seg(self) -> bool:
        return self.aux_bev_seg or self.aux_pv_seg

    @property
    def family(self) -> str:
        """``"maptrv2"`` (decoupled decoder layers) or ``"admap"`` (IIA layers)."""
        return "maptrv2" if self.decoder_layer == "decoupled" else "admap"

    def replace(self, **changes) -> ADMapConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> ADMapConfig:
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
        name=name, modality=modality, camera_names=AV2_CAMERAS, image_pad_rgb=AV2_PAD_RGB,
        source_image_size=(2048, 2048), image_scale=0.3, image_size=padded_size((2048, 2048), 0.3),
        pc_range=(-30.0, -15.0, -10.0, 30.0, 15.0, 10.0),
        lidar_range=(-30.0, -15.0, -5.0, 30.0, 15.0, 3.0), lidar_in_channels=4,
        sparse_shape=(400, 200, 41), bev_h=100, bev_w=200, mpn_test_mode=True,
        post_center_range=(-35.0, -20.0, -35.0, -20.0, 35.0, 20.0, 35.0, 20.0))


# Test-sized models: a quarter-width ResNet-18 (mmdet's ``base_channels=16``) keeps every
# tiny inference, export check and training step cheap on 2 CPU cores.
_TINY = dict(
    source_image_size=(900, 1600), image_scale=0.16, image_size=padded_size((900, 1600), 0.16), resnet_depth=18,
    resnet_base_channels=16,
    embed_dims=32, ffn_dims=64, num_decoder_layers=2, num_vec=10, num_pts=20,
    lss_voxel_size=(0.5, 0.5, 20.0), bev_h=60, bev_w=30,
    lidar_voxel_size=(0.5, 0.5, 0.2), sparse_shape=(60, 120, 41),
    max_voxels=(4000, 6000), sparse_base_channels=8, sparse_output_channels=16,
    sparse_encoder_channels=((8, 8, 16), (16, 16, 16), (16, 16, 16), (16, 16)),
    mpn_out_channels=(32, 64), mpn_layer_nums=(1, 1), max_num=10,
)

# The shipped demo model: tiny_fusion with 30 queries and a finer lidar path (0.3 m voxels, one
# stride-2 stage: the lidar BEV has 0.6 m cells, where tiny_fusion's has 4 m); 1.4 M parameters,
# trainable on 2 CPU cores and small enough (6 MB) to ship in the package.
_DEMO = dict(_TINY, num_vec=30, max_num=50, num_heads=4, dropout=0.0,
             lidar_voxel_size=(0.3, 0.3, 0.2), sparse_shape=(100, 200, 41), max_voxels=(16000, 20000),
             sparse_encoder_channels=((8, 8, 16), (16, 16)), sparse_encoder_paddings=((0, 0, 1), (0, 0)))

# MapTRv2 (hustvl/MapTR, branch maptrv2): camera-only, one stack of decoupled layers on the
# LSS BEV, 300 one-to-many queries (k = 6), BEV + PV segmentation heads, DepthNet without
# DCN (ASPP mid 96), no VDDL. Depth supervision where the train pipeline collects gt_depth
# (nuScenes); the Argoverse2-3D configs predict (x, y, z) points and have no depth loss.
_MAPTRV2 = dict(modality="camera", decoder_layer="decoupled", use_mpn=False, num_vec_one2many=300,
                k_one2many=6, aux_bev_seg=True, aux_pv_seg=True, depthnet_dcn=False,
                aspp_mid_channels=96, loss_vddl_weight=0.0)


def _maptrv2(name: str, dataset: str, centerline: bool) -> ADMapConfig:
    fields = dict(_MAPTRV2, name=name)
    if centerline:
        fields.update(class_names=MAP_CLASSES_CENTERLINE, num_vec=70)
    if dataset == "nuscenes":
        fields.update(use_depth_loss=True)
    else:
        fields.update(camera_names=AV2_CAMERAS, image_pad_rgb=AV2_PAD_RGB, source_image_size=(2048, 2048),
                      image_scale=0.3, image_size=padded_size((2048, 2048), 0.3),
                      pc_range=(-30.0, -15.0, -5.0, 30.0, 15.0, 3.0), lss_voxel_size=(0.15, 0.15, 8.0),
                      bev_h=100, bev_w=200, code_size=3,
                      post_center_range=(-35.0, -20.0, -35.0, -20.0, 35.0, 20.0, 35.0, 20.0))
    return ADMapConfig(**fields)


# ADMapv2: a published ADMap model (nuScenes / Argoverse2, fusion / camera-only) plus
# MapTRv2's auxiliary training parts (BEV segmentation on every MPN output, PV segmentation,
# depth supervision, one-to-many queries). No config was published; the paper states k = 3.
# The one-to-many group has k x num_vec = 150 queries (MapTRv2's 300 = 6 x 50 rule), the
# other aux settings are the ADMap configs' own (loss_seg 4.0 / 1.0, loss_pv_seg 1.0 / 2.0,
# depth 3.0). Depth supervision on Argoverse2 too: ADMap's AV2 train pipelines collect
# gt_depth (and its head runs the one-to-many loss only with the depth loss on). The AV2
# models keep ADMap's 2-D points (MapTRv2's AV2 configs are the 3-D ones).
_ADMAPV2 = dict(num_vec_one2many=150, k_one2many=3, aux_bev_seg=True, aux_pv_seg=True,
                use_depth_loss=True)

# tiny versions with every auxiliary part on (one2many = k x num_vec as above)
_TINY_MAPTRV2 = dict(_TINY, **dict(_MAPTRV2, num_vec_one2many=60, aspp_mid_channels=12,
                                   use_depth_loss=True))
_TINY_ADMAPV2 = dict(_TINY, **dict(_ADMAPV2, num_vec_one2many=30))

PRESETS: dict[str, ADMapConfig] = {
    "nuscenes_fusion": _nuscenes("nuscenes_fusion", "fusion", mpn_test_mode=False),
    "nuscenes_camera": _nuscenes("nuscenes_camera", "camera", mpn_test_mode=True),
    "av2_fusion": _av2("av2_fusion", "fusion"),
    "av2_camera": _av2("av2_camera", "camera"),
    "maptrv2_nuscenes": _maptrv2("maptrv2_nuscenes", "nuscenes", centerline=False),
    "maptrv2_nuscenes_centerline": _maptrv2("maptrv2_nuscenes_centerline", "nuscenes", centerline=True),
    "maptrv2_av2_3d": _maptrv2("maptrv2_av2_3d", "av2", centerline=False),
    "maptrv2_av2_3d_centerline": _maptrv2("maptrv2_av2_3d_centerline", "av2", centerline=True),
    "admapv2_nuscenes_fusion": _nuscenes("admapv2_nuscenes_fusion", "fusion",
                                         mpn_test_mode=False).replace(**_ADMAPV2),
    "admapv2_nuscenes_camera": _nuscenes("admapv2_nuscenes_camera", "camera",
                                         mpn_test_mode=True).replace(**_ADMAPV2),
    "admapv2_av2_fusion": _av2("admapv2_av2_fusion", "fusion").replace(**_ADMAPV2),
    "admapv2_av2_camera": _av2("admapv2_av2_camera", "camera").replace(**_ADMAPV2),
    "tiny_fusion": ADMapConfig(name="tiny_fusion", modality="fusion", **_TINY),
    "tiny_camera": ADMapConfig(name="tiny_camera", modality="camera", **_TINY),
    "tiny_maptrv2": ADMapConfig(name="tiny_maptrv2", **_TINY_MAPTRV2),
    "tiny_admapv2": ADMapConfig(name="tiny_admapv2", modality="fusion", **_TINY_ADMAPV2),
    "demo_fusion": ADMapConfig(name="demo_fusion", modality="fusion", **_DEMO),
}

