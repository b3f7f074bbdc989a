"""Seeded randomized property tests of the chamfer-AP evaluation (hypothesis is not installed)."""
import numpy as np
import pytest

from admap.data import MAP_CLASSES, MapElement
from admap.eval import HAVE_SHAPELY, buffer_pairs, chamfer_distance, evaluate, resample_polyline
from admap.eval.buffers import buffer_pieces

SEEDS = range(6)


def random_polyline(rng):
    n = int(rng.integers(2, 7))
    heading = rng.uniform(0, 2 * np.pi)
    p = [rng.uniform([-14, -28], [14, 28])]
    for _ in range(n - 1):
        heading += rng.normal(0, 0.5)
        p.append(p[-1] + rng.uniform(2, 6) * np.array([np.cos(heading), np.sin(heading)]))
    return np.array(p)


def random_case(rng, frames=4):
    gts, preds = {}, {}
    for f in range(frames):
        g, p = [], []
        for _ in range(int(rng.integers(0, 7))):
            e = MapElement(str(rng.choice(MAP_CLASSES)), random_polyline(rng))
            g.append(e)
            if rng.random() < 0.8:
                noisy = resample_polyline(e.points, 20) + rng.normal(0, rng.uniform(0, 0.8), (20, 2))
                p.append(MapElement(e.cls, noisy, float(rng.uniform(0.05, 1.0))))
        for _ in range(int(rng.integers(0, 4))):
            p.append(MapElement(str(rng.choice(MAP_CLASSES)), random_polyline(rng), float(rng.uniform(0.05, 1.0))))
        gts[f"f{f}"], preds[f"f{f}"] = g, p
    return preds, gts


def aps(report):
    return np.array([[report["AP"][c][t] for t in ("0.5", "1.0", "1.5")] for c in MAP_CLASSES])


@pytest.mark.parametrize("seed", SEEDS)
def test_ap_bounded_and_monotone_in_threshold(seed):
    preds, gts = random_case(np.random.default_rng(seed))
    a = aps(evaluate(preds, gts))
    assert np.all((a >= 0) & (a <= 1))
    assert np.all(np.diff(a, axis=1) >= -1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_invariant_to_order_direction_and_rigid_motion(seed):
    rng = np.random.default_rng(100 + seed)
    preds, gts = random_case(rng)
    base = evaluate(preds, gts)
    ids = list(gts)[::-1]
    shuffled = evaluate({i: preds[i][::-1] for i in ids}, {i: gts[i][::-1] for i in ids})
    assert np.allclose(aps(shuffled), aps(base))
    flipped = {i: [MapElement(e.cls, e.points[::-1], e.score) for e in v] for i, v in preds.items()}
    assert np.allclose(aps(evaluate(flipped, gts)), aps(base))
    a = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    shift = rng.uniform(-50, 50, 2)

    def move(frames):
        return {i: [MapElement(e.cls, e.points @ rot.T + shift, e.score) for e in v] for i, v in frames.items()}

    moved = evaluate(move(preds), move(gts))
    assert np.allclose(aps(moved), aps(base))


@pytest.mark.parametrize("seed", SEEDS)
def test_perfect_predictions_score_one_whatever_the_scores(seed):
    rng = np.random.default_rng(200 + seed)
    _, gts = random_case(rng)
    preds = {i: [MapElement(e.cls, e.points, float(rng.random())) for e in v] for i, v in gts.items()}
    r = evaluate(preds, gts)
    for c in MAP_CLASSES:
        want = 1.0 if r["counts"][c]["gt"] else 0.0
        assert all(v == want for v in r["AP"][c].values())


@pytest.mark.parametrize("seed", SEEDS)
def test_false_positives_never_help(seed):
    rng = np.random.default_rng(300 + seed)
    preds, gts = random_case(rng)
    base = aps(evaluate(preds, gts))
    far = random_polyline(rng) + 500.0
    low = {i: v + [MapElement(c, far, 0.0) for c in MAP_CLASSES] for i, v in preds.items()}
    assert np.allclose(aps(evaluate(low, gts)), base)
    high = {i: v + [MapElement(c, far, 2.0) for c in MAP_CLASSES] for i, v in preds.items()}
    assert np.all(aps(evaluate(high, gts)) <= base + 1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_chamfer_symmetric_and_bounded_by_hausdorff(seed):
    rng = np.random.default_rng(400 + seed)
    a, b = resample_polyline(random_polyline(rng)), resample_polyline(random_polyline(rng))
    assert chamfer_distance(a, b) == pytest.approx(chamfer_distance(b, a), abs=1e-12)
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    assert chamfer_distance(a, b) <= max(d.min(0).max(), d.min(1).max()) + 1e-12
    assert chamfer_distance(a, a) == 0.0


def test_fallback_buffers_agree_with_shapely():
    if not HAVE_SHAPELY:
        pytest.fail("shapely >= 2 is a declared dependency of the evaluation")
    import shapely

    rng = np.random.default_rng(7)
    agree, total = 0, 0
    for _ in range(150):
        a = resample_polyline(np.cumsum(rng.normal(0, 1.5, (int(rng.integers(2, 8)), 2)), 0))
        b = resample_polyline(np.cumsum(rng.normal(0, 1.5, (int(rng.integers(2, 8)), 2)), 0) + rng.normal(0, 4, 2))
        s = len(buffer_pairs(a[None], b[None], backend="shapely"))
        f = len(buffer_pairs(a[None], b[None], backend="fallback"))
        agree += s == f
        total += 1
    assert agree >= 0.98 * total
    # the union of the convex pieces is the GEOS buffer (up to GEOS's 1% input simplification)
    line = np.array([[0.0, 0.0], [5.0, 0.0], [5.5, 4.0], [1.0, 1.0]])
    geos = shapely.buffer(shapely.LineString(line), 2.0, cap_style="flat", join_style="mitre")
    union = shapely.unary_union([shapely.Polygon(p).buffer(0) for p in buffer_pieces(line, 2.0)])
    assert geos.symmetric_difference(union).area < 1e-6 * geos.area
