import json

import numpy as np
import pytest

from admap.data import official_format as of
from admap.data.frame import FrameError, MapElement

CLASSES = ("divider", "ped_crossing", "boundary")

# what MapTR's _format_gt / _format_bbox dump (mmcv turns numpy into lists)
OFFICIAL_GT = {"GTs": [
    {"sample_token": "tok_a", "vectors": [
        {"pts": [[0.0, -10.0], [0.5, 0.0], [1.0, 10.0]], "pts_num": 3, "cls_name": "divider", "type": 0},
        {"pts": [[-3.0, 5.0], [3.0, 5.0], [3.0, 8.0], [-3.0, 8.0], [-3.0, 5.0]], "pts_num": 5,
         "cls_name": "ped_crossing", "type": 1}]},
    {"sample_token": "tok_b", "vectors": []},
]}
OFFICIAL_RESULTS = {"meta": {"use_lidar": True, "use_camera": True, "use_radar": False, "use_map": False,
                             "use_external": True},
                    "results": [
                        {"sample_token": "tok_a", "vectors": [
                            {"pts": [[0.1, -10.0], [1.1, 10.0]], "pts_num": 2, "cls_name": "divider", "type": 0,
                             "confidence_level": 0.9},
                            {"pts": [[5.0, 0.0]], "pts_num": 1, "cls_name": "boundary", "type": 2,
                             "confidence_level": 0.5}]},
                        {"sample_token": "tok_b", "vectors": []}]}


def test_reads_the_official_gt_layout(tmp_path):
    path = tmp_path / "nuscenes_map_anns_val.json"
    path.write_text(json.dumps(OFFICIAL_GT))
    gt = of.read_gt(path, CLASSES)
    assert list(gt) == ["tok_a", "tok_b"]
    assert gt["tok_b"] == []
    a = gt["tok_a"]
    assert [e.cls for e in a] == ["divider", "ped_crossing"]
    assert a[0].score is None
    np.testing.assert_array_equal(a[1].points[-1], [-3.0, 5.0])


def test_reads_official_results_and_drops_one_point_predictions(tmp_path):
    path = tmp_path / "nuscmap_results.json"
    path.write_text(json.dumps(OFFICIAL_RESULTS))
    res = of.read_results(path, CLASSES)
    assert list(res) == ["tok_a", "tok_b"]
    assert len(res["tok_a"]) == 1
    assert res["tok_a"][0].score == pytest.approx(0.9)


def test_round_trips_both_ways(tmp_path):
    gt = of.gt_from_official(OFFICIAL_GT, CLASSES)
    assert of.gt_to_official(gt, CLASSES) == OFFICIAL_GT
    preds = {"tok_b": [MapElement("boundary", np.array([[1.0, 2.0], [3.0, 4.5]]), 0.25)],
             "tok_a": [MapElement("ped_crossing", np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]), 0.75)]}
    path = of.write_results(tmp_path / "out" / "results.json", preds, CLASSES, meta=of.modality(fusion=True))
    raw = json.loads(path.read_text())
    assert raw["meta"] == OFFICIAL_RESULTS["meta"]
    assert [r["sample_token"] for r in raw["results"]] == ["tok_b", "tok_a"]   # order kept: the evaluator zips
    assert raw["results"][1]["vectors"][0] == {"pts": [[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]], "pts_num": 3,
                                               "cls_name": "ped_crossing", "type": 1, "confidence_level": 0.75}
    back = of.read_results(path, CLASSES)
    assert list(back) == ["tok_b", "tok_a"]
    for t in preds:
        assert [(e.cls, e.score) for e in back[t]] == [(e.cls, e.score) for e in preds[t]]
        np.testing.assert_array_equal(back[t][0].points, preds[t][0].points)
    gpath = of.write_gt(tmp_path / "gt.json", gt, CLASSES)
    assert json.loads(gpath.read_text()) == OFFICIAL_GT


def test_results_keyed_by_token_are_read():
    obj = {"meta": {}, "results": {"tok": {"vectors": OFFICIAL_RESULTS["results"][0]["vectors"]}}}
    assert [e.cls for e in of.results_from_official(obj, CLASSES)["tok"]] == ["divider"]


@pytest.mark.parametrize(("mutate", "field"), [
    (lambda o: o.pop("GTs"), "GTs"),
    (lambda o: o["GTs"][0]["vectors"][0].update(type=1), "vectors[0].cls_name"),
    (lambda o: o["GTs"][0]["vectors"][0].update(type=7), "vectors[0].type"),
    (lambda o: o["GTs"][0]["vectors"][0].update(pts=[[1.0, 2.0]]), "vectors[0].points"),
    (lambda o: o["GTs"][0]["vectors"][0].update(pts="nope"), "vectors[0].pts"),
    (lambda o: o["GTs"][1].update(sample_token="tok_a"), "GTs[1].sample_token"),
    (lambda o: o["GTs"][1].pop("vectors"), "GTs[1]"),
])
def test_bad_gt_names_the_field(mutate, field):
    obj = json.loads(json.dumps(OFFICIAL_GT))
    mutate(obj)
    with pytest.raises(FrameError) as err:
        of.gt_from_official(obj, CLASSES)
    assert field in str(err.value)


def test_bad_results_name_the_field(tmp_path):
    obj = json.loads(json.dumps(OFFICIAL_RESULTS))
    obj["results"][0]["vectors"][0]["confidence_level"] = "high"
    with pytest.raises(FrameError, match=r"results\[0\]\.vectors\[0\]\.confidence_level"):
        of.results_from_official(obj, CLASSES)
    with pytest.raises(FrameError, match="a prediction needs a score"):
        of.results_to_official({"t": [MapElement("divider", np.zeros((2, 2)))]}, CLASSES)
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(FrameError, match=r"broken\.json: the results file is not valid JSON"):
        of.read_results(tmp_path / "broken.json")
