"""Config texts in the research code's syntax, written for these tests.

``config_text(dataset, modality, **edits)`` renders a config with the same variables,
arithmetic and ``dict(...)`` nesting as the published ADMap files; ``edits`` change the
model the way users edit copies (backbone depth, layer count, image scale, BEV size, range).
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
        loss_dir=dict(type='PtsDirCosLoss', loss_weight=0.005)))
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
    test_mode = nus and modality == "camera" or not nus
    return _TEMPLATE.format(
        pc_range=pc, lidar_range=lidar_range, bev_h=bev_h, bev_w=bev_w,
        modality="fusion" if modality == "fusion" else "vision",
        lidar_block=lidar if modality == "fusion" else "", depth=depth,
        fpn_in=512 if depth in (18, 34) else 2048, num_cams=6 if nus else 7, num_layers=num_layers,
        test_mode=",\n            test_mode=True" if test_mode else "", post_center_range=pcr,
        vddl=vddl, dataset_type="MYNuScenesDataset" if nus else "CustomAV2OfflineLocalMapDataset",
        scale=scale if scale is not None else (0.5 if nus else 0.3)) + extra
