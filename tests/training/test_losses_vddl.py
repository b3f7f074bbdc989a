"""VDDL: hand-worked values, gradient, invariances, closed vs open shapes, official variant."""
import math

import pytest
import torch

from admap.training.losses import vddl_loss, vddl_official, vddl_point_terms

E_HALF = math.exp(0.5)


def t(pts):
    return torch.tensor(pts, dtype=torch.float64)[None]


def test_straight_gt_pred_turns_at_the_end():
    # GT segments (1,0),(1,0); pred (1,0),(0,1): d0 = 0, d1 = (1 - 0)/2 = 0.5, no GT turn -> w1 = 1.
    # points: p0 = d0 = 0, p1 = (d0 + d1)/2 = 0.25, p2 = d1 = 0.5 -> 0.75
    gt = t([[0, 0], [1, 0], [2, 0]])
    pred = t([[0, 0], [1, 0], [1, 1]])
    terms, mask = vddl_point_terms(pred, gt)
    assert terms[0].tolist() == pytest.approx([0.0, 0.25, 0.5])
    assert mask.all()
    assert float(vddl_loss(pred, gt)) == pytest.approx(0.75)


def test_gt_turn_weights_the_interior_point():
    # GT turns 90 deg at p1 -> w1 = exp((1 - 0)/2) = e^0.5; pred straight: d0 = 0, d1 = 0.5.
    # p1 = 0.25 e^0.5, p2 = 0.5 (end point, weight 1) -> 0.5 + 0.25 e^0.5
    gt = t([[0, 0], [1, 0], [1, 1]])
    pred = t([[0, 0], [1, 0], [2, 0]])
    assert float(vddl_loss(pred, gt)) == pytest.approx(0.5 + 0.25 * E_HALF)


def test_reversed_prediction_costs_one_per_point_and_averages_over_instances():
    gt = torch.stack([torch.stack([torch.arange(6.0), torch.zeros(6)], -1),
                      torch.stack([torch.zeros(6), torch.arange(6.0)], -1)]).double()
    pred = gt.flip(1)
    # every segment opposite: d = 1, straight GT: w = 1 -> 6 per instance, 12 / avg_factor 2
    assert float(vddl_loss(pred, gt, avg_factor=2)) == pytest.approx(6.0)


def test_metric_scale_changes_angles():
    # in normalised units (0.1, 0.1) is 45 deg; scaled by (30, 60) it is atan(2) from the x axis
    gt = t([[0, 0], [0.1, 0.0]])
    pred = t([[0, 0], [0.1, 0.1]])
    plain = float(vddl_loss(pred, gt))
    scaled = float(vddl_loss(pred, gt, scale=(30.0, 60.0)))
    assert plain == pytest.approx(2 * (1 - math.cos(math.pi / 4)) / 2)
    assert scaled == pytest.approx(2 * (1 - 1 / math.sqrt(5)) / 2)


def test_gradient_flows_and_descends():
    g = torch.Generator().manual_seed(0)
    gt = torch.cumsum(torch.rand((3, 20, 2), generator=g, dtype=torch.float64), dim=1)
    pred = (gt + 0.3 * torch.randn(gt.shape, generator=g, dtype=torch.float64)).requires_grad_()
    loss = vddl_loss(pred, gt)
    loss.backward()
    grad = pred.grad
    assert grad.abs().sum() > 0
    assert torch.isfinite(grad).all()
    with torch.no_grad():
        stepped = pred - 1e-3 * grad / grad.norm()
        assert float(vddl_loss(stepped, gt)) < float(loss)


def test_zero_when_directions_agree_even_if_scaled():
    gt = t([[0, 0], [1, 0], [2, 1], [2, 3]])
    assert float(vddl_loss(gt * 3.0, gt)) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("mode", ["paper", "official"])
def test_translation_invariance(mode):
    g = torch.Generator().manual_seed(1)
    gt = torch.rand((4, 20, 2), generator=g, dtype=torch.float64)
    pred = torch.rand((4, 20, 2), generator=g, dtype=torch.float64)
    base = float(vddl_loss(pred, gt, mode))
    shift = torch.tensor([0.37, -0.21], dtype=torch.float64)
    assert float(vddl_loss(pred + shift, gt + shift, mode)) == pytest.approx(base, rel=1e-6)
    # only directions count: moving the prediction alone changes nothing either
    assert float(vddl_loss(pred + shift, gt, mode)) == pytest.approx(base, rel=1e-6)
    assert base > 0


SQUARE = [[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]
SQUARE_REVERSED = [[0, 0], [0, 1], [1, 1], [1, 0], [0, 0]]


def test_closed_square_hand_value():
    # every pred segment is perpendicular to its GT segment: d = 0.5 on all four segments.
    # closed: 4 distinct corners, each a 90 deg GT turn (the start corner included): 4 * 0.5 e^0.5
    # open treatment: ends weight 1 (0.5 each), 3 interior corners 0.5 e^0.5 -> 1 + 1.5 e^0.5
    gt, pred = t(SQUARE), t(SQUARE_REVERSED)
    assert float(vddl_loss(pred, gt)) == pytest.approx(2 * E_HALF)
    assert float(vddl_loss(pred, gt, closed=torch.tensor([True]))) == pytest.approx(2 * E_HALF)
    assert float(vddl_loss(pred, gt, closed=torch.tensor([False]))) == pytest.approx(1 + 1.5 * E_HALF)
    _, mask = vddl_point_terms(pred, gt)
    assert mask[0].tolist() == [True, True, True, True, False]


def test_closed_ring_does_not_depend_on_its_start_point():
    g = torch.Generator().manual_seed(2)
    angles = torch.linspace(0, 2 * math.pi, 20, dtype=torch.float64)[:-1]
    ring = torch.stack([angles.cos(), 0.5 * angles.sin()], -1)
    noisy = ring + 0.05 * torch.randn(ring.shape, generator=g, dtype=torch.float64)

    def closed_pair(shift):
        a, b = ring.roll(shift, 0), noisy.roll(shift, 0)
        return torch.cat([b, b[:1]])[None], torch.cat([a, a[:1]])[None]

    values = [float(vddl_loss(*closed_pair(s))) for s in (0, 3, 11)]
    assert values[0] > 0
    assert values == pytest.approx([values[0]] * 3, rel=1e-9)
    open_values = [float(vddl_loss(*closed_pair(s), closed=torch.tensor([False]))) for s in (0, 3, 11)]
    assert max(open_values) - min(open_values) > 1e-4


def test_official_value_has_no_gradient():
    # official: interior points only, each with the segment ending at it, x2 from the
    # weight broadcast. GT (0,0),(1,0),(1,1); pred (0,0),(0,1),(1,1): segment 0 is
    # perpendicular (0.5), GT turn at p1 -> 2 * 0.5 * e^0.5
    gt = t([[0, 0], [1, 0], [1, 1]])
    pred = t([[0, 0], [0, 1], [1, 1]]).requires_grad_()
    value = vddl_loss(pred, gt, "official")
    assert float(value) == pytest.approx(E_HALF, rel=1e-6)
    assert not value.requires_grad
    assert float(vddl_official(pred, gt, avg_factor=2)) == pytest.approx(E_HALF / 2, rel=1e-6)
    paper = vddl_loss(pred, gt, "paper")
    assert paper.requires_grad


def test_official_ignores_the_last_segment_paper_does_not():
    gt = t([[0, 0], [1, 0], [2, 0], [3, 0]])
    pred = t([[0, 0], [1, 0], [2, 0], [2, 1]])
    assert float(vddl_loss(pred, gt, "official")) == pytest.approx(0.0, abs=1e-6)
    assert float(vddl_loss(pred, gt, "paper")) > 0.5


def test_off_and_bad_mode():
    gt = t([[0, 0], [1, 0]])
    pred = t([[0, 0], [0, 1]]).requires_grad_()
    assert float(vddl_loss(pred, gt, "off").detach()) == 0.0
    with pytest.raises(ValueError, match=r"vddl mode must be one of \('paper', 'official', 'off'\), got 'bogus'"):
        vddl_loss(pred, gt, "bogus")


def test_empty_batch_is_zero_and_connected():
    pred = torch.zeros((0, 20, 2), requires_grad=True)
    loss = vddl_loss(pred, torch.zeros((0, 20, 2)))
    loss.backward()
    assert loss.item() == 0.0
