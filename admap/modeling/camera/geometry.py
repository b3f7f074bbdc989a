"""Calibration math for the LSS view transform, in closed form so that it exports to ONNX.

ONNX has no matrix-inverse op, so 3x3 inverses are written out in closed form (pivoted LU
solve, or adjugate / determinant) and rigid 4x4 inverses use the transposed rotation. Every
function works on arbitrary leading batch dims.
"""
from __future__ import annotations

import torch

__all__ = [
    "adjugate_inverse_3x3",
    "apply_3x3",
    "camera_vector",
    "create_frustum",
    "frustum_to_lidar",
    "inverse_3x3",
    "rigid_inverse",
    "split_rt",
]


def _swap(rows: list[torch.Tensor], i: int, p: torch.Tensor) -> list[torch.Tensor]:
    """Swap row ``i`` with row ``p`` (a per-matrix index >= i) in a list of (..., k) rows."""
    sel = [(p == k).unsqueeze(-1) for k in range(len(rows))]
    out = list(rows)
    for k in range(i + 1, len(rows)):
        out[i] = torch.where(sel[k], rows[k], out[i])
        out[k] = torch.where(sel[k], rows[i], rows[k])
    return out


def inverse_3x3(m: torch.Tensor) -> torch.Tensor:
    """Inverse of (..., 3, 3) matrices by closed-form LU with partial pivoting.

    Same operation order as LAPACK getrf + getrs (reciprocal-scaled multipliers, column
    back-substitution by division). On CPU it equals ``torch.inverse`` bit for bit on
    diagonal and upper-triangular matrices (image-aug, intrinsics), and within rounding
    otherwise. Exactness matters: frustum points near a BEV cell border change cell on a
    1-ulp difference. Pivoting uses argmax + where: no Python branches on values, exportable.
    """
    rows = [m[..., i, :] for i in range(3)]
    perm = [torch.zeros_like(rows[0]) + torch.eye(3, dtype=m.dtype, device=m.device)[i]
            for i in range(3)]
    p0 = torch.stack([r[..., 0].abs() for r in rows], dim=-1).argmax(dim=-1)
    rows, perm = _swap(rows, 0, p0), _swap(perm, 0, p0)
    u0 = rows[0]
    r0 = 1.0 / u0[..., 0]
    low = [rows[k][..., 0] * r0 for k in (1, 2)]
    rest = [rows[k][..., 1:] - low[k - 1].unsqueeze(-1) * u0[..., 1:] for k in (1, 2)]

    p1 = (rest[1][..., 0].abs() > rest[0][..., 0].abs()).long() + 1
    packed = _swap([torch.zeros_like(rest[0]), rest[0], rest[1]], 1, p1)
    lows = _swap([torch.zeros_like(low[0]).unsqueeze(-1), low[0].unsqueeze(-1),
                  low[1].unsqueeze(-1)], 1, p1)
    perm = _swap(perm, 1, p1)
    u11, u12 = packed[1][..., 0], packed[1][..., 1]
    l10, l20 = lows[1][..., 0], lows[2][..., 0]
    l21 = packed[2][..., 0] * (1.0 / u11)
    u22 = packed[2][..., 1] - l21 * u12
    u01, u02, u00 = u0[..., 1], u0[..., 2], u0[..., 0]

    b0, b1, b2 = perm
    y1 = b1 - l10.unsqueeze(-1) * b0
    y2 = (b2 - l20.unsqueeze(-1) * b0) - l21.unsqueeze(-1) * y1
    x2 = y2 / u22.unsqueeze(-1)
    t1 = y1 - u12.unsqueeze(-1) * x2
    t0 = b0 - u02.unsqueeze(-1) * x2
    x1 = t1 / u11.unsqueeze(-1)
    x0 = (t0 - u01.unsqueeze(-1) * x1) / u00.unsqueeze(-1)
    return torch.stack((x0, x1, x2), dim=-2)


def adjugate_inverse_3x3(m: torch.Tensor) -> torch.Tensor:
    """Inverse of (..., 3, 3) matrices as adjugate / determinant (reference formula)."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    c00, c01, c02 = e * i - f * h, f * g - d * i, d * h - e * g
    c10, c11, c12 = c * h - b * i, a * i - c * g, b * g - a * h
    c20, c21, c22 = b * f - c * e, c * d - a * f, a * e - b * d
    det = a * c00 + b * c01 + c * c02
    adj = torch.stack((c00, c10, c20, c01, c11, c21, c02, c12, c22), dim=-1)
    return (adj / det.unsqueeze(-1)).reshape(m.shape)


def split_rt(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 4, 4) homogeneous transform -> rotation (..., 3, 3), translation (..., 3)."""
    return t[..., :3, :3], t[..., :3, 3]


def rigid_inverse(t: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid (..., 4, 4) transforms [R t; 0 1] as [R^T -R^T t; 0 1]."""
    r, tr = split_rt(t)
    rt = r.transpose(-1, -2)
    top = torch.cat((rt, -(rt @ tr.unsqueeze(-1))), dim=-1)
    unit = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=t.dtype, device=t.device)
    bottom = torch.zeros_like(t[..., 3:, :]) + unit
    return torch.cat((top, bottom), dim=-2)


def camera_vector(camera2ego: torch.Tensor, intrinsics: torch.Tensor, post_rot: torch.Tensor,
                  post_trans: torch.Tensor) -> torch.Tensor:
    """The 22-d per-camera vector driving DepthNet's SE gates ("mlp_input").

    [fx, fy, cx, cy, post_rot00, post_rot01, post_trans0, post_rot10, post_rot11,
    post_trans1] followed by camera2ego[:3, :4] row-major. Inputs (..., 4|3, 4|3) / (..., 3).
    """
    head = torch.stack((
        intrinsics[..., 0, 0], intrinsics[..., 1, 1], intrinsics[..., 0, 2], intrinsics[..., 1, 2],
        post_rot[..., 0, 0], post_rot[..., 0, 1], post_trans[..., 0],
        post_rot[..., 1, 0], post_rot[..., 1, 1], post_trans[..., 1],
    ), dim=-1)
    tail = camera2ego[..., :3, :4].reshape(*camera2ego.shape[:-2], 12)
    return torch.cat((head, tail), dim=-1)


def create_frustum(image_hw: tuple[int, int], feat_hw: tuple[int, int],
                   dbound: tuple[float, float, float], dtype: torch.dtype = torch.float32,
                   device: torch.device | str | None = None) -> torch.Tensor:
    """(D, fH, fW, 3) image-plane points (u, v, depth) of the feature-map pixel grid.

    Pixel centres span the padded network image: u = linspace(0, W-1, fW),
    v = linspace(0, H-1, fH); depth = arange(*dbound).
    """
    (ih, iw), (fh, fw) = image_hw, feat_hw
    ds = torch.arange(*dbound, dtype=dtype, device=device)
    d = ds.numel()
    xs = torch.linspace(0, iw - 1, fw, dtype=dtype, device=device)
    ys = torch.linspace(0, ih - 1, fh, dtype=dtype, device=device)
    return torch.stack((xs.view(1, 1, fw).expand(d, fh, fw),
                        ys.view(1, fh, 1).expand(d, fh, fw),
                        ds.view(d, 1, 1).expand(d, fh, fw)), dim=-1)


def apply_3x3(m: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """m (..., 3, 3) times column vectors p (..., 3), broadcasting the leading dims.

    Written as three broadcast multiply-adds, summed in column order: a MatMul over
    broadcast (3, 3) x (3, 1) batches is one tiny GEMM per point in ONNX Runtime; this
    form runs at elementwise rate (and gives the bits of torch's CPU matmul on the test rigs).
    """
    return m[..., 0] * p[..., 0:1] + m[..., 1] * p[..., 1:2] + m[..., 2] * p[..., 2:3]


def frustum_to_lidar(frustum: torch.Tensor, camera2ego: torch.Tensor, intrinsics: torch.Tensor,
                     img_aug: torch.Tensor, lidar2ego: torch.Tensor) -> torch.Tensor:
    """Lidar-frame xyz (B, N, D, fH, fW, 3) of every frustum point.

    Undo the image augmentation (post-rotation / translation), scale by depth, un-project
    with K^-1, apply camera->ego, then ego->lidar. Shapes: frustum (D, fH, fW, 3),
    camera2ego / img_aug (B, N, 4, 4), intrinsics (B, N, 3|4, 3|4), lidar2ego (B, 4, 4).
    """
    b, n = camera2ego.shape[:2]
    rots, trans = split_rt(camera2ego)
    post_rots, post_trans = split_rt(img_aug)
    l_rots, l_trans = split_rt(lidar2ego)
    intrins = intrinsics[..., :3, :3]

    v = (1, 1, 1)
    pts = frustum - post_trans.view(b, n, *v, 3)
    pts = apply_3x3(inverse_3x3(post_rots).view(b, n, *v, 3, 3), pts)
    pts = torch.cat((pts[..., :2] * pts[..., 2:3], pts[..., 2:3]), dim=-1)
    combine = rots @ inverse_3x3(intrins)
    pts = apply_3x3(combine.view(b, n, *v, 3, 3), pts) + trans.view(b, n, *v, 3)
    pts = pts - l_trans.view(b, 1, *v, 3)
    return apply_3x3(inverse_3x3(l_rots).view(b, 1, *v, 3, 3), pts)
