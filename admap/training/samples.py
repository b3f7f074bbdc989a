"""Prepared training frames: model inputs, targets, GT and auxiliary GT, cached on disk.

Rendering a synthetic frame is slow next to a training step, so each frame is prepared once:
deploy inputs (:func:`admap.deploy.frame_inputs`) with the lidar points reduced to those the
hard voxelizer keeps (exactly the same voxels, so the same model outputs) plus its targets
and, for configs with MapTRv2's auxiliary parts, their GT (:func:`admap.training.aux_gt.aux_gt`),
cached on disk under a key of the settings they depend on, and in memory.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from admap.config.presets import ADMapConfig
from admap.data.frame import MapElement
from admap.training.aux_gt import AUX_VERSION, aux_gt, aux_keys
from admap.training.targets import MapTargets, build_targets

CACHE_VERSION = 1
DEFAULT_CACHE = Path.home() / ".cache" / "admap" / "synthetic"


@dataclass
class Sample:
    """One prepared frame: model inputs (torch, batch 1), training targets, GT for evaluation,
    and the auxiliary GT the config's losses need (batch 1; :func:`aux_gt`): ``bev_seg``
    (1, S, bev_h, bev_w), ``pv_seg`` (1, N, S, fh, fw), ``depth`` (1, N, fh, fw) bins."""

    frame_id: str
    inputs: dict[str, Tensor]
    targets: MapTargets
    gt: list[MapElement]
    aux: dict[str, Tensor] = field(default_factory=dict)


# npz array name of each auxiliary GT
AUX_ARRAYS = {"bev_seg": "aux_bev_seg", "pv_seg": "aux_pv_seg", "depth": "aux_depth"}


def voxel_kept_points(points: np.ndarray, cfg: ADMapConfig) -> np.ndarray:
    """The points hard voxelization keeps (at the larger of the train/test voxel caps), in an
    order that voxelizes to the same voxels, so the lidar branch sees identical input."""
    from admap.modeling.lidar.voxelize import hard_voxelize

    voxels, _, num = hard_voxelize(torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
                                   cfg.lidar_voxel_size, cfg.lidar_range, cfg.max_points_per_voxel,
                                   max(cfg.max_voxels))
    used = torch.arange(voxels.shape[1])[None] < num[:, None]
    return voxels[used].numpy()


def _cache_key(cfg: ADMapConfig) -> str:
    spec = dict(v=CACHE_VERSION, cams=cfg.camera_names, size=cfg.image_size, scale=cfg.image_scale,
                mean=cfg.img_mean, std=cfg.img_std, fusion=cfg.fusion, lr=cfg.lidar_range,
                lv=cfg.lidar_voxel_size, mp=cfg.max_points_per_voxel, mv=max(cfg.max_voxels))
    keys = aux_keys(cfg)
    if keys:   # frames with auxiliary GT get their own folder (configs without keep theirs)
        spec["aux"] = dict(keys=keys, classes=cfg.class_names, pc=cfg.pc_range, bev=(cfg.bev_h, cfg.bev_w),
                           seg=cfg.seg_classes, stride=cfg.feat_down_sample, db=cfg.dbound,
                           src=cfg.source_image_size, v=AUX_VERSION)
    return hashlib.sha1(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]


def _prepare_arrays(cfg: ADMapConfig, seed: int, index: int, layout: str | None) -> dict[str, np.ndarray]:
    from admap.data.synthetic import generate_frame
    from admap.deploy.frame_inputs import frame_inputs

    frame = generate_frame(seed, index, layout)
    arrays = frame_inputs(frame, cfg, validate=False).arrays
    classes = {c: i for i, c in enumerate(cfg.class_names)}
    gt = [e for e in frame.gt or [] if e.cls in classes]
    # auxiliary GT from the full cloud, before the voxel reduction
    for k, v in aux_gt(cfg, arrays, gt, frame.points).items():
        arrays[AUX_ARRAYS[k]] = v
    arrays["points"] = voxel_kept_points(arrays["points"], cfg) if cfg.fusion else \
        np.zeros((0, frame.points.shape[1]), np.float32)
    arrays["gt_cls"] = np.array([classes[e.cls] for e in gt], dtype=np.int64)
    arrays["gt_offsets"] = np.cumsum([0] + [len(e.points) for e in gt]).astype(np.int64)
    arrays["gt_points"] = (np.concatenate([e.points for e in gt]) if gt else np.zeros((0, 2))).astype(np.float64)
    arrays["frame_id"] = np.array(frame.frame_id)
    return arrays


def _sample_from_arrays(arrays: dict, cfg: ADMapConfig) -> Sample:
    off = arrays["gt_offsets"]
    gt = [MapElement(cfg.class_names[int(c)], arrays["gt_points"][off[i]:off[i + 1]])
          for i, c in enumerate(arrays["gt_cls"])]
    inputs = {k: torch.from_numpy(np.ascontiguousarray(arrays[k]))
              for k in ("img", "camera2ego", "camera_intrinsics", "img_aug_matrix", "lidar2ego", "points")}
    aux = {k: torch.from_numpy(np.ascontiguousarray(arrays[AUX_ARRAYS[k]]))[None] for k in aux_keys(cfg)}
    return Sample(str(arrays["frame_id"]), inputs, build_targets(gt, cfg.class_names, cfg.pc_range, cfg.num_pts), gt,
                  aux)


def load_samples(cfg: ADMapConfig, seed: int, indices: Sequence[int], cache_dir: Path | None = DEFAULT_CACHE,
                 layout: str | None = None, progress: bool = True, desc: str = "frames") -> list[Sample]:
    """Prepared synthetic frames ``(seed, index)``, read from / written to ``cache_dir``."""
    from tqdm import tqdm

    folder = None
    if cache_dir is not None:
        folder = Path(cache_dir) / _cache_key(cfg)
        folder.mkdir(parents=True, exist_ok=True)
    out = []
    for index in tqdm(list(indices), desc=desc, disable=not progress, leave=False):
        path = folder / f"{seed}_{index}_{layout or 'any'}.npz" if folder else None
        arrays = None
        if path is not None and path.exists():
            try:
                with np.load(path, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
            except (OSError, ValueError):
                arrays = None
            if arrays is not None and any(AUX_ARRAYS[k] not in arrays for k in aux_keys(cfg)):
                arrays = None   # prepared without the auxiliary GT this config needs
        if arrays is None:
            arrays = _prepare_arrays(cfg, seed, index, layout)
            if path is not None:
                tmp = path.with_name(path.stem + ".tmp.npz")
                np.savez(tmp, **arrays)
                tmp.replace(path)
        out.append(_sample_from_arrays(arrays, cfg))
    return out


def augment_inputs(inputs: dict[str, Tensor], gen: torch.Generator) -> dict[str, Tensor]:
    """Photometric jitter per camera (contrast, brightness on normalised images) and lidar
    point dropout (10 %) with intensity jitter; geometry is untouched, so targets stay valid."""
    out = dict(inputs)
    img = inputs["img"]
    n = img.shape[1]
    contrast = 0.8 + 0.4 * torch.rand((1, n, 1, 1, 1), generator=gen)
    bright = 0.3 * (torch.rand((1, n, 1, 1, 1), generator=gen) - 0.5)
    out["img"] = img * contrast + bright
    pts = inputs["points"]
    if len(pts):
        keep = torch.rand(len(pts), generator=gen) > 0.1
        pts = pts[keep].clone()
        pts[:, 3] *= 0.9 + 0.2 * torch.rand(len(pts), generator=gen)
        out["points"] = pts
    return out
