"""Auxiliary GT of one frame for MapTRv2's training parts: BEV / PV segmentation masks and depth bins.

Built from the map GT, the calibration and the full lidar cloud (:mod:`admap.training.aux_targets`
holds the geometry); only for the parts a config turns on (``aux_bev_seg``, ``aux_pv_seg``,
``use_depth_loss``).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from admap.config.presets import ADMapConfig
from admap.data.frame import MapElement

AUX_VERSION = 1   # of the auxiliary GT arrays (part of the cache key of configs that use them)


def aux_keys(cfg: ADMapConfig) -> tuple[str, ...]:
    """The auxiliary GT the config's losses need (``bev_seg``, ``pv_seg``, ``depth``)."""
    return tuple(k for k, on in (("bev_seg", cfg.aux_bev_seg), ("pv_seg", cfg.aux_pv_seg),
                                 ("depth", cfg.use_depth_loss)) if on)


def aux_gt(cfg: ADMapConfig, arrays: dict, gt: Sequence[MapElement], points: np.ndarray) -> dict[str, np.ndarray]:
    """Auxiliary GT of one frame (no batch axis), for the parts ``cfg`` turns on.

    ``arrays``: the deploy inputs (calibration, batch 1); ``gt``: the map elements (lidar
    frame); ``points``: the FULL lidar cloud (M, >=3), lidar frame, not the voxel-reduced one.
    BEV mask on the (bev_h, bev_w) grid over ``pc_range``; PV mask at the stride
    ``feat_down_sample`` with the lines at ground height (z = -lidar height above ground, the
    lidar2ego z translation; nuScenes' official value is -1.6); depth bins from all points,
    accepted on the resized image (not the padding).
    """
    from admap.data.preprocess import lidar2img
    from admap.training import aux_targets as at

    keys = aux_keys(cfg)
    out: dict[str, np.ndarray] = {}
    if not keys:
        return out
    l2i = lidar2img(arrays)[0]
    if "bev_seg" in keys:
        out["bev_seg"] = at.bev_seg_mask(gt, cfg.pc_range, (cfg.bev_h, cfg.bev_w), cfg.seg_classes,
                                         class_names=cfg.class_names).numpy()
    if "pv_seg" in keys:
        z = -float(np.asarray(arrays["lidar2ego"])[0][2, 3])
        out["pv_seg"] = at.pv_seg_mask(gt, l2i, cfg.image_size, cfg.feat_down_sample, z=z,
                                       num_seg_classes=cfg.seg_classes, class_names=cfg.class_names).numpy()
    if "depth" in keys:
        resized = tuple(int(s * cfg.image_scale) for s in cfg.source_image_size)
        out["depth"] = at.depth_targets(np.asarray(points)[:, :3], l2i, cfg.image_size, cfg.dbound,
                                        cfg.feat_down_sample, valid_hw=resized).numpy()
    return out
