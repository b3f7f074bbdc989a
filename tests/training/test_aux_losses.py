"""Segmentation and depth losses of MapTRv2's auxiliary parts against direct computations."""
import math

import pytest
import torch
import torch.nn.functional as F

from admap.training.losses import (
    BEV_SEG_POS_WEIGHT,
    BEV_SEG_WEIGHT,
    DEPTH_LOSS_WEIGHT,
    PV_SEG_POS_WEIGHT,
    PV_SEG_WEIGHT,
    bev_seg_loss,
    depth_loss,
    pv_seg_loss,
    seg_loss,
)


def test_official_constants():
    assert (BEV_SEG_POS_WEIGHT, BEV_SEG_WEIGHT) == (4.0, 1.0)
    assert (PV_SEG_POS_WEIGHT, PV_SEG_WEIGHT) == (1.0, 2.0)
    assert DEPTH_LOSS_WEIGHT == 3.0


def test_seg_loss_hand_value():
    # logit 0: sigmoid 0.5; a positive costs pos_weight * ln 2, a negative ln 2
    logits = torch.zeros(1, 1, 1, 2)
    target = torch.tensor([[[[1.0, 0.0]]]])
    assert float(seg_loss(logits, target, 4.0, 1.0)) == pytest.approx((4 * math.log(2) + math.log(2)) / 2)
    assert float(seg_loss(logits, target, 4.0, 2.5)) == pytest.approx(2.5 * 2.5 * math.log(2))


def test_seg_loss_matches_torch_and_formula():
    torch.manual_seed(0)
    logits = torch.randn(2, 1, 20, 10) * 3
    target = (torch.rand(2, 1, 20, 10) < 0.2).float()
    ref = F.binary_cross_entropy_with_logits(logits, target, pos_weight=torch.tensor([4.0]))
    assert torch.allclose(seg_loss(logits, target, 4.0, 1.0), ref)
    p = torch.sigmoid(logits.double())
    manual = -(4.0 * target * torch.log(p) + (1 - target) * torch.log(1 - p)).mean()
    assert float(bev_seg_loss(logits, target)) == pytest.approx(float(manual), rel=1e-5)
    pv_logits, pv_target = torch.randn(2, 6, 1, 5, 8), (torch.rand(2, 6, 1, 5, 8) < 0.3).float()
    ref_pv = 2.0 * F.binary_cross_entropy_with_logits(pv_logits, pv_target, pos_weight=torch.tensor([1.0]))
    assert torch.allclose(pv_seg_loss(pv_logits, pv_target), ref_pv)
    # bool / uint8 masks are accepted as 0/1
    assert torch.allclose(seg_loss(logits, target.bool(), 4.0, 1.0), ref)
    assert torch.allclose(seg_loss(logits, target.to(torch.uint8), 4.0, 1.0), ref)


def test_seg_loss_gradient():
    logits = torch.zeros(1, 1, 3, 3, requires_grad=True)
    target = torch.zeros(1, 1, 3, 3)
    target[0, 0, 1, 1] = 1
    seg_loss(logits, target, 4.0, 1.0).backward()
    g = logits.grad[0, 0]
    # d/dx of the mean: (pw * t * (p - 1) + (1 - t) * p) / n at p = 0.5
    assert float(g[1, 1]) == pytest.approx(4 * -0.5 / 9)
    assert float(g[0, 0]) == pytest.approx(0.5 / 9)


def test_seg_loss_shape_errors():
    with pytest.raises(ValueError, match="same shape"):
        seg_loss(torch.zeros(1, 1, 4, 4), torch.zeros(1, 4, 4), 4.0, 1.0)
    with pytest.raises(ValueError, match="floating"):
        seg_loss(torch.zeros(1, 1, 4, 4, dtype=torch.long), torch.zeros(1, 1, 4, 4), 4.0, 1.0)
    with pytest.raises(ValueError, match="tensor"):
        seg_loss(torch.zeros(2), [0.0, 1.0], 1.0, 1.0)


def random_depth(b=2, n=3, d=68, fh=2, fw=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(b, n, d, fh, fw, generator=g) * 2
    target = torch.randint(0, d, (b, n, fh, fw), generator=g)
    target[torch.rand(b, n, fh, fw, generator=g) < 0.4] = -1
    return logits, target


def official_depth_loss(probs, target, weight=3.0):
    """The official get_depth_loss on one-hot labels (D + 1 columns, column 0 dropped)."""
    d = probs.shape[2]
    labels = F.one_hot((target + 1).reshape(-1), num_classes=d + 1)[:, 1:].float()
    preds = probs.permute(0, 1, 3, 4, 2).reshape(-1, d)
    fg = labels > 0
    loss = F.binary_cross_entropy(preds[fg], labels[fg], reduction="none").sum() / max(1.0, float(fg.sum()))
    return weight * loss


def test_depth_loss_is_mean_neg_log_p_of_true_bin():
    logits, target = random_depth()
    probs = logits.softmax(dim=2)
    got = depth_loss(probs, target)
    valid = target >= 0
    p_true = probs.permute(0, 1, 3, 4, 2)[valid].gather(1, target[valid].unsqueeze(1)).squeeze(1)
    assert float(got) == pytest.approx(3.0 * float(-torch.log(p_true).mean()), rel=1e-6)
    assert float(got) == pytest.approx(float(official_depth_loss(probs, target)), rel=1e-6)
    assert float(depth_loss(probs, target, weight=1.0)) == pytest.approx(float(got) / 3.0, rel=1e-6)


def test_depth_loss_hand_value():
    probs = torch.full((1, 1, 4, 1, 2), 0.25)
    probs[0, 0, :, 0, 1] = torch.tensor([0.1, 0.2, 0.3, 0.4])
    target = torch.tensor([[[[2, 3]]]])
    expected = 3.0 * (-math.log(0.25) - math.log(0.4)) / 2
    assert float(depth_loss(probs, target)) == pytest.approx(expected, rel=1e-6)
    target[0, 0, 0, 0] = -1                                     # one valid cell left
    assert float(depth_loss(probs, target)) == pytest.approx(-3.0 * math.log(0.4), rel=1e-6)


def test_depth_loss_gradient_flows():
    logits, target = random_depth(seed=1)
    logits.requires_grad_(True)
    depth_loss(logits.softmax(dim=2), target).backward()
    g = logits.grad
    assert torch.isfinite(g).all()
    assert g.abs().sum() > 0
    # cells without a valid depth get no gradient
    invalid = (target < 0).unsqueeze(2).expand_as(g)
    assert (g[invalid] == 0).all()
    assert (g[~invalid] != 0).any()


def test_depth_loss_without_valid_cells_is_zero_and_differentiable():
    logits, target = random_depth(seed=2)
    logits.requires_grad_(True)
    loss = depth_loss(logits.softmax(dim=2), torch.full_like(target, -1))
    assert float(loss.detach()) == 0.0
    assert loss.requires_grad
    loss.backward()
    assert (logits.grad == 0).all()


def test_depth_loss_clamps_like_bce():
    # p(true) = 0: BCE clamps log at -100, so the cell costs 100 and the gradient stays finite
    probs = torch.zeros(1, 1, 3, 1, 1)
    probs[0, 0, 0] = 1.0
    probs.requires_grad_(True)
    loss = depth_loss(probs, torch.tensor([[[[2]]]]))
    assert float(loss.detach()) == pytest.approx(300.0)
    loss.backward()
    assert torch.isfinite(probs.grad).all()


def test_depth_loss_shape_and_value_errors():
    probs = torch.full((1, 2, 68, 2, 3), 1 / 68)
    with pytest.raises(ValueError, match="depth_probs"):
        depth_loss(probs[0], torch.zeros(1, 2, 2, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="target"):
        depth_loss(probs, torch.zeros(1, 2, 3, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="integer"):
        depth_loss(probs, torch.zeros(1, 2, 2, 3))
    with pytest.raises(ValueError, match=r"\[-1, 68\)"):
        depth_loss(probs, torch.full((1, 2, 2, 3), 68, dtype=torch.long))
