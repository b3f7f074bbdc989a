"""Config texts in the research code's syntax, written for these tests.

``config_text(dataset, modality, **edits)`` renders a config with the same variables,
arithmetic and ``dict(...)`` nesting as the published ADMap files; ``edits`` change the
model the way users edit copies (backbone depth, layer count, image scale, BEV size, range).
``maptrv2_config_text(dataset, centerline)`` renders the four published MapTRv2 configs
(hustvl/MapTR, branch maptrv2) the same way, and ``admapv2_config_text(dataset, modality)``
an ADMap config with the auxiliary switches on (our ADMapv2 choice; not published).
"""
from __future__ import annotations

_TEMPLATE = '''_base_ = [
    './datasets/custom_nus-3d.py',
    './_base_/default_runtime.py'
]
import os  # configs sometimes import things; the parser must not run them
point_cloud_range = {pc_range}
lidar_point_cloud_range = {lidar_range}
voxel_size = [0.15, 0.15, 0.2]
dbound=[1.0, 35.0, 0.5]
img_norm_cfg = dict(
    mean=[123.675, 116.28, 103.53], std=[58.395, 57.12, 57.375], to_rgb=True)
map_classes = ['divider', 'ped_crossing','boundary']
fixed_ptsnum_per_gt_line = 20
fixed_ptsnum_per_pred_line = 20
num_vec_one2one = 50
num_vec_one2many = 0
num_map_classes = len(map_classes)
use_fast_perception_neck = True
_dim_ = 256
_pos_dim_ = _dim_//2
_ffn_dim_ = _dim_*2
_num_levels_ = 1
bev_h_ = {bev_h}
bev_w_ = {bev_w}
aux_seg_cfg = dict(use_aux_seg=False, bev_seg=True, pv_seg=True, seg_classes=1,
                   feat_down_sample=32, pv_thickness=1)
z_cfg = dict(pred_z_flag=False, gt_z_flag=False)
model = dict(
    type='MapTR',
    use_grid_mask=True,
    use_depth_loss=False,
    video_test_mode=False,
    modality='{modality}',
    {lidar_block}
    pretrained=dict(img='ckpts/resnet50-19c8e357.pth'),
    img_backbone=dict(type='ResNet', depth={depth}, num_stages=4, out_indices=(3,),
        frozen_stages=1, norm_cfg=dict(type='BN', requires_grad=False), norm_eval=True,
        style='pytorch'),
    img_neck=dict(type='FPN', in_channels=[{fpn_in}], out_channels=_dim_, start_level=0,
        add_extra_convs='on_output', num_outs=_num_levels_, relu_before_extra_convs=True),
    pts_bbox_head=dict(
        type='MapTRHead', bev_h=bev_h_, bev_w=bev_w_, num_query=900,
        num_vec_one2one=num_vec_one2one, num_vec_one2many=num_vec_one2many, k_one2many=2,
        num_pts_per_vec=fixed_ptsnum_per_pred_line, num_pts_per_gt_vec=fixed_ptsnum_per_gt_line,
        dir_interval=1, use_fast_perception_neck=use_fast_perception_neck,
        query_embed_type='instance_pts', transform_method='minmax', gt_shift_pts_pattern='v2',
        num_classes=num_map_classes, in_channels=_dim_, sync_cls_avg_factor=True,
        with_box_refine=True, as_two_stage=False, code_size=2, code_weights=[1.0, 1.0, 1.0, 1.0],
        aux_seg=aux_seg_cfg,
        transformer=dict(
            type='MapTRPerceptionTransformer', rotate_prev_bev=True, z_cfg=z_cfg,
            use_fast_perception_neck=use_fast_perception_neck, use_shift=True, use_can_bus=True,
            num_cams={num_cams}, embed_dims=_dim_, modality='{modality}',
            fuser=dict(type='ConvFuser', in_channels=[_dim_, 256], out_channels=_dim_),
            encoder=dict(type='LSSTransform', in_channels=_dim_, out_channels=_dim_,
                feat_down_sample=32, pc_range=point_cloud_range, voxel_size=[0.15, 0.15, 20],
                dbound=dbound, downsample=2),
            decoder=dict(type='MapTRDecoder', num_layers={num_layers}, return_intermediate=True,
                transformerlayers=dict(type='CustomDetrTransformerDecoderLayer',
                    attn_cfgs=[
                        dict(type='MultiheadAttention', embed_dims=_dim_, num_heads=8, dropout=0.1),
                        dict(type='CustomMSDeformableAttention', embed_dims=_dim_, num_levels=1),
                        dict(type='CustomInstanceSelfAttention', embed_dims=_dim_, num_heads=8,
                             num_instance=num_vec_one2one + num_vec_one2many, dropout=0.1),
                    ],
                    feedforward_channels=_ffn_dim_, ffn_dropout=0.1,
                    operation_order=('self_attn', 'norm', 'cross_attn', 'norm', 'self_attn', 'norm',
                                     'ffn', 'norm')))),
        backbone=dict(type='SECOND', in_channels=256, out_channels=[128, 256], layer_nums=[5, 5],
            layer_strides=[1, 2], norm_cfg=dict(type='BN', eps=0.001, momentum=0.01),
            conv_cfg=dict(type='Conv2d', bias=False)),
        neck=dict(type='FastPN', in_channels=256, out_channels=[256, 512], layer_nums=[5, 5],
            layer_strides=[1, 2], norm_cfg=dict(type='BN', eps=0.001, momentum=0.01),
            conv_cfg=dict(type='Conv2d', bias=False){test_mode}),
        bbox_coder=dict(type='MapTRNMSFreeCoder', post_center_range={post_center_range},
            pc_range=point_cloud_range, max_num=50, voxel_size=[0.15, 0.15, 20],
            num_classes=num_map_classes),
        positional_encoding=dict(type='LearnedPositionalEncoding', num_feats=_pos_dim_,
            row_num_embed=bev_h_, col_num_embed=bev_w_),
        loss_cls=dict(type='FocalLoss', use_sigmoid=True, gamma=2.0, alpha=0.25, loss_weight=2.0),
        loss_bbox=dict(type='L1Loss', loss_weight=0.0),
        loss_iou=dict(type='GIoULoss', loss_weight=0.0),
        loss_pts=dict(type='PtsL1Loss', loss_weight=5.0),
        loss_diff_pts=dict(type='DiffPtsL1Loss', loss_weight={vddl}),
        loss_dir=dict(type='PtsDirCosLoss', loss_weight=0.005),
        loss_seg=dict(type='SimpleLoss', pos_weight=4.0, loss_weight=1.0),
        loss_pv_seg=dict(type='SimpleLoss', pos_weight=1.0, loss_weight=2.0)))
dataset_type = '{dataset_type}'
test_pipeline = [
    dict(type='LoadMultiViewImageFromFiles', to_float32=True),
    dict(type='NormalizeMultiviewImage', **img_norm_cfg),
    dict(type='MultiScaleFlipAug3D', img_scale=(1600, 900), pts_scale_ratio=1, flip=False,
        transforms=[
            dict(type='RandomScaleImageMultiViewImage', scales=[{scale}]),
            dict(type='PadMultiViewImage', size_divisor=32),
            dict(type='CustomCollect3D', keys=['img', 'points'])])
]
work_dir = os.path.join('work_dirs', 'ADMap')
'''

_LIDAR = '''lidar_encoder=dict(
        voxelize=dict(max_num_points=10, point_cloud_range=lidar_point_cloud_range,
                      voxel_size=voxel_size, max_voxels=[90000, 120000]),
        backbone=dict(type='SparseEncoder', in_channels={lidar_in}, sparse_shape={sparse_shape},
            output_channels=128, order=('conv', 'norm', 'act'),
            encoder_channels=((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128)),
            encoder_paddings=([0, 0, 1], [0, 0, 1], [0, 0, [1, 1, 0]], [0, 0]),
            block_type='basicblock')),'''

PUBLISHED = {
    "nuscenes_fusion": ("nuscenes", "fusion"), "nuscenes_camera": ("nuscenes", "camera"),
    "av2_fusion": ("av2", "fusion"), "av2_camera": ("av2", "camera"),
}


def config_text(dataset: str, modality: str, *, depth: int = 50, num_layers: int = 6,
                scale: float | None = None, bev: tuple[int, int] | None = None,
                pc_range: list | None = None, vddl: float = 1.0, extra: str = "") -> str:
    nus = dataset == "nuscenes"
    pc = pc_range or ([-15.0, -30.0, -10.0, 15.0, 30.0, 10.0] if nus else [-30.0, -15.0, -10.0, 30.0, 15.0, 10.0])
    lidar_range = [pc[0], pc[1], -5.0, pc[3], pc[4], 3.0]
    nx, ny = round((pc[3] - pc[0]) / 0.15), round((pc[4] - pc[1]) / 0.15)
    bev_h, bev_w = bev or (ny // 2, nx // 2)
    pcr = [-20, -35, -20, -35, 20, 35, 20, 35] if nus else [-35, -20, -35, -20, 35, 20, 35, 20]
    lidar = _LIDAR.format(lidar_in=5 if nus else 4, sparse_shape=[nx, ny, 41])
    test_mode = (nus and modality == "camera") or not nus
    return _TEMPLATE.format(
        pc_range=pc, lidar_range=lidar_range, bev_h=bev_h, bev_w=bev_w,
        modality="fusion" if modality == "fusion" else "vision",
        lidar_block=lidar if modality == "fusion" else "", depth=depth,
        fpn_in=512 if depth in (18, 34) else 2048, num_cams=6 if nus else 7, num_layers=num_layers,
        test_mode=",\n            test_mode=True" if test_mode else "", post_center_range=pcr,
        vddl=vddl, dataset_type="MYNuScenesDataset" if nus else "CustomAV2OfflineLocalMapDataset",
        scale=scale if scale is not None else (0.5 if nus else 0.3)) + extra


_MAPTRV2_TEMPLATE = '''_base_ = [
    '../datasets/custom_nus-3d.py',
    '../_base_/default_runtime.py'
]
plugin = True
plugin_dir = 'projects/mmdet3d_plugin/'
point_cloud_range = {pc_range}
voxel_size = {voxel_size}
dbound=[1.0, 35.0, 0.5]
grid_config = {{
    'x': [-30.0, -30.0, 0.15],
    'y': [-15.0, -15.0, 0.15],
    'z': [-10, 10, 20],
    'depth': [1.0, 35.0, 0.5],
}}
img_norm_cfg = dict(
    mean=[123.675, 116.28, 103.53], std=[58.395, 57.12, 57.375], to_rgb=True)
class_names = [
    'car', 'truck', 'construction_vehicle', 'bus', 'trailer', 'barrier',
    'motorcycle', 'bicycle', 'pedestrian', 'traffic_cone'
]
map_classes = {map_classes}
num_vec={num_vec}
fixed_ptsnum_per_gt_line = 20
fixed_ptsnum_per_pred_line = 20
eval_use_same_gt_sample_num_flag=True
num_map_classes = len(map_classes)
input_modality = dict(
    use_lidar=False, use_camera=True, use_radar=False, use_map=False, use_external=True)
_dim_ = 256
_pos_dim_ = _dim_//2
_ffn_dim_ = _dim_*2
_num_levels_ = 1
bev_h_ = {bev_h}
bev_w_ = {bev_w}
queue_length = 1
aux_seg_cfg = dict(
    use_aux_seg=True,
    bev_seg=True,
    pv_seg=True,
    seg_classes=1,
    feat_down_sample=32,
    pv_thickness=1,
)
{z_cfg_block}
model = dict(
    type='MapTRv2',
    use_grid_mask=True,
    video_test_mode=False,
    pretrained=dict(img='ckpts/resnet50-19c8e357.pth'),
    img_backbone=dict(
        type='ResNet', depth=50, num_stages=4, out_indices=(3,), frozen_stages=1,
        norm_cfg=dict(type='BN', requires_grad=False), norm_eval=True, style='pytorch'),
    img_neck=dict(
        type='FPN', in_channels=[2048], out_channels=_dim_, start_level=0,
        add_extra_convs='on_output', num_outs=_num_levels_, relu_before_extra_convs=True),
    pts_bbox_head=dict(
        type='MapTRv2Head',
        bev_h=bev_h_,
        bev_w=bev_w_,
        num_query=900,
        num_vec_one2one=num_vec,
        num_vec_one2many=300,
        k_one2many=6,
        num_pts_per_vec=fixed_ptsnum_per_pred_line,
        num_pts_per_gt_vec=fixed_ptsnum_per_gt_line,
        dir_interval=1,
        query_embed_type='instance_pts',
        transform_method='minmax',
        gt_shift_pts_pattern='v2',
        num_classes=num_map_classes,
        in_channels=_dim_,
        sync_cls_avg_factor=True,
        with_box_refine=True,
        as_two_stage=False,
        code_size={code_size},
        code_weights=[1.0, 1.0, 1.0, 1.0],
        aux_seg=aux_seg_cfg,
        {head_z_cfg}
        transformer=dict(
            type='MapTRPerceptionTransformer',
            {num_cams}
            {transformer_z_cfg}
            rotate_prev_bev=True,
            use_shift=True,
            use_can_bus=True,
            embed_dims=_dim_,
            encoder=dict(
                type='LSSTransform',
                in_channels=_dim_,
                out_channels=_dim_,
                feat_down_sample=32,
                pc_range=point_cloud_range,
                voxel_size=voxel_size,
                dbound=dbound,
                downsample=2,
                loss_depth_weight=3.0,
                depthnet_cfg=dict(use_dcn=False, with_cp=False, aspp_mid_channels=96),
                grid_config=grid_config,),
            decoder=dict(
                type='MapTRDecoder',
                num_layers=6,
                return_intermediate=True,
                transformerlayers=dict(
                    type='DecoupledDetrTransformerDecoderLayer',
                    num_vec=num_vec,
                    num_pts_per_vec=fixed_ptsnum_per_pred_line,
                    attn_cfgs=[
                        dict(type='MultiheadAttention', embed_dims=_dim_, num_heads=8, dropout=0.1),
                        dict(type='MultiheadAttention', embed_dims=_dim_, num_heads=8, dropout=0.1),
                        dict(type='CustomMSDeformableAttention', embed_dims=_dim_, num_levels=1),
                    ],
                    feedforward_channels=_ffn_dim_,
                    ffn_dropout=0.1,
                    operation_order=('self_attn', 'norm', 'self_attn', 'norm', 'cross_attn', 'norm',
                                     'ffn', 'norm')))),
        bbox_coder=dict(
            type='MapTRNMSFreeCoder',
            {coder_z_cfg}
            post_center_range={post_center_range},
            pc_range=point_cloud_range,
            max_num=50,
            voxel_size=voxel_size,
            num_classes=num_map_classes),
        positional_encoding=dict(
            type='LearnedPositionalEncoding', num_feats=_pos_dim_, row_num_embed=bev_h_,
            col_num_embed=bev_w_),
        loss_cls=dict(type='FocalLoss', use_sigmoid=True, gamma=2.0, alpha=0.25, loss_weight=2.0),
        loss_bbox=dict(type='L1Loss', loss_weight=0.0),
        loss_iou=dict(type='GIoULoss', loss_weight=0.0),
        loss_pts=dict(type='PtsL1Loss', loss_weight=5.0),
        loss_dir=dict(type='PtsDirCosLoss', loss_weight=0.005),
        loss_seg=dict(type='SimpleLoss', pos_weight=4.0, loss_weight=1.0),
        loss_pv_seg=dict(type='SimpleLoss', pos_weight=1.0, loss_weight=2.0),),
    train_cfg=dict(pts=dict(
        grid_size=[512, 512, 1],
        voxel_size=voxel_size,
        point_cloud_range=point_cloud_range,
        out_size_factor=4,
        assigner=dict(
            type='MapTRAssigner',
            cls_cost=dict(type='FocalLossCost', weight=2.0),
            reg_cost=dict(type='BBoxL1Cost', weight=0.0, box_format='xywh'),
            iou_cost=dict(type='IoUCost', iou_mode='giou', weight=0.0),
            pts_cost=dict(type='OrderedPtsL1Cost', weight=5),
            pc_range=point_cloud_range))))
dataset_type = '{dataset_type}'
file_client_args = dict(backend='disk')
train_pipeline = {train_pipeline}
test_pipeline = [
    dict(type='{loader}', to_float32=True{padding}),
    dict(type='RandomScaleImageMultiViewImage', scales=[{scale}]),
    dict(type='NormalizeMultiviewImage', **img_norm_cfg),
    dict(
        type='MultiScaleFlipAug3D',
        img_scale={img_scale},
        pts_scale_ratio=1,
        flip=False,
        transforms=[
            dict(type='PadMultiViewImage', size_divisor=32),
            dict(type='DefaultFormatBundle3D', with_gt=False, with_label=False,
                 class_names=map_classes),
            dict(type='CustomCollect3D', keys=['img'])
        ])
]
total_epochs = {epochs}
'''

_NUS_TRAIN = '''[
    dict(type='LoadMultiViewImageFromFiles', to_float32=True),
    dict(type='RandomScaleImageMultiViewImage', scales=[0.5]),
    dict(type='PhotoMetricDistortionMultiViewImage'),
    dict(type='NormalizeMultiviewImage', **img_norm_cfg),
    dict(type='LoadPointsFromFile', coord_type='LIDAR', load_dim=5, use_dim=5,
         file_client_args=file_client_args),
    dict(type='CustomPointToMultiViewDepth', downsample=1, grid_config=grid_config),
    dict(type='PadMultiViewImageDepth', size_divisor=32),
    dict(type='DefaultFormatBundle3D', with_gt=False, with_label=False, class_names=map_classes),
    dict(type='CustomCollect3D', keys=['img', 'gt_depth'])
]'''

_AV2_TRAIN = '''[
    dict(type='CustomLoadMultiViewImageFromFiles', to_float32=True, padding=True),
    dict(type='RandomScaleImageMultiViewImage', scales=[0.3]),
    dict(type='PhotoMetricDistortionMultiViewImage'),
    dict(type='NormalizeMultiviewImage', **img_norm_cfg),
    dict(type='PadMultiViewImage', size_divisor=32),
    dict(type='DefaultFormatBundle3D', with_gt=False, with_label=False, class_names=map_classes),
    dict(type='CustomCollect3D', keys=['img'])
]'''

# preset name -> (dataset, centerline) of the published MapTRv2 configs
PUBLISHED_MAPTRV2 = {
    "maptrv2_nuscenes": ("nuscenes", False), "maptrv2_nuscenes_centerline": ("nuscenes", True),
    "maptrv2_av2_3d": ("av2", False), "maptrv2_av2_3d_centerline": ("av2", True),
}


def maptrv2_config_text(dataset: str, centerline: bool = False) -> str:
    """``maptrv2_nusc_r50_24ep[_w_centerline].py`` / ``maptrv2_av2_3d_r50_6ep[_w_centerline].py``."""
    nus = dataset == "nuscenes"
    classes = ['divider', 'ped_crossing', 'boundary'] + (['centerline'] if centerline else [])
    z = "z_cfg=z_cfg,"
    return _MAPTRV2_TEMPLATE.format(
        pc_range=[-15.0, -30.0, -10.0, 15.0, 30.0, 10.0] if nus else [-30.0, -15.0, -5.0, 30.0, 15.0, 3.0],
        voxel_size=[0.15, 0.15, 20.0] if nus else [0.15, 0.15, 8.0], map_classes=classes,
        num_vec=70 if centerline else 50, bev_h=200 if nus else 100, bev_w=100 if nus else 200,
        z_cfg_block="" if nus else "z_cfg = dict(\n    pred_z_flag=True,\n    gt_z_flag=True,\n)",
        code_size=2 if nus else 3, head_z_cfg="" if nus else z, transformer_z_cfg="" if nus else z,
        coder_z_cfg="" if nus else z, num_cams="" if nus else "num_cams=7,",
        post_center_range=[-20, -35, -20, -35, 20, 35, 20, 35] if nus else [-35, -20, -35, -20, 35, 20, 35, 20],
        dataset_type="CustomNuScenesOfflineLocalMapDataset" if nus else "CustomAV2OfflineLocalMapDataset",
        train_pipeline=_NUS_TRAIN if nus else _AV2_TRAIN,
        loader="LoadMultiViewImageFromFiles" if nus else "CustomLoadMultiViewImageFromFiles",
        padding="" if nus else ", padding=True", scale=0.5 if nus else 0.3,
        img_scale=(1600, 900) if nus else (2048, 2048), epochs=24 if nus else 6)


# the auxiliary switches of ADMap's own config turned on, ADMapv2's settings
ADMAPV2_EDITS = (("use_aux_seg=False", "use_aux_seg=True"),
                 ("num_vec_one2many = 0", "num_vec_one2many = 150"),
                 ("k_one2many=2", "k_one2many=3"),
                 ("use_depth_loss=False", "use_depth_loss=True"))


# preset name -> (dataset, modality) of the ADMap config each ADMapv2 preset extends
ADMAPV2 = {
    "admapv2_nuscenes_fusion": ("nuscenes", "fusion"), "admapv2_nuscenes_camera": ("nuscenes", "camera"),
    "admapv2_av2_fusion": ("av2", "fusion"), "admapv2_av2_camera": ("av2", "camera"),
}


def admapv2_config_text(dataset: str = "nuscenes", modality: str = "fusion", **edits) -> str:
    """An ADMap config (nuScenes fusion by default) with aux seg, 150 one-to-many queries
    (k = 3) and depth loss."""
    text = config_text(dataset, modality, **edits)
    for old, new in ADMAPV2_EDITS:
        assert old in text, old
        text = text.replace(old, new)
    return text
