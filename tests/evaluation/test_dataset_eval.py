"""``python -m admap.evaluate`` and :mod:`admap.evaluation.dataset_eval` on a tiny official-layout nuScenes set."""
import json

import numpy as np
import pytest

from admap import evaluate as cli
from admap.data.official_format import read_results
from admap.deploy import runtime
from admap.evaluation.dataset_eval import evaluate_source
from admap.evaluation.frame_runner import FRAME_PHASES, open_model
from admap.evaluation.journal import journal_path
from admap.evaluation.sources import frames_source, nuscenes_source, synthetic_source
from tests.data.tiny_datasets import shared_nuscenes, synthetic_frames


@pytest.fixture(scope="module")
def tiny():
    return shared_nuscenes()


@pytest.fixture(scope="module")
def as_frames(fusion_model, tiny):
    """The tiny set's frames evaluated as in-memory synthetic frames (the reference)."""
    return evaluate_source(fusion_model, frames_source(tiny.frames), threads=1, progress=False)


def _same_predictions(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for fid in a:
        assert [(e.cls, e.score) for e in a[fid]] == [(e.cls, e.score) for e in b[fid]]
        for x, y in zip(a[fid], b[fid]):
            np.testing.assert_allclose(x.points, y.points, atol=1e-4)


def test_dataset_evaluation_equals_the_synthetic_frames(fusion_model, tiny, as_frames):
    _, cfg = open_model(fusion_model)
    out = evaluate_source(fusion_model, nuscenes_source(tiny.root, tiny.info, tiny.gt, cfg), threads=1,
                          progress=False)
    assert out["frames"] == 2
    assert out["resumed"] == 0
    assert sum(len(p) for p in out["predictions"].values()) > 0
    _same_predictions(out["predictions"], as_frames["predictions"])
    for key in ("mAP", "AP", "counts", "ACD"):
        assert out["report"][key] == as_frames["report"][key]
    assert out["report"]["counts"]["divider"]["gt"] == sum(e.cls == "divider" for f in tiny.frames for e in f.gt)
    speed = out["speed"]
    assert speed["frames"] == 2
    assert speed["frames_per_s"] > 0
    assert tuple(speed["stage_ms"]) == FRAME_PHASES == ("read", "preprocess", "inference", "decode")
    assert all(v > 0 for v in speed["stage_ms"].values())
    assert sum(speed["stage_share"].values()) == pytest.approx(1.0)


def test_cli_writes_official_results_and_resumes(fusion_model, tiny, as_frames, tmp_path, capsys):
    results, report = tmp_path / "res" / "nuscmap_results.json", tmp_path / "report.json"
    args = ["--model", str(fusion_model), "--nuscenes", str(tiny.root), "--info", str(tiny.info), "--gt",
            str(tiny.gt), "--threads", "1", "--no-progress", "--results", str(results), "--json", str(report)]
    assert cli.main([*args, "--limit", "1"]) == 0
    journal = journal_path(results)
    lines = journal.read_text().splitlines()
    assert len(lines) == 2
    assert "header" in json.loads(lines[0])
    first = json.loads(lines[1])["id"]
    assert first == tiny.frames[0].frame_id
    assert list(json.loads(results.read_text())["results"][0]) == ["sample_token", "vectors"]
    # an interrupted write leaves half a line: it is dropped and that frame runs again
    journal.write_text(journal.read_text() + '{"id": "' + tiny.frames[1].frame_id + '", "pred": [')
    capsys.readouterr()
    assert cli.main(args) == 0
    printed = capsys.readouterr().out
    assert "mAP" in printed
    assert "frames/s" in printed
    assert "1 resumed" in printed
    rep = json.loads(report.read_text())
    assert rep["frames"] == 2
    assert rep["resumed"] == 1
    assert rep["speed"]["frames"] == 1
    assert rep["report"]["mAP"] == as_frames["report"]["mAP"]
    assert rep["report"]["AP"] == as_frames["report"]["AP"]
    raw = json.loads(results.read_text())
    assert raw["meta"]["use_lidar"] is True
    assert raw["meta"]["use_camera"] is True
    assert [r["sample_token"] for r in raw["results"]] == [f.frame_id for f in tiny.frames]   # the GT order
    _same_predictions(read_results(results), as_frames["predictions"])
    assert len(journal.read_text().splitlines()) == 3
    # the same journal for another backend is refused, not mixed in
    assert cli.main([*args, "--backend", "ts"]) == 2
    assert "another model, backend or dataset" in capsys.readouterr().err


def test_synthetic_cli_equals_evaluating_the_generated_frames(fusion_model, tmp_path, capsys):
    frame = synthetic_frames()[0]
    ref = evaluate_source(fusion_model, frames_source([frame]), threads=1, progress=False)
    out = evaluate_source(fusion_model, synthetic_source(1000, 1), threads=1, progress=False)
    _same_predictions(out["predictions"], ref["predictions"])
    assert out["report"] == ref["report"]
    report = tmp_path / "synthetic.json"
    assert cli.main(["--model", str(fusion_model), "--synthetic", "--seed", "1000", "--count", "1",
                     "--threads", "1", "--no-progress", "--json", str(report), "--backend", "ts"]) == 0
    rep = json.loads(report.read_text())
    assert rep["backend"] == "ts"
    assert rep["frames"] == 1
    assert rep["report"]["counts"] == ref["report"]["counts"]


def test_arguments(monkeypatch, tmp_path, capsys):
    usage = next(line for line in cli.__doc__.splitlines() if "--backend" in line)
    assert f"[--backend {'|'.join(runtime.BACKENDS)}]" in usage
    assert "openvino" in usage
    monkeypatch.setitem(runtime.BACKENDS, "later", object)
    backend = next(a for a in cli.build_parser()._actions if a.dest == "backend")
    assert backend.choices == sorted(runtime.BACKENDS)
    assert "later" in backend.choices
    with pytest.raises(SystemExit) as err:
        cli.main(["--model", str(tmp_path), "--nuscenes", str(tmp_path)])
    assert err.value.code == 2
    assert "--info" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["--model", str(tmp_path), "--synthetic", "--av2", str(tmp_path)])
    assert cli.main(["--model", str(tmp_path / "none"), "--synthetic", "--count", "1"]) == 2
    assert "model directory not found" in capsys.readouterr().err


def test_gt_tokens_missing_from_the_info_file(fusion_model, tiny, tmp_path):
    gt = json.loads(tiny.gt.read_text())
    gt["GTs"][0]["sample_token"] = "not-in-the-info"
    path = tmp_path / "gt.json"
    path.write_text(json.dumps(gt))
    _, cfg = open_model(fusion_model)
    from admap.data.frame import FrameError

    with pytest.raises(FrameError, match=r"1 GT sample tokens are not in the info file .*not-in-the-info"):
        nuscenes_source(tiny.root, tiny.info, path, cfg)


def test_official_random_sweep_draw_reaches_the_reader(tiny, tmp_path):
    """``--sweep-choice random --sweep-seed S``: the frames are the reader's seeded draw, and the
    dataset description (journals, merge) names the choice."""
    import pickle

    from admap.config.presets import PRESETS
    from admap.data.nuscenes import NuScenesDataset
    from tests.data.tiny_datasets import write_pickle

    cfg = PRESETS["tiny_fusion"]
    data = pickle.loads(tiny.info.read_bytes())
    for info in data["infos"]:
        info["sweeps"] = info["sweeps"] + info["sweeps"][:3]
    info_path = write_pickle(tmp_path / "more_sweeps.pkl", data)
    drawn = nuscenes_source(tiny.root, info_path, tiny.gt, cfg, sweep_choice="random", sweep_seed=4)
    first = nuscenes_source(tiny.root, info_path, tiny.gt, cfg)
    want = NuScenesDataset(tiny.root, info_path, sweep_choice="random", sweep_seed=4,
                           point_cloud_range=cfg.lidar_range)
    fid = drawn.ids[0]
    np.testing.assert_array_equal(drawn.load(fid).points, want.frame(fid).points)
    assert not np.array_equal(first.load(fid).points, want.frame(fid).points)
    assert drawn.describe["sweep_choice"] == "random"
    assert drawn.describe["sweep_seed"] == 4
    assert "sweep_choice" not in first.describe
    args = cli.build_parser().parse_args(["--model", "m", "--nuscenes", "r", "--info", "i", "--gt", "g",
                                          "--sweep-choice", "random", "--sweep-seed", "4"])
    assert (args.sweep_choice, args.sweep_seed) == ("random", 4)
