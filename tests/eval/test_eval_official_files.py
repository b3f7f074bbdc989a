"""``python -m admap.eval`` scores the research code's own files: the submission JSON and
``nuscenes_map_anns_val.json`` (the fixture's, written by the official ``_format_gt``)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from admap.data.official_format import read_gt, results_to_official
from admap.eval.__main__ import main as eval_main
from tests import REPO

GT = REPO / "tests" / "fixtures" / "data_nuscenes" / "data" / "nuscenes_map_anns_val.json"


def _predictions(shift: float):
    """The GT polylines moved by ``shift`` m along x, scored 0.9, as scored map elements."""
    from admap.data.frame import MapElement

    gt = read_gt(GT)
    offset = np.array([shift, 0.0])
    return {t: [MapElement(e.cls, np.asarray(e.points) + offset, 0.9 - 0.01 * i) for i, e in enumerate(els)]
            for t, els in gt.items()}


def _package_layout(frames, scored: bool) -> dict:
    return {"frames": [{"id": t, "elements": [{"class": e.cls, "points": np.asarray(e.points).tolist(),
                                                **({"score": e.score} if scored else {})} for e in els]}
                       for t, els in frames.items()]}


@pytest.mark.parametrize("shift", [0.0, 0.7])
def test_official_files_score_as_the_package_layout(tmp_path, shift, capsys):
    pred = _predictions(shift)
    (tmp_path / "nuscmap_results.json").write_text(json.dumps(results_to_official(pred)))
    (tmp_path / "pred.json").write_text(json.dumps(_package_layout(pred, True)))
    (tmp_path / "gt.json").write_text(json.dumps(_package_layout(read_gt(GT), False)))
    assert eval_main([str(tmp_path / "nuscmap_results.json"), str(GT), "--json", str(tmp_path / "a.json")]) == 0
    out = capsys.readouterr().out
    assert "(official submission JSON, 3 samples)" in out
    assert "(official GT annotations, 3 samples)" in out
    assert eval_main([str(tmp_path / "pred.json"), str(tmp_path / "gt.json"), "--json", str(tmp_path / "b.json")]) == 0
    a, b = (json.loads((tmp_path / n).read_text()) for n in ("a.json", "b.json"))
    assert a.pop("layouts") == {"pred": "official submission JSON", "gt": "official GT annotations"}
    assert b.pop("layouts") == {"pred": "admap frames JSON", "gt": "admap frames JSON"}
    assert a == b
    if shift == 0.0:
        assert a["mAP"] == pytest.approx(1.0)
    else:
        assert a["AP"]["divider"]["0.5"] < 1.0
        assert a["mAP"] < 1.0


def test_the_module_entry_point_reads_official_files(tmp_path):
    (tmp_path / "res.json").write_text(json.dumps(results_to_official(_predictions(0.0))))
    r = subprocess.run([sys.executable, "-m", "admap.eval", str(tmp_path / "res.json"), str(GT)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "mAP 1.0000" in r.stdout
    assert "official GT annotations" in r.stdout


def test_wrong_layouts_are_named(tmp_path, capsys):
    (tmp_path / "res.json").write_text(json.dumps(results_to_official(_predictions(0.0))))
    assert eval_main([str(GT), str(GT)]) == 2
    err = capsys.readouterr().err
    assert 'pred ' in err
    assert 'expected {"frames": [...]} (admap) or {"results": [...]} (official submission JSON), ' \
        "got keys ['GTs']" in err
    assert eval_main([str(tmp_path / "res.json"), str(tmp_path / "res.json")]) == 2
    assert '{"GTs": [...]}' in capsys.readouterr().err
    bad = json.loads(GT.read_text())
    bad["GTs"][0]["vectors"][0]["type"] = 7
    (tmp_path / "bad_gt.json").write_text(json.dumps(bad))
    assert eval_main([str(tmp_path / "res.json"), str(tmp_path / "bad_gt.json")]) == 2
    assert "GTs[0].vectors[0].type: expected a class index 0..2, got 7" in capsys.readouterr().err
