"""Focal, point L1 and direction-cosine losses against hand-worked values."""
import math

import pytest
import torch

from admap.training.losses import direction_cosine_loss, points_l1_loss, sigmoid_focal_loss

LN2 = math.log(2)


def test_focal_at_zero_logits():
    # p = 0.5 everywhere, |t - p|^2 = 0.25, BCE = ln 2.
    # query 0, label 0 of C = 2: 0.25 * 0.25 ln2 (positive) + 0.75 * 0.25 ln2 (negative) = 0.25 ln2
    # query 1 background: two negatives 2 * 0.75 * 0.25 ln2 = 0.375 ln2
    logits = torch.zeros((2, 2))
    labels = torch.tensor([0, 2])
    assert float(sigmoid_focal_loss(logits, labels)) == pytest.approx(0.625 * LN2)
    assert float(sigmoid_focal_loss(logits, labels, avg_factor=2)) == pytest.approx(0.3125 * LN2)


def test_focal_confident_right_answer_is_nearly_free():
    logits = torch.tensor([[8.0, -8.0, -8.0]])
    assert float(sigmoid_focal_loss(logits, torch.tensor([0]))) < 1e-6
    assert float(sigmoid_focal_loss(logits, torch.tensor([1]))) > 1.0


def test_focal_gradient_direction():
    logits = torch.zeros((1, 3), requires_grad=True)
    sigmoid_focal_loss(logits, torch.tensor([2])).backward()
    assert logits.grad[0, 2] < 0
    assert (logits.grad[0, :2] > 0).all()


def test_points_l1():
    pred = torch.zeros((2, 3, 2))
    target = torch.full((2, 3, 2), 0.5)
    # 12 coordinates, 0.5 each, over 2 instances
    assert float(points_l1_loss(pred, target, avg_factor=2)) == pytest.approx(3.0)
    assert float(points_l1_loss(pred[:0], target[:0])) == 0.0


def test_direction_cosine():
    gt = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
    assert float(direction_cosine_loss(gt * 5, gt)) == pytest.approx(0.0, abs=1e-6)
    # perpendicular segments: 1 - 0 per segment; reversed: 1 - (-1) = 2 per segment
    perp = torch.tensor([[[0.0, 0.0], [0.0, 1.0], [0.0, 2.0]]])
    assert float(direction_cosine_loss(perp, gt)) == pytest.approx(2.0)
    assert float(direction_cosine_loss(gt.flip(1), gt)) == pytest.approx(4.0)
