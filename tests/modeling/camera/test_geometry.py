"""Closed-form calibration math against torch.linalg references."""
import math

import torch

from admap.modeling.camera.geometry import (
    adjugate_inverse_3x3,
    apply_3x3,
    camera_vector,
    create_frustum,
    frustum_to_lidar,
    inverse_3x3,
    rigid_inverse,
)


def _rotations(n: int, gen: torch.Generator) -> torch.Tensor:
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    w, x, y, z = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1).view(n, 3, 3)


def _well_conditioned(n: int, gen: torch.Generator) -> torch.Tensor:
    u, v = _rotations(n, gen), _rotations(n, gen)
    s = torch.rand(n, 3, generator=gen, dtype=torch.float64) * 4 + 0.5
    return (u @ torch.diag_embed(s) @ v).float()


def test_inverse_3x3_matches_linalg_inv():
    gen = torch.Generator().manual_seed(0)
    m = _well_conditioned(512, gen)
    ref = torch.linalg.inv(m.double())
    for fn in (inverse_3x3, adjugate_inverse_3x3):
        got = fn(m)
        assert got.shape == m.shape
        assert (got.double() - ref).abs().max() < 1e-5
    eye = torch.eye(3).expand_as(m)
    assert (inverse_3x3(m) @ m - eye).abs().max() < 1e-5


def test_inverse_3x3_pivots():
    """Matrices with a zero leading entry need row exchanges."""
    m = torch.tensor([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
                      [[0.0, 2.0, 1.0], [0.0, 0.0, 3.0], [4.0, 1.0, 0.0]]])
    assert (inverse_3x3(m) - torch.linalg.inv(m)).abs().max() < 1e-6


def test_inverse_3x3_exact_on_intrinsics_and_scaling():
    fx, fy, cx, cy = 1266.417, 1266.417, 816.267, 491.507
    k = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    inv = inverse_3x3(k)
    f = torch.tensor
    assert inv[0, 0] == 1.0 / f(fx)
    assert inv[1, 1] == 1.0 / f(fy)
    assert inv[0, 2] == -f(cx) / f(fx)
    assert inv[1, 2] == -f(cy) / f(fy)
    assert inv[2, 2] == 1.0
    assert inv[0, 1] == 0
    assert inv[2, 0] == 0
    s = torch.tensor([0.48, 0.44, 0.2371])
    d = torch.diag_embed(torch.stack([s, s, torch.ones(3)], -1))
    assert torch.equal(inverse_3x3(d).diagonal(dim1=-2, dim2=-1)[:, 0], 1.0 / s)


def test_rigid_inverse():
    gen = torch.Generator().manual_seed(1)
    t = torch.eye(4).repeat(16, 1, 1)
    t[:, :3, :3] = _rotations(16, gen).float()
    t[:, :3, 3] = torch.randn(16, 3, generator=gen) * 5
    inv = rigid_inverse(t)
    assert (inv - torch.linalg.inv(t)).abs().max() < 1e-5
    assert torch.equal(inv[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(16, 4))


def test_camera_vector_layout():
    c2e = torch.arange(16.0).view(1, 1, 4, 4)
    k = torch.tensor([[[[100.0, 0, 50, 0], [0, 90, 40, 0], [0, 0, 1, 0], [0, 0, 0, 1]]]])
    rot = torch.tensor([[[[0.5, 0.25, 0], [0.125, 0.75, 0], [0, 0, 1]]]])
    trans = torch.tensor([[[3.0, -7.0, 0.0]]])
    v = camera_vector(c2e, k, rot, trans)
    assert v.shape == (1, 1, 22)
    assert v[0, 0, :10].tolist() == [100, 90, 50, 40, 0.5, 0.25, 3, 0.125, 0.75, -7]
    assert v[0, 0, 10:].tolist() == list(range(12))


def test_frustum_grid():
    f = create_frustum((64, 96), (4, 6), (1.0, 5.0, 0.5))
    assert f.shape == (8, 4, 6, 3)
    assert f[0, 0, :, 0].tolist() == torch.linspace(0, 95, 6).tolist()
    assert f[0, :, 0, 1].tolist() == torch.linspace(0, 63, 4).tolist()
    assert f[:, 0, 0, 2].tolist() == torch.arange(1.0, 5.0, 0.5).tolist()


def _geometry_ref(frustum, c2e, k, aug, l2e):
    """The official get_geometry_v1 written with torch.inverse."""
    b, n = c2e.shape[:2]
    pts = frustum - aug[..., :3, 3].view(b, n, 1, 1, 1, 3)
    pts = torch.inverse(aug[..., :3, :3]).view(b, n, 1, 1, 1, 3, 3).matmul(pts.unsqueeze(-1))
    pts = torch.cat((pts[..., :2, :] * pts[..., 2:3, :], pts[..., 2:3, :]), 5)
    combine = c2e[..., :3, :3].matmul(torch.inverse(k[..., :3, :3]))
    pts = combine.view(b, n, 1, 1, 1, 3, 3).matmul(pts).squeeze(-1) + c2e[..., :3, 3].view(b, n, 1, 1, 1, 3)
    pts = pts - l2e[..., :3, 3].view(b, 1, 1, 1, 1, 3)
    return torch.inverse(l2e[..., :3, :3]).view(b, 1, 1, 1, 1, 3, 3).matmul(pts.unsqueeze(-1)).squeeze(-1)


def test_frustum_to_lidar_matches_official_formula():
    gen = torch.Generator().manual_seed(2)
    b, n = 2, 3
    c2e = torch.eye(4).repeat(b, n, 1, 1)
    c2e[..., :3, :3] = _rotations(b * n, gen).float().view(b, n, 3, 3)
    c2e[..., :3, 3] = torch.randn(b, n, 3, generator=gen)
    k = torch.eye(4).repeat(b, n, 1, 1)
    k[..., 0, 0], k[..., 1, 1], k[..., 0, 2], k[..., 1, 2] = 1200.0, 1190.0, 800.0, 450.0
    aug = torch.eye(4).repeat(b, n, 1, 1)
    ang = torch.rand(b, n, generator=gen) * 0.2 - 0.1
    aug[..., 0, 0], aug[..., 0, 1] = 0.48 * torch.cos(ang), -0.48 * torch.sin(ang)
    aug[..., 1, 0], aug[..., 1, 1] = 0.48 * torch.sin(ang), 0.48 * torch.cos(ang)
    aug[..., :2, 3] = torch.randn(b, n, 2, generator=gen) * 20
    l2e = torch.eye(4).repeat(b, 1, 1)
    yaw = math.pi / 2 + 0.01
    l2e[:, 0, 0], l2e[:, 0, 1], l2e[:, 1, 0], l2e[:, 1, 1] = math.cos(yaw), -math.sin(yaw), math.sin(yaw), math.cos(yaw)
    l2e[:, :3, 3] = torch.tensor([0.9, 0.0, 1.8])
    frustum = create_frustum((480, 800), (15, 25), (1.0, 35.0, 0.5))
    got = frustum_to_lidar(frustum, c2e, k, aug, l2e)
    ref = _geometry_ref(frustum, c2e, k, aug, l2e)
    assert got.shape == (b, n, 68, 15, 25, 3)
    assert (got - ref).abs().max() < 2e-5
    assert torch.equal(frustum_to_lidar(frustum, c2e, k[..., :3, :3], aug, l2e), got)


def test_apply_3x3_gives_the_bits_of_matmul_on_the_deploy_rig():
    """The frustum's cells flip on one ulp, so the elementwise form must not change a bit."""
    from admap.config.resolve import resolve_config
    from admap.deploy.sample_inputs import camera_rig

    cfg = resolve_config("nuscenes_fusion")
    c2e, k, _aug = camera_rig(cfg)
    frustum = create_frustum(cfg.image_size, (15, 25), cfg.dbound)
    m = (c2e[:, :3, :3] @ inverse_3x3(k[:, :3, :3])).view(6, 1, 1, 1, 3, 3)
    p = frustum.unsqueeze(0) * torch.tensor([1.3, 0.7, 1.0])
    assert torch.equal(apply_3x3(m, p), (m @ p.unsqueeze(-1)).squeeze(-1))
