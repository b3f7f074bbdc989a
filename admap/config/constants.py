"""Names and statistics shared by the model, its data path and its deploy artifacts."""

NUSCENES_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT",
                    "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
AV2_CAMERAS = ("ring_front_center", "ring_front_right", "ring_front_left",
               "ring_rear_right", "ring_rear_left", "ring_side_right", "ring_side_left")
# the official AV2 loader pads each ring image with mmcv.impad(pad_val=128) on the BGR image:
# OpenCV paints the scalar 128 as blue, i.e. RGB (0, 0, 128) (admap.data.av2)
AV2_PAD_RGB = (0, 0, 128)
MAP_CLASSES = ("divider", "ped_crossing", "boundary")
# MapTRv2's "_w_centerline" configs add a fourth class
MAP_CLASSES_CENTERLINE = (*MAP_CLASSES, "centerline")
IMAGENET_MEAN = (123.675, 116.28, 103.53)
IMAGENET_STD = (58.395, 57.12, 57.375)
# deploy inputs in call order; camera-only models take all but ``points``
INPUT_NAMES = ("img", "camera2ego", "camera_intrinsics", "img_aug_matrix", "lidar2ego", "points")
OUTPUT_NAMES = ("scores", "labels", "pts", "cls_logits", "pts_norm")
# the exported graph's smallest point count (its dynamic dimension starts at 2)
MIN_DEPLOY_POINTS = 2


def deploy_input_names(fusion: bool) -> tuple[str, ...]:
    return INPUT_NAMES if fusion else INPUT_NAMES[:-1]
