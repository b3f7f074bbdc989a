"""Targets (resampling, normalisation, equivalent orderings) and Hungarian matching."""
import itertools
import math

import numpy as np
import pytest
import torch

from admap.data import MapElement
from admap.training.matching import focal_class_cost, hungarian_match, match_cost, ordered_points_cost
from admap.training.targets import build_targets, denormalize_points, is_closed, normalize_points, orderings

PC = (-15.0, -30.0, -10.0, 15.0, 30.0, 10.0)
CLASSES = ("divider", "ped_crossing", "boundary")


def element(cls, pts):
    return MapElement(cls, np.asarray(pts, dtype=float))


def test_normalisation_round_trip():
    pts = np.array([[-15.0, -30.0], [15.0, 30.0], [0.0, 0.0], [7.5, -15.0]])
    n = normalize_points(pts, PC)
    assert n.tolist() == [[0, 0], [1, 1], [0.5, 0.5], [0.75, 0.25]]
    assert np.allclose(denormalize_points(torch.tensor(n), PC).numpy(), pts)


def test_open_polyline_targets():
    # an L of length 10 + 9 = 19 m resampled to 20 points: 1 m apart along the line
    t = build_targets([element("boundary", [[0, 0], [10, 0], [10, 9]])], CLASSES, PC, 20)
    assert t.labels.tolist() == [2]
    assert t.closed.tolist() == [False]
    assert t.perm_valid.tolist() == [[True, True]]
    metres = denormalize_points(t.points[0].double(), PC).numpy()
    steps = np.hypot(*np.diff(metres, axis=0).T)
    assert np.allclose(steps, 1.0, atol=1e-5)
    assert np.allclose(metres[[0, 10, 19]], [[0, 0], [10, 0], [10, 9]], atol=1e-5)
    assert torch.equal(t.perms[0, 1], t.perms[0, 0].flip(0))


def test_polygon_orderings_cover_every_start_both_ways():
    square = [[0, 0], [4, 0], [4, 4], [0, 4], [0, 0]]
    assert is_closed(square)
    assert not is_closed(square[:-1])
    t = build_targets([element("ped_crossing", square), element("divider", [[0, 0], [0, 5]])],
                      CLASSES, PC, 20)
    assert t.perms.shape == (2, 38, 20, 2)
    assert t.closed.tolist() == [True, False]
    assert t.perm_valid.sum(1).tolist() == [38, 2]
    rings = t.perms[0]
    assert torch.equal(rings[:, 0], rings[:, -1])
    starts = {tuple(np.round(r[0].tolist(), 6)) for r in rings}
    assert len(starts) == 19
    # each ring is the same 19-point cycle, read forward (0..18) or backward (19..37)
    base = rings[0, :-1]
    steps = torch.arange(19)
    for k in range(19):
        assert torch.equal(rings[k, :-1], base[(k + steps) % 19])
        assert torch.equal(rings[19 + k, :-1], base[(k - steps) % 19])
    # evenly spaced by arc length: point j lies 16 * j / 19 m along the 16 m perimeter
    metres = denormalize_points(rings[0].double(), PC).numpy()
    corners = np.array(square, dtype=float)
    for j, s in enumerate(np.linspace(0, 16, 20)):
        side = min(int(s // 4), 3)
        expected = corners[side] + (corners[side + 1] - corners[side]) * (s - 4 * side) / 4
        assert np.allclose(metres[j], expected, atol=1e-5)


def test_orderings_of_open_and_closed():
    line = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    assert orderings(line, False).shape == (2, 3, 2)
    ring = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    o = orderings(ring, True)
    assert o.shape == (6, 4, 2)
    assert o[3].tolist() == [[0, 0], [1, 1], [1, 0], [0, 0]]
    assert o[1].tolist() == [[1, 0], [1, 1], [0, 0], [1, 0]]


def test_empty_frame():
    t = build_targets([], CLASSES, PC, 20)
    assert t.num_gt == 0
    m = hungarian_match(torch.zeros((5, 3)), torch.rand((5, 20, 2)), t)
    assert m.num_matched == 0


def test_focal_cost_values():
    # p = sigmoid(0) = 0.5: pos = -ln(0.5) 0.25 0.25, neg = -ln(0.5) 0.75 0.25 -> cost = -0.125 ln 2
    c = focal_class_cost(torch.zeros((1, 3)), torch.tensor([1]))
    assert float(c) == pytest.approx(-0.125 * math.log(2))
    # a confident right class is cheaper than a confident wrong one
    logits = torch.tensor([[5.0, -5.0, -5.0]])
    assert float(focal_class_cost(logits, torch.tensor([0]))) < float(focal_class_cost(logits, torch.tensor([1])))


def test_points_cost_takes_the_best_ordering():
    t = build_targets([element("divider", [[-5, 0], [5, 0]])], CLASSES, PC, 20)
    pred = t.perms[0, 1][None]
    cost, order = ordered_points_cost(pred, t.perms, t.perm_valid)
    assert float(cost) == pytest.approx(0.0, abs=1e-6)
    assert int(order) == 1
    # L1 summed over points and coordinates: shifting every x by 0.01 costs 20 * 0.01
    cost, order = ordered_points_cost(t.perms[0, 0][None] + torch.tensor([0.01, 0.0]), t.perms, t.perm_valid)
    assert float(cost) == pytest.approx(0.2, abs=1e-5)
    assert int(order) == 0


def test_hand_made_assignment():
    gts = [element("divider", [[-10, -20], [-10, 20]]), element("ped_crossing",
                                                                [[2, 2], [8, 2], [8, 6], [2, 6], [2, 2]])]
    t = build_targets(gts, CLASSES, PC, 20)
    far = torch.full((20, 2), 0.95)
    reversed_divider = t.perms[0, 1] + 0.002
    ring_start_7_backwards = t.perms[1, 19 + 7]
    preds = torch.stack([far, reversed_divider, ring_start_7_backwards])
    logits = torch.full((3, 3), -2.0)
    m = hungarian_match(logits, preds, t)
    assert m.pred_idx.tolist() == [1, 2]
    assert m.gt_idx.tolist() == [0, 1]
    assert m.order_idx.tolist() == [1, 26]


def test_class_cost_breaks_geometric_ties():
    t = build_targets([element("boundary", [[0, -10], [0, 10]])], CLASSES, PC, 20)
    pts = t.perms[0, 0].expand(2, -1, -1)
    logits = torch.tensor([[3.0, -3.0, -3.0], [-3.0, -3.0, 3.0]])
    m = hungarian_match(logits, pts, t)
    assert m.pred_idx.tolist() == [1]


def test_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    gts = [element(CLASSES[i % 3], rng.uniform(-10, 10, (4, 2))) for i in range(3)]
    t = build_targets(gts, CLASSES, PC, 20)
    logits = torch.randn((5, 3), generator=g)
    pts = torch.rand((5, 20, 2), generator=g)
    cost, _ = match_cost(logits, pts, t)
    best = min(itertools.permutations(range(5), 3), key=lambda rows: sum(float(cost[r, c]) for c, r in enumerate(rows)))
    m = hungarian_match(logits, pts, t)
    got = {int(c): int(r) for r, c in zip(m.pred_idx, m.gt_idx)}
    assert [got[c] for c in range(3)] == list(best)
    # weights: cost = 2 * focal + 5 * L1
    manual = 2 * focal_class_cost(logits, t.labels) + 5 * ordered_points_cost(pts, t.perms, t.perm_valid)[0]
    assert torch.allclose(cost, manual)


def test_non_finite_cost_is_an_error():
    t = build_targets([element("divider", [[0, 0], [1, 1]])], CLASSES, PC, 20)
    with pytest.raises(ValueError, match="NaN"):
        hungarian_match(torch.zeros((2, 3)), torch.full((2, 20, 2), float("nan")), t)
