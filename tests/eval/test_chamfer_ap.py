"""Chamfer AP on cases whose answer is worked out by hand (comments give the arithmetic)."""
import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from admap.data import FrameError, MapElement
from admap.eval import (
    HAVE_SHAPELY,
    average_precision,
    buffer_pairs,
    chamfer_distance,
    evaluate,
    match_frame,
    parse_frames,
    resample_polyline,
)
from admap.eval.__main__ import main as eval_main
from admap.eval.chamfer_ap import _sample_pred
from admap.eval.polylines import chamfer_pairs

BACKENDS = ["shapely", "fallback"] if HAVE_SHAPELY else ["fallback"]


def line(x0, y0, x1, y1):
    return np.array([[x0, y0], [x1, y1]], dtype=float)


def gt(cls, pts):
    return MapElement(cls, np.asarray(pts, dtype=float))


def pred(cls, pts, score):
    return MapElement(cls, np.asarray(pts, dtype=float), score)


def ap_of(report, cls):
    return report["AP"][cls]


# three GT elements of one frame, 10 m long and far apart
GTS = [gt("divider", line(-10, -5, -10, 5)), gt("ped_crossing", line(0, -5, 0, 5)),
       gt("boundary", line(10, -5, 10, 5))]


@pytest.mark.parametrize("backend", BACKENDS)
def test_perfect(backend):
    r = evaluate({"a": [pred(e.cls, e.points, 0.9) for e in GTS]}, {"a": GTS}, backend=backend)
    assert r["mAP"] == 1.0
    assert r["mAP_classes_with_gt"] == 1.0
    assert all(v == 1.0 for c in r["AP"].values() for v in c.values())
    assert r["ACD"] == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_shift_by_0_7_m(backend):
    # parallel 10 m segments 0.7 m apart: each resampled point is 0.7 m from its partner -> CD = 0.7.
    # TP at 1.0 and 1.5 m, FP at 0.5 m: AP = 0, 1, 1 -> class AP 2/3, mAP 2/3.
    r = evaluate({"a": [pred(e.cls, e.points + np.array([0.7, 0.0]), 0.9) for e in GTS]}, {"a": GTS}, backend=backend)
    for c in ("divider", "ped_crossing", "boundary"):
        assert ap_of(r, c) == {"0.5": 0.0, "1.0": 1.0, "1.5": 1.0}
        assert r["AP_class"][c] == pytest.approx(2 / 3)
        assert r["ACD_per_class"][c]["0.5"] is None
        assert r["ACD_per_class"][c]["1.0"] == pytest.approx(0.7)
    assert r["mAP"] == pytest.approx(2 / 3)
    assert r["ACD"] == pytest.approx(0.7)


@pytest.mark.parametrize("backend", BACKENDS)
def test_duplicate(backend):
    # GTs g1, g2. Preds by score: 0.9 on g1 (TP), 0.8 copy of g1 (FP, g1 taken), 0.7 on g2 (TP).
    # recall 1/2, 1/2, 1; precision 1, 1/2, 2/3; envelope 1, 2/3, 2/3.
    # AP = 1/2 * 1 + 1/2 * 2/3 = 5/6 at every threshold.
    g = [gt("divider", line(0, 0, 0, 10)), gt("divider", line(5, 0, 5, 10))]
    p = [pred("divider", line(0, 0, 0, 10), 0.9), pred("divider", line(0, 0, 0, 10), 0.8),
         pred("divider", line(5, 0, 5, 10), 0.7)]
    r = evaluate({"a": p}, {"a": g}, backend=backend)
    assert all(v == pytest.approx(5 / 6) for v in ap_of(r, "divider").values())
    # reported mAP counts the two classes without GT as AP 0; the printed one skips them
    assert r["mAP"] == pytest.approx(5 / 18)
    assert r["mAP_classes_with_gt"] == pytest.approx(5 / 6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_missed(backend):
    # two GTs, one found perfectly: recall stops at 1/2 with precision 1 -> AP 0.5
    g = [gt("boundary", line(0, 0, 0, 10)), gt("boundary", line(8, 0, 8, 10))]
    r = evaluate({"a": [pred("boundary", line(0, 0, 0, 10), 0.5)]}, {"a": g}, backend=backend)
    assert all(v == 0.5 for v in ap_of(r, "boundary").values())


@pytest.mark.parametrize("backend", BACKENDS)
def test_mixed_classes(backend):
    # divider: perfect (AP 1). ped_crossing: GT present, predicted with the wrong class -> AP 0.
    # boundary: no GT, only that wrong-class prediction -> AP 0 (a class without GT scores 0).
    # reported mAP = (1 + 0 + 0) / 3; classes with GT only = (1 + 0) / 2.
    g = {"a": [gt("divider", line(0, 0, 0, 10)), gt("ped_crossing", [[3, 0], [6, 0], [6, 3], [3, 3], [3, 0]])]}
    p = {"a": [pred("divider", line(0, 0, 0, 10), 0.6),
               pred("boundary", [[3, 0], [6, 0], [6, 3], [3, 3], [3, 0]], 0.9)]}
    r = evaluate(p, g, backend=backend)
    assert r["AP_class"] == {"divider": 1.0, "ped_crossing": 0.0, "boundary": 0.0}
    assert r["mAP"] == pytest.approx(1 / 3)
    assert r["mAP_classes_with_gt"] == pytest.approx(1 / 2)
    assert r["counts"]["boundary"] == {"gt": 0, "pred": 1}


@pytest.mark.parametrize("backend", BACKENDS)
def test_score_order_decides_and_no_fallback_to_second_nearest(backend):
    g = [gt("divider", line(0, 0, 0, 10))]
    # high score 0.7 m off, low score exact. At 0.5 m: FP then TP -> recall 0,1 precision 0,1/2 -> AP 1/2.
    # At 1.0 m the high one takes the GT, the exact one is a duplicate FP -> AP 1.
    p = [pred("divider", line(0.7, 0, 0.7, 10), 0.9), pred("divider", line(0, 0, 0, 10), 0.8)]
    r = evaluate({"a": p}, {"a": g}, backend=backend)
    assert ap_of(r, "divider") == {"0.5": 0.5, "1.0": 1.0, "1.5": 1.0}
    # two GTs 1.2 m apart; the 2nd pred's nearest GT is the one already taken -> FP (no fallback
    # to the other GT 1.0 m away): recall 1/2 -> AP 1/2 at every threshold
    g2 = [gt("divider", line(0, 0, 0, 10)), gt("divider", line(1.2, 0, 1.2, 10))]
    p2 = [pred("divider", line(0.1, 0, 0.1, 10), 0.9), pred("divider", line(0.2, 0, 0.2, 10), 0.8)]
    r = evaluate({"a": p2}, {"a": g2}, backend=backend)
    assert all(v == 0.5 for v in ap_of(r, "divider").values())


@pytest.mark.parametrize("backend", BACKENDS)
def test_flat_caps_keep_end_to_end_pieces_apart(backend):
    # collinear 0.2 m pieces with a 0.3 m gap: CD = 0.4 (< 0.5) but flat-capped 2 m buffers do
    # not reach across the gap, so the pair is never a candidate -> FP everywhere.
    a, b = line(0, 0, 0, 0.2), line(0, 0.5, 0, 0.7)
    assert chamfer_distance(resample_polyline(a), resample_polyline(b)) == pytest.approx(0.4)
    r = evaluate({"a": [pred("divider", b, 0.9)]}, {"a": [gt("divider", a)]}, backend=backend)
    assert all(v == 0.0 for v in ap_of(r, "divider").values())
    # side by side 3.9 m apart the buffers overlap (2 + 2 > 3.9): a candidate, but CD 3.9 -> FP
    assert len(buffer_pairs(resample_polyline(line(3.9, 0, 3.9, 10))[None],
                            resample_polyline(line(0, 0, 0, 10))[None], backend=backend)) == 1
    assert len(buffer_pairs(resample_polyline(line(4.1, 0, 4.1, 10))[None],
                            resample_polyline(line(0, 0, 0, 10))[None], backend=backend)) == 0


def test_frames_are_pooled_per_class():
    # frame a: one FP (score 0.9) and no GT; frame b: one TP (0.8). Pooled: FP, TP -> AP 1/2.
    g = {"a": [], "b": [gt("divider", line(0, 0, 0, 10))]}
    p = {"a": [pred("divider", line(0, 0, 0, 10), 0.9)], "b": [pred("divider", line(0, 0, 0, 10), 0.8)]}
    assert all(v == 0.5 for v in ap_of(evaluate(p, g), "divider").values())


def test_average_precision_by_hand():
    assert average_precision(np.array([True, False, True]), np.array([3.0, 2.0, 1.0]), 2) == pytest.approx(5 / 6)
    assert average_precision(np.array([False, True]), np.array([2.0, 1.0]), 1) == pytest.approx(0.5)
    # envelope: precision 1/2 at recall 1/3 is lifted to 3/5 (reached later at recall 1)
    tp = np.array([False, True, False, True, True])
    assert average_precision(tp, -np.arange(5.0), 3) == pytest.approx(3 / 5)
    assert average_precision(np.array([False, False]), np.array([1.0, 0.5]), 0) == 0.0
    assert average_precision(np.zeros(0, bool), np.zeros(0), 4) == 0.0


def test_match_frame_is_greedy_by_score():
    cd = np.array([[0.2, np.inf], [0.1, 0.3], [np.inf, np.inf]])
    # order by score: pred 1 (0.9) takes gt 0; pred 0 (0.8) nearest gt 0 is taken -> FP; pred 2 no candidate
    assert match_frame(cd, np.array([0.8, 0.9, 0.7]), 0.5).tolist() == [-1, 0, -1]


def test_resampling():
    p = resample_polyline(np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 1.0]]))
    assert p.shape == (100, 2)
    assert np.allclose(p[0], [0, 0])
    assert np.allclose(p[-1], [3, 1])
    arc = np.where(p[:, 1] > 0, 3.0 + p[:, 1], p[:, 0])
    assert np.allclose(arc, np.linspace(0, 4, 100), atol=1e-12)
    assert np.allclose(resample_polyline(np.array([[1.0, 2.0], [1.0, 2.0]])), [1.0, 2.0])
    uneven = np.concatenate([np.zeros((99, 2)), [[0.0, 5.0]]])
    assert np.array_equal(_sample_pred(uneven), uneven)


@pytest.mark.parametrize(("dim", "seed", "n_pred", "n_gt", "chunk"), [(2, 1, 7, 4, 5), (3, 2, 5, 3, 4)],
                         ids=["2d", "3d"])
def test_chamfer_is_bitwise_the_reference_formula(dim, seed, n_pred, n_gt, chunk):
    # reference: dist = scipy cdist; (dist.min(-1).mean() + dist.min(-2).mean()) / 2
    rng = np.random.default_rng(seed)
    preds, gts = rng.normal(0, 5, (n_pred, 100, dim)), rng.normal(0, 5, (n_gt, 100, dim))
    pairs = np.array([(i, j) for i in range(n_pred) for j in range(n_gt)])
    want = [(cdist(preds[i], gts[j]).min(-1).mean() + cdist(preds[i], gts[j]).min(-2).mean()) / 2 for i, j in pairs]
    assert chamfer_pairs(preds, gts, pairs, chunk=chunk).tolist() == want
    assert chamfer_distance(preds[0], gts[0]) == pytest.approx(want[0], abs=1e-12)


def test_jitter_is_zero_for_exact_and_positive_for_zigzag():
    g = [gt("divider", line(0, 0, 0, 19))]
    zig = np.stack([np.where(np.arange(20) % 2, 0.3, -0.3), np.arange(20.0)], -1)
    r = evaluate({"a": [pred("divider", line(0, 0, 0, 19), 0.9)]}, {"a": g})
    assert r["jitter"]["divider"]["turning_deg"] == 0.0
    assert r["jitter"]["divider"]["energy"] == 0.0
    r = evaluate({"a": [pred("divider", zig, 0.9)]}, {"a": g})
    j = r["jitter"]["divider"]
    # each interior vertex turns by 2 * atan(0.6 / 1) = 61.9 deg; second difference 1.2 m -> energy 1.44
    assert j["pairs"] == 1
    assert j["turning_deg"] == pytest.approx(2 * np.degrees(np.arctan(0.6)), rel=1e-6)
    assert j["energy"] == pytest.approx(1.44, rel=1e-6)
    assert j["energy_gt"] == 0.0


def test_parse_errors():
    with pytest.raises(FrameError, match="frames"):
        parse_frames({"elements": []}, with_scores=True)
    with pytest.raises(FrameError, match="score"):
        parse_frames({"frames": [{"id": "a", "elements": [{"class": "divider", "points": [[0, 0], [1, 1]]}]}]}, True)
    with pytest.raises(FrameError, match="duplicate"):
        parse_frames({"frames": [{"id": "a", "elements": []}, {"id": "a", "elements": []}]}, False)
    with pytest.raises(FrameError, match="lane"):
        parse_frames({"frames": [{"id": "a", "elements": [{"class": "lane", "points": [[0, 0], [1, 1]]}]}]}, False)
    kept = parse_frames({"frames": [{"id": "a", "elements": [
        {"class": "divider", "score": 0.5, "points": [[0, 0]]},
        {"class": "divider", "score": 0.4, "points": [[0, 0], [1, 0]]}]}]}, True)
    assert len(kept["a"]) == 1
    with pytest.raises(FrameError, match="missing predictions"):
        evaluate({"a": []}, {"a": [], "b": []})


def _write(tmp_path):
    gt_obj = {"frames": [{"id": "f0", "elements": [{"class": "divider", "points": [[0, 0], [0, 10]]},
                                                   {"class": "boundary", "points": [[5, 0], [5, 10]]}]}]}
    pred_obj = {"frames": [{"id": "f0", "elements": [
        {"class": "divider", "score": 0.9, "points": [[0.7, 0], [0.7, 10]]},
        {"class": "boundary", "score": 0.8, "points": [[5, 0], [5, 10]]}]}]}
    (tmp_path / "gt.json").write_text(json.dumps(gt_obj))
    (tmp_path / "pred.json").write_text(json.dumps(pred_obj))


def test_cli_in_process(tmp_path, capsys):
    _write(tmp_path)
    assert eval_main([str(tmp_path / "pred.json"), str(tmp_path / "gt.json"), "--json", str(tmp_path / "r.json")]) == 0
    r = json.loads((tmp_path / "r.json").read_text())
    assert set(r) >= {"mAP", "AP", "ACD", "jitter"}
    assert r["AP"]["divider"] == {"0.5": 0.0, "1.0": 1.0, "1.5": 1.0}
    assert r["mAP"] == pytest.approx((2 / 3 + 0 + 1) / 3)
    assert "mAP 0.5556" in capsys.readouterr().out
    (tmp_path / "bad.json").write_text('{"frames": [{"id": "zz", "elements": []}]}')
    assert eval_main([str(tmp_path / "bad.json"), str(tmp_path / "gt.json")]) == 2


def test_cli_module_entry_point(tmp_path):
    _write(tmp_path)
    r = subprocess.run([sys.executable, "-m", "admap.eval", str(tmp_path / "pred.json"), str(tmp_path / "gt.json"),
                        "--backend", "fallback"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "mAP 0.5556" in r.stdout
    assert "buffers: fallback" in r.stdout
