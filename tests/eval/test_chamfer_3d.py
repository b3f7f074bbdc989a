"""3-D elements (the AV2 3-D configs) and the centerline class through the evaluation, the
element checks and the pictures."""
import numpy as np
import pytest

from admap.data import FrameError, MapElement
from admap.data.synthetic import generate_frame
from admap.eval import HAVE_SHAPELY, evaluate, resample_polyline

BACKENDS = ["shapely", "fallback"] if HAVE_SHAPELY else ["fallback"]


def line3(x, z0, z1):
    return np.array([[x, -5.0, z0], [x, 5.0, z1]])


GTS = [MapElement("divider", line3(-10, 0.0, 0.0)), MapElement("centerline", line3(0, 0.5, 1.5)),
       MapElement("boundary", line3(10, -1.0, -1.0))]
CLASSES = ("divider", "ped_crossing", "boundary", "centerline")


@pytest.mark.parametrize("backend", BACKENDS)
def test_height_offset_counts_in_the_chamfer_distance(backend):
    # same (x, y), 0.8 m higher: planar buffers intersect, CD = 0.8 -> FP at 0.5 m, TP at 1.0 / 1.5 m
    preds = [MapElement(e.cls, e.points + np.array([0.0, 0.0, 0.8]), 0.9) for e in GTS]
    r = evaluate({"a": preds}, {"a": GTS}, classes=CLASSES, backend=backend)
    for c in ("divider", "boundary", "centerline"):
        assert r["AP"][c] == {"0.5": 0.0, "1.0": 1.0, "1.5": 1.0}
        want = 0.8 if c != "centerline" else None  # the sloped centerline's nearest points lie off-diagonal
        got = r["ACD_per_class"][c]["1.0"]
        assert got == pytest.approx(want) if want else 0.5 < got < 0.8
    assert r["counts"]["ped_crossing"] == {"gt": 0, "pred": 0}
    exact = evaluate({"a": [MapElement(e.cls, e.points, 0.9) for e in GTS]}, {"a": GTS}, classes=CLASSES,
                     backend=backend)
    assert exact["mAP_classes_with_gt"] == 1.0
    assert exact["ACD"] == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_buffers_are_planar(backend):
    # 3 m above the GT: far in 3-D, but the 2 m planar buffers intersect, so the pair is scored (and misses)
    r = evaluate({"a": [MapElement("divider", GTS[0].points + np.array([0.0, 0.0, 3.0]), 0.9)]}, {"a": GTS[:1]},
                 classes=("divider",), backend=backend)
    assert r["AP"]["divider"] == {"0.5": 0.0, "1.0": 0.0, "1.5": 0.0}
    assert r["counts"]["divider"] == {"gt": 1, "pred": 1}


def test_resampling_keeps_z():
    p = resample_polyline(np.array([[0.0, 0.0, 0.0], [0.0, 10.0, 2.0]]), 11)
    assert p.shape == (11, 3)
    assert np.allclose(p[:, 1], np.arange(11.0))
    assert np.allclose(p[:, 2], np.arange(11.0) / 5)


def test_mixed_coordinate_counts_are_refused():
    flat = [MapElement("divider", GTS[0].points[:, :2])]
    with pytest.raises(FrameError, match="same number of coordinates") as e:
        evaluate({"a": [MapElement("divider", GTS[0].points, 0.5)]}, {"a": flat})
    assert e.value.field == "points"


def test_element_checks():
    assert MapElement.from_json({"class": "centerline", "points": [[0, 0, 1], [1, 1, 2]]}).points.shape == (2, 3)
    for bad, field in (({"class": "divider", "points": [[0, 0, 0, 0], [1, 1, 1, 1]]}, "el.points"),
                       ({"class": "lane", "points": [[0, 0], [1, 1]]}, "el.class")):
        with pytest.raises(FrameError) as e:
            MapElement.from_json(bad, "el")
        assert e.value.field == field


def test_picture_of_3d_predictions_with_centerlines(tmp_path):
    from admap.viz import render

    frame = generate_frame(0)
    preds = [MapElement(e.cls, e.points, 0.9) for e in GTS]
    fig = render(frame, preds, out=tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 10_000
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == list(CLASSES)
