"""Ground truth of MapTRv2's auxiliary training parts: BEV / PV segmentation masks, depth bins
and the one-to-many GT. Pure functions of the GT, the calibration and the lidar cloud.

Behaviour follows the official MapTRv2 code (hustvl/MapTR, branch ``maptrv2``):
``VectorizedLocalMap.line_ego_to_mask`` / ``line_ego_to_pvmask`` / ``perspective`` in
``datasets/nuscenes_offlinemap_dataset.py``, ``CustomPointToMultiViewDepth`` in
``datasets/pipelines/loading.py`` (with ``PadMultiViewImageDepth`` in ``transform_3d.py``),
``LSSTransform.get_downsampled_gt_depth`` in ``maptr/modules/encoder.py`` and the
one-to-many repetition in ``MapTRv2.forward_pts_train`` (``maptr/detectors/maptrv2.py``).

Conventions
-----------
BEV grid (:func:`bev_seg_mask`): row r runs along lidar y, column c along lidar x, both
increasing with the coordinate, no flip: row 0 is the ``y_min`` edge of ``pc_range`` (the
rear on nuScenes), column 0 the ``x_min`` edge. A point (x, y) lands on::

    col = trunc(x * W / (x1 - x0) + W / 2 - cx * W / (x1 - x0)),  cx = (x0 + x1) / 2
    row = trunc(y * H / (y1 - y0) + H / 2 - cy * H / (y1 - y0)),  cy = (y0 + y1) / 2

which for the official symmetric ranges (cx = cy = 0) is exactly the official
``scale(canvas/patch)`` about (0, 0), shift by the canvas centre, ``np.int32`` cast. That is
the layout of our LSS BEV ``(B, C, ny, nx)`` (cell ``floor((y - y0) / dy)`` on row ``y``),
and the official LSS output after its ``permute(0, 1, 3, 2)``.

Image planes (:func:`pv_seg_mask`, :func:`depth_map`): ``lidar2img`` (N, 4, 4) maps lidar
points to *network-input* pixels (``img_aug @ K @ lidar2cam``, as
:func:`admap.data.preprocess.lidar2img`); u = column, v = row, depth = row 2.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import numpy as np
import torch
from torch import Tensor

from admap.config.constants import MAP_CLASSES
from admap.training.targets import MapTargets

__all__ = [
    "BEV_THICKNESS",
    "DEFAULT_DBOUND",
    "NUSCENES_PV_Z",
    "PV_NUM_SAMPLES",
    "PV_THICKNESS",
    "bev_pixels",
    "bev_seg_mask",
    "depth_bins",
    "depth_map",
    "depth_targets",
    "num_depth_bins",
    "project_points",
    "pv_seg_mask",
    "repeat_targets",
    "resample_line",
]

BEV_THICKNESS = 3
PV_THICKNESS = 1
PV_NUM_SAMPLES = 200
NUSCENES_PV_Z = -1.6
DEFAULT_DBOUND = (1.0, 35.0, 0.5)
PERSPECTIVE_EPS = 1e-7   # official ``perspective``: u = x / (depth + 1e-7)
# pixel coordinates are clipped to this before the int32 cast that cv2 needs (the official
# cast of a larger value is undefined; such values only come from points right at the
# camera plane)
_COORD_LIMIT = float(2 ** 30)


# ----------------------------------------------------------------------------- helpers

def _to_numpy(a, dtype=np.float64) -> np.ndarray:
    if isinstance(a, Tensor):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=dtype)


def _projections(lidar2img) -> np.ndarray:
    m = _to_numpy(lidar2img)
    if m.ndim == 4 and m.shape[0] == 1:
        m = m[0]
    if m.ndim != 3 or m.shape[1:] != (4, 4):
        raise ValueError(f"lidar2img must be (N, 4, 4) (or (1, N, 4, 4)), got shape {m.shape}")
    return m


def _hw(hw, name: str) -> tuple[int, int]:
    h, w = (int(v) for v in hw)
    if h < 1 or w < 1:
        raise ValueError(f"{name} must be positive (H, W), got {tuple(hw)}")
    return h, w


def _channels(elements, class_names: Sequence[str], num_seg_classes: int):
    """(channel, points) of the elements whose class is in ``class_names``."""
    index = {c: i for i, c in enumerate(class_names)}
    if num_seg_classes not in (1, len(class_names)):
        raise ValueError(f"num_seg_classes must be 1 (all classes in one channel) or "
                         f"{len(class_names)} (one per class), got {num_seg_classes}")
    out = []
    for e in elements or ():
        if e.cls not in index:
            continue
        pts = _to_numpy(e.points)
        if pts.ndim != 2 or pts.shape[1] not in (2, 3) or len(pts) < 2:
            raise ValueError(f"element points must be K x 2 or K x 3 with K >= 2, got {pts.shape}")
        out.append((0 if num_seg_classes == 1 else index[e.cls], pts))
    return out


def _int_coords(xy: np.ndarray) -> np.ndarray:
    """Float pixel coordinates -> int32 by truncation toward zero (numpy's C cast)."""
    return np.clip(xy, -_COORD_LIMIT, _COORD_LIMIT).astype(np.int32)


def _polyline(canvas: np.ndarray, xy_int: np.ndarray, thickness: int) -> None:
    import cv2

    if len(xy_int):
        cv2.polylines(canvas, [np.ascontiguousarray(xy_int.reshape(-1, 1, 2))], False,
                      color=1, thickness=int(thickness))


def num_depth_bins(dbound: Sequence[float] = DEFAULT_DBOUND) -> int:
    """D = int((dmax - dmin) / step): 68 for (1, 35, 0.5)."""
    return int((dbound[1] - dbound[0]) / dbound[2])


# ----------------------------------------------------------------------------- BEV mask

def bev_pixels(points, pc_range: Sequence[float], bev_hw: tuple[int, int]) -> np.ndarray:
    """(K, 2) int32 (col, row) of lidar points (K, >=2) on the BEV canvas, as drawn by
    :func:`bev_seg_mask` (module docstring: BEV grid); may lie outside the canvas."""
    h, w = _hw(bev_hw, "bev_hw")
    x0, y0, _, x1, y1, _ = (float(v) for v in pc_range)
    sx, sy = w / (x1 - x0), h / (y1 - y0)
    tx, ty = w / 2 - (x0 + x1) / 2 * sx, h / 2 - (y0 + y1) / 2 * sy
    p = _to_numpy(points)[:, :2]
    return _int_coords(np.stack([p[:, 0] * sx + tx, p[:, 1] * sy + ty], -1))


def bev_seg_mask(elements: Iterable, pc_range: Sequence[float], bev_hw: tuple[int, int],
                 num_seg_classes: int = 1, thickness: int = BEV_THICKNESS,
                 class_names: Sequence[str] = MAP_CLASSES) -> Tensor:
    """BEV segmentation GT (S, bev_h, bev_w) float32 in {0, 1}.

    Each element's polyline (its own vertices, x and y; a 3-D element's z is ignored) is
    drawn with ``cv2.polylines`` (open, 8-connected, ``thickness`` 3 as the official
    dataset) on a canvas laid out as the module docstring says: rows along y (row 0 at
    ``y_min``), columns along x (column 0 at ``x_min``), vertex coordinates truncated to
    int. With ``num_seg_classes == 1`` every class shares channel 0; with
    ``num_seg_classes == len(class_names)`` class ``class_names[c]`` goes to channel c.
    Elements of other classes are ignored. ``elements``: objects with ``cls`` and
    ``points`` (:class:`admap.data.MapElement`), metres in the lidar frame.

    OpenCV's ``thickness=3`` paints a band 5 pixels across (the line plus round caps of
    radius 2), in OpenCV 4.10 as in 5.x; both versions agree pixel for pixel on lines inside
    the canvas, and may differ on thick lines that leave it.
    """
    h, w = _hw(bev_hw, "bev_hw")
    canvas = np.zeros((num_seg_classes, h, w), dtype=np.uint8)
    for ch, pts in _channels(elements, class_names, num_seg_classes):
        _polyline(canvas[ch], bev_pixels(pts, pc_range, (h, w)), thickness)
    return torch.from_numpy(canvas.astype(np.float32))


# ----------------------------------------------------------------------------- PV mask

def resample_line(points, num: int = PV_NUM_SAMPLES) -> np.ndarray:
    """``num`` points evenly spaced by the 2-D (x, y) arc length from the first vertex to the
    last (``LineString.interpolate`` over ``linspace(0, length, num)``); a z column, when
    present, is interpolated along. A line of zero length gives its first point ``num`` times."""
    p = _to_numpy(points)
    seg = np.hypot(*(p[1:, :2] - p[:-1, :2]).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 0:
        return np.repeat(p[:1], num, axis=0)
    t = np.linspace(0.0, cum[-1], num)
    # segment of each sample: the last vertex at or before it (zero-length segments skipped)
    k = np.clip(np.searchsorted(cum, t, side="right") - 1, 0, len(p) - 2)
    length = seg[k]
    frac = np.where(length > 0, (t - cum[k]) / np.where(length > 0, length, 1.0), 0.0)
    return p[k] + frac[:, None] * (p[k + 1] - p[k])


def project_points(points_xyz, lidar2img) -> np.ndarray:
    """(N, M, 3) homogeneous projections ``lidar2img @ [x, y, z, 1]`` -> rows 0..2 (not
    divided): u * depth, v * depth, depth."""
    m = _projections(lidar2img)
    p = _to_numpy(points_xyz)[:, :3]
    return np.einsum("nij,mj->nmi", m[:, :3, :3], p) + m[:, None, :3, 3]


def pv_seg_mask(elements: Iterable, lidar2img, padded_hw: tuple[int, int], stride: int = 32,
                z: float = NUSCENES_PV_Z, num_seg_classes: int = 1, thickness: int = PV_THICKNESS,
                class_names: Sequence[str] = MAP_CLASSES, num_samples: int = PV_NUM_SAMPLES) -> Tensor:
    """Perspective-view segmentation GT (N, S, padH // stride, padW // stride) float32.

    Per element and camera, as the official ``line_ego_to_pvmask``: the line is resampled
    to ``num_samples`` (200) points (:func:`resample_line`) at height ``z`` (-1.6 m, the
    nuScenes value; an element with a z column keeps its own z, the AV2 case), projected
    with ``diag(1/stride, 1/stride, 1, 1) @ lidar2img`` (the official hard-codes 1/32 and
    sizes the mask with ``feat_down_sample``; the two agree at 32), points with depth <= 0
    are dropped, the rest divided by ``depth + 1e-7``, truncated to int and drawn as ONE
    open polyline of thickness 1. Dropped points are removed, not used to break the line:
    the last kept point before a dropped run is joined to the first kept point after it,
    exactly as the official code (which passes the filtered points to a single
    ``cv2.polylines`` call). A camera that keeps a single point of a line draws nothing
    (``cv2.polylines`` with one vertex). Channels as in :func:`bev_seg_mask`.
    """
    ph, pw = _hw(padded_hw, "padded_hw")
    stride = int(stride)
    fh, fw = ph // stride, pw // stride
    m = _projections(lidar2img)
    scale = np.diag([1.0 / stride, 1.0 / stride, 1.0, 1.0])
    lidar2feat = scale[None] @ m
    canvas = np.zeros((len(m), num_seg_classes, fh, fw), dtype=np.uint8)
    for ch, pts in _channels(elements, class_names, num_seg_classes):
        line = resample_line(pts, num_samples)
        xyz = line if line.shape[1] == 3 else np.concatenate([line, np.full((len(line), 1), float(z))], 1)
        proj = project_points(xyz, lidar2feat)                       # (N, M, 3)
        for cam in range(len(m)):
            p = proj[cam]
            p = p[p[:, 2] > 0]
            if not len(p):
                continue
            uv = p[:, :2] / (p[:, 2:3] + PERSPECTIVE_EPS)
            _polyline(canvas[cam, ch], _int_coords(uv), thickness)
    return torch.from_numpy(canvas.astype(np.float32))


# ----------------------------------------------------------------------------- depth

def depth_map(points, lidar2img, image_hw: tuple[int, int], dbound: Sequence[float] = DEFAULT_DBOUND,
              valid_hw: tuple[int, int] | None = None) -> Tensor:
    """Sparse lidar depth per network-input pixel (N, H, W) float32, 0 where no point.

    As ``CustomPointToMultiViewDepth``: each lidar point (``points[:, :3]``, lidar frame)
    is projected by each camera's ``lidar2img``; depth = row 2; points with depth outside
    ``[dmin, dmax)`` are dropped, the others land on pixel ``(round(v), round(u))``
    (round half to even, like ``torch.round``), and a pixel keeps its nearest point.
    Points are accepted on ``valid_hw`` (default ``image_hw``): the official map is made at
    the resized image size and zero-padded to the network size afterwards, so pass the
    unpadded resized size as ``valid_hw`` to drop points that fall into the padding.

    Differences: float64 arithmetic here (the official projects in float32); the nearest
    point is exact (the official sorts by ``rank + depth / 100`` in float32, which can
    misorder points of one pixel on large images); ``lidar2img`` is applied as one 4x4
    before the perspective divide, which equals the official ``post_rot @ (u, v, d) +
    post_trans`` after the divide when the augmentation has no translation (the deploy
    inputs' ``img_aug_matrix = diag(s, s, 1, 1)``).
    """
    h, w = _hw(image_hw, "image_hw")
    vh, vw = (h, w) if valid_hw is None else _hw(valid_hw, "valid_hw")
    vh, vw = min(vh, h), min(vw, w)
    dmin, dmax = float(dbound[0]), float(dbound[1])
    pts = _to_numpy(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (M, >=3), got shape {pts.shape}")
    proj = project_points(pts, lidar2img)
    out = np.full((len(proj), h * w), np.inf)
    for cam, p in enumerate(proj):
        d = p[:, 2]
        keep = (d >= dmin) & (d < dmax) & (d > 0)
        p, d = p[keep], d[keep]
        u, v = np.rint(p[:, 0] / d), np.rint(p[:, 1] / d)
        inside = (u >= 0) & (u < vw) & (v >= 0) & (v < vh)
        flat = v[inside].astype(np.int64) * w + u[inside].astype(np.int64)
        np.minimum.at(out[cam], flat, d[inside])
    out[np.isinf(out)] = 0.0
    return torch.from_numpy(out.reshape(len(proj), h, w).astype(np.float32))


def depth_bins(depth, dbound: Sequence[float] = DEFAULT_DBOUND) -> Tensor:
    """Depth (any shape, metres) -> int64 bin index in [0, D), -1 where not valid.

    The official rule (``get_downsampled_gt_depth``), in float32::

        v = (d - (dmin - step)) / step          # (d - 0.5) / 0.5 for (1, 35, 0.5)
        v = v if 0 <= v < D + 1 else 0
        one_hot(long(v), D + 1)[:, 1:]          # column 0 dropped

    so the class is ``long(v) - 1`` (``long`` truncates, v >= 0: a floor), and a cell whose
    ``long(v)`` is 0 has an all-zero row, i.e. no label: bin = -1. For d in [dmin, dmax)
    this is ``floor((d - dmin) / step)``; d = 0 / empty (the official's 1e5, here also inf
    or NaN), d < dmin and d >= dmax give -1.
    """
    dmin, _, step = (float(v) for v in dbound)
    n = num_depth_bins(dbound)
    d = torch.as_tensor(depth).to(torch.float32)
    v = (d - (dmin - step)) / step
    ok = (v >= 0.0) & (v < n + 1)
    idx = torch.where(ok, v, torch.zeros_like(v)).long()
    return idx - 1


def depth_targets(points, lidar2img, image_hw: tuple[int, int], dbound: Sequence[float] = DEFAULT_DBOUND,
                  stride: int = 32, valid_hw: tuple[int, int] | None = None) -> Tensor:
    """Depth-bin GT (N, H // stride, W // stride) int64, -1 where no valid depth.

    :func:`depth_map` at the full network resolution ``image_hw`` (H, W multiples of
    ``stride``), then per ``stride x stride`` patch the minimum nonzero depth (official:
    zeros become 1e5 before the min), then :func:`depth_bins`. Only cells that a lidar
    point with depth in [dmin, dmax) projects into are valid.
    """
    h, w = _hw(image_hw, "image_hw")
    stride = int(stride)
    if h % stride or w % stride:
        raise ValueError(f"image_hw {(h, w)} must be a multiple of stride={stride}")
    dm = depth_map(points, lidar2img, (h, w), dbound, valid_hw)
    n = dm.shape[0]
    patches = dm.view(n, h // stride, stride, w // stride, stride)
    patches = torch.where(patches > 0, patches, torch.full_like(patches, float("inf")))
    nearest = patches.amin(dim=(2, 4))
    return depth_bins(nearest, dbound)


# ----------------------------------------------------------------------------- one-to-many

def repeat_targets(targets, k: int):
    """The one-to-many GT: every tensor of :class:`MapTargets` repeated ``k`` times along the
    instance axis, as whole-list repetition (instances 0..G-1, then 0..G-1 again, ...), the
    official ``instance_list * k`` / ``labels.repeat(k)``. Labels, points, orderings, their
    validity and the closed flags stay aligned row for row. A list of targets (a batch)
    gives a list."""
    if isinstance(targets, (list, tuple)):
        return [repeat_targets(t, k) for t in targets]
    if not isinstance(targets, MapTargets):
        raise TypeError(f"expected MapTargets or a list of them, got {type(targets).__name__}")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    k = int(k)
    changes = {}
    for f in dataclasses.fields(targets):
        value = getattr(targets, f.name)
        if isinstance(value, Tensor) and value.dim() >= 1:
            changes[f.name] = value.repeat(k, *([1] * (value.dim() - 1)))
    return dataclasses.replace(targets, **changes)
