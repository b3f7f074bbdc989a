"""Training losses of ADMap: focal classification, point L1, direction cosine, VDDL, and the
criterion that applies them to every decoder stack and layer."""
from admap.training.losses.criterion import COMPONENTS, MapCriterion, official_stack_weights
from admap.training.losses.focal import sigmoid_focal_loss
from admap.training.losses.points import cosine, direction_cosine_loss, points_l1_loss, segment_vectors
from admap.training.losses.vddl import VDDL_MODES, turning_weights, vddl_loss, vddl_official, vddl_point_terms

__all__ = [
           "COMPONENTS",
           "VDDL_MODES",
           "MapCriterion",
           "cosine",
           "direction_cosine_loss",
           "official_stack_weights",
           "points_l1_loss",
           "segment_vectors",
           "sigmoid_focal_loss",
           "turning_weights",
           "vddl_loss",
           "vddl_official",
           "vddl_point_terms",
]
from admap.training.losses.depth import DEPTH_LOSS_WEIGHT, depth_loss
from admap.training.losses.segmentation import (
           BEV_SEG_POS_WEIGHT,
           BEV_SEG_WEIGHT,
           PV_SEG_POS_WEIGHT,
           PV_SEG_WEIGHT,
           bev_seg_loss,
           pv_seg_loss,
           seg_loss,
)

__all__ += [
           "BEV_SEG_POS_WEIGHT",
           "BEV_SEG_WEIGHT",
           "DEPTH_LOSS_WEIGHT",
           "PV_SEG_POS_WEIGHT",
           "PV_SEG_WEIGHT",
           "bev_seg_loss",
           "depth_loss",
           "pv_seg_loss",
           "seg_loss",
]
