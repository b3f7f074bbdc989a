"""Pictures: projection geometry, the rendered PNG, the CLI."""
import json

import numpy as np
import pytest
from PIL import Image

from admap.data import CAMERA_NAMES, MapElement
from admap.viz import CLASS_COLORS, densify, project_polyline, render
from admap.viz import main as viz_main
from tests.data.test_frame import small_frame


@pytest.fixture(scope="module")
def frame():
    f = small_frame(h=900, w=1600)
    for n in CAMERA_NAMES:
        f.intrinsics[n] = np.array([[1000.0, 0, 800], [0, 1000.0, 450], [0, 0, 1]])
        f.images[n] = np.full((900, 1600, 3), 90, np.uint8)
    return f


def test_ground_point_projects_where_expected(frame):
    # lidar (x right, y forward) -> ego: lidar (0, y) is ego (0.94 + y, 0); CAM_FRONT sits at ego
    # (1, 0, 1.5) looking along +x: a ground point d m ahead is at depth d, 1.5 m below the axis.
    runs = project_polyline(frame, "CAM_FRONT", np.array([[0.0, 10.06], [0.0, 20.06]]))
    assert len(runs) == 1
    u, v = runs[0][0]
    assert u == pytest.approx(800, abs=1e-6)
    assert v == pytest.approx(450 + 1000 * 1.5 / 10.0, abs=1e-6)
    u, v = runs[0][-1]
    assert v == pytest.approx(450 + 1000 * 1.5 / 20.0, abs=1e-6)


def test_points_behind_the_camera_are_skipped(frame):
    through = np.array([[2.0, -20.0], [2.0, 20.0]])
    runs = project_polyline(frame, "CAM_FRONT", through)
    assert len(runs) == 1
    assert np.all(runs[0][:, 1] > 450)
    assert project_polyline(frame, "CAM_FRONT", np.array([[2.0, -20.0], [2.0, -5.0]])) == []
    back = project_polyline(frame, "CAM_BACK", through)
    assert len(back) == 1
    assert np.all(back[0][:, 1] > 450)


def test_densify_bounds_segment_length():
    p = densify(np.array([[0.0, 0.0], [0.0, 3.2], [1.0, 3.2]]), step=0.5)
    assert np.allclose(p[0], [0, 0])
    assert np.allclose(p[-1], [1, 3.2])
    assert np.linalg.norm(np.diff(p, axis=0), axis=1).max() <= 0.5 + 1e-12


def _has_color(png, hex_color, tol=30, min_pixels=200):
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    rgb = np.array([int(hex_color[i:i + 2], 16) for i in (1, 3, 5)])
    return int((np.abs(img - rgb).max(-1) < tol).sum()) >= min_pixels


def test_render_draws_gt_and_predictions(frame, tmp_path):
    preds = [MapElement("boundary", np.array([[4.0, -20.0], [4.0, 25.0]]), 0.8),
             MapElement("boundary", np.array([[-4.0, -20.0], [-4.0, 25.0]]), 0.1)]
    out = tmp_path / "v.png"
    fig = render(frame, preds, score_threshold=0.3, out=out)
    assert "1 predictions" in fig._suptitle.get_text()
    img = Image.open(out)
    assert img.format == "PNG"
    assert img.size == (1950, 660)
    for cls in ("divider", "ped_crossing", "boundary"):
        assert _has_color(out, CLASS_COLORS[cls]), cls
    gt_only = tmp_path / "g.png"
    render(frame, None, out=gt_only)
    assert not _has_color(gt_only, CLASS_COLORS["boundary"])


def test_cli(frame, tmp_path):
    frame.save(tmp_path / "tiny")
    pred = {"frames": [{"id": "tiny", "elements": [
        {"class": "divider", "score": 0.9, "points": [[0.5, -10], [0.5, 10]]}]}]}
    (tmp_path / "p.json").write_text(json.dumps(pred))
    out = tmp_path / "o.png"
    assert viz_main([str(tmp_path / "tiny"), "--pred", str(tmp_path / "p.json"), "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
    assert viz_main([str(tmp_path / "missing"), "--out", str(out)]) == 2
    (tmp_path / "p2.json").write_text(json.dumps({"frames": [{"id": "a", "elements": []},
                                                             {"id": "b", "elements": []}]}))
    assert viz_main([str(tmp_path / "tiny"), "--pred", str(tmp_path / "p2.json"), "--out", str(out)]) == 2
