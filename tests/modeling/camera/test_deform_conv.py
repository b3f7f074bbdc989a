"""DCNv1 against an explicit per-pixel mmcv-rule reference and against F.conv2d."""
import math

import pytest
import torch
import torch.nn.functional as F

from admap.modeling.camera.deform_conv import DeformConv2dPack, deform_conv2d


def _bilinear_ref(img: torch.Tensor, h: float, w: float) -> torch.Tensor:
    """mmcv deformable_im2col_bilinear: zero outside, corners outside count as zero."""
    c, height, width = img.shape
    if h <= -1 or w <= -1 or h >= height or w >= width:
        return img.new_zeros(c)
    h0, w0 = math.floor(h), math.floor(w)
    lh, lw = h - h0, w - w0
    val = img.new_zeros(c)
    for hh, ww, wt in ((h0, w0, (1 - lh) * (1 - lw)), (h0, w0 + 1, (1 - lh) * lw),
                       (h0 + 1, w0, lh * (1 - lw)), (h0 + 1, w0 + 1, lh * lw)):
        if 0 <= hh < height and 0 <= ww < width:
            val = val + wt * img[:, hh, ww]
    return val


def _deform_conv_ref(x, offset, weight, stride, pad, dil, groups, dg):
    b, cin, _, _ = x.shape
    cout, cin_g, kh, kw = weight.shape
    ho, wo = offset.shape[-2:]
    cdg, cout_g = cin // dg, cout // groups
    out = x.new_zeros(b, cout, ho, wo)
    for n in range(b):
        for oh in range(ho):
            for ow in range(wo):
                cols = x.new_zeros(cin, kh * kw)
                for g in range(dg):
                    for i in range(kh):
                        for j in range(kw):
                            k = i * kw + j
                            dy = float(offset[n, g * 2 * kh * kw + 2 * k, oh, ow])
                            dx = float(offset[n, g * 2 * kh * kw + 2 * k + 1, oh, ow])
                            h = oh * stride - pad + i * dil + dy
                            w = ow * stride - pad + j * dil + dx
                            cols[g * cdg:(g + 1) * cdg, k] = _bilinear_ref(x[n, g * cdg:(g + 1) * cdg], h, w)
                for g in range(groups):
                    wg = weight[g * cout_g:(g + 1) * cout_g].reshape(cout_g, -1)
                    out[n, g * cout_g:(g + 1) * cout_g, oh, ow] = wg @ cols[g * cin_g:(g + 1) * cin_g].reshape(-1)
    return out


@pytest.mark.parametrize(("stride", "pad", "dil", "groups", "dg"), [(1, 1, 1, 4, 1), (2, 1, 1, 2, 2), (1, 2, 2, 1, 2)])
def test_dcn_matches_per_pixel_reference(stride, pad, dil, groups, dg):
    g = torch.Generator().manual_seed(stride * 10 + dg)
    x = torch.randn(2, 8, 6, 7, generator=g, dtype=torch.float64)
    weight = torch.randn(8, 8 // groups, 3, 3, generator=g, dtype=torch.float64)
    ho = (6 + 2 * pad - dil * 2 - 1) // stride + 1
    wo = (7 + 2 * pad - dil * 2 - 1) // stride + 1
    # Fractional offsets spanning several pixels, with some samples leaving the image.
    offset = torch.randn(2, dg * 18, ho, wo, generator=g, dtype=torch.float64) * 2.5
    offset[0, 0, 0, 0] = -1.0 - 1e-3
    offset[0, 1, 0, 0] = 3.0
    got = deform_conv2d(x, offset, weight, None, stride, pad, dil, groups, dg)
    ref = _deform_conv_ref(x, offset, weight, stride, pad, dil, groups, dg)
    assert got.shape == ref.shape
    assert (got - ref).abs().max() < 1e-9


def test_dcn_float32_error_small():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(1, 8, 5, 6, generator=g)
    weight = torch.randn(8, 2, 3, 3, generator=g)
    offset = torch.randn(1, 18, 5, 6, generator=g) * 3
    got = deform_conv2d(x, offset, weight, None, 1, 1, 1, 4, 1)
    ref = _deform_conv_ref(x.double(), offset.double(), weight.double(), 1, 1, 1, 4, 1)
    assert (got.double() - ref).abs().max() < 1e-5


@pytest.mark.parametrize(("stride", "pad", "dil", "groups"), [(1, 1, 1, 4), (2, 0, 1, 1), (1, 2, 2, 2)])
def test_zero_offsets_equal_conv2d(stride, pad, dil, groups):
    torch.manual_seed(0)
    x = torch.randn(2, 8, 9, 11)
    weight = torch.randn(16, 8 // groups, 3, 3)
    bias = torch.randn(16)
    ref = F.conv2d(x, weight, bias, stride, pad, dil, groups)
    offset = torch.zeros(2, 18, *ref.shape[-2:])
    got = deform_conv2d(x, offset, weight, bias, stride, pad, dil, groups, 1)
    assert (got - ref).abs().max() < 1e-4


def test_integer_offset_is_a_shift():
    torch.manual_seed(1)
    x = torch.randn(1, 4, 8, 8)
    weight = torch.randn(4, 4, 1, 1)
    offset = torch.zeros(1, 2, 8, 8)
    offset[:, 0] = 1.0   # dy
    offset[:, 1] = -2.0  # dx
    got = deform_conv2d(x, offset, weight)
    shifted = torch.zeros_like(x)
    shifted[:, :, :7, 2:] = x[:, :, 1:, :6]
    assert (got - F.conv2d(shifted, weight)).abs().max() < 1e-5


def test_pack_keys_and_zero_init_offsets():
    m = DeformConv2dPack(16, 16, 3, padding=1, groups=4)
    assert {k: tuple(v.shape) for k, v in m.state_dict().items()} == {
        "weight": (16, 4, 3, 3), "conv_offset.weight": (18, 16, 3, 3), "conv_offset.bias": (18,)}
    x = torch.randn(2, 16, 5, 7)
    ref = F.conv2d(x, m.weight, None, 1, 1, 1, 4)
    assert (m(x) - ref).abs().max() < 1e-4


def test_dcn_gradients_reach_offsets_and_input():
    m = DeformConv2dPack(4, 4, 3, padding=1)
    torch.nn.init.normal_(m.conv_offset.weight, std=0.5)
    x = torch.randn(1, 4, 6, 6, requires_grad=True)
    m(x).square().sum().backward()
    assert x.grad.abs().sum() > 0
    assert m.conv_offset.weight.grad.abs().sum() > 0
