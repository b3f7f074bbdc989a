"""``--shard I/N`` slices and ``python -m admap.evaluate merge`` on a six-frame official-layout nuScenes set."""
import json

import pytest

from admap import evaluate as cli
from admap.evaluation.dataset_eval import evaluate_source
from admap.evaluation.frame_runner import run_local
from admap.evaluation.journal import journal_path
from admap.evaluation.shard import Shard
from tests.evaluation.support import FRAMES, journal_ids, source


def _args(model, tiny, results, *extra):
    return ["--model", str(model), "--nuscenes", str(tiny.root), "--info", str(tiny.info), "--gt", str(tiny.gt),
            "--threads", "1", "--no-progress", "--results", str(results), *extra]


@pytest.fixture(scope="module")
def slices(fusion_model, tiny, tmp_path_factory):
    """The three slices of the set, each run by the command line."""
    out = tmp_path_factory.mktemp("slices")
    paths = []
    for k in range(3):
        paths.append(out / f"s{k}.json")
        assert cli.main(_args(fusion_model, tiny, paths[-1], "--shard", f"{k}/3")) == 0
    return paths


def test_shard_slices_cover_every_frame_once():
    for n in (0, 1, 5, 6, 7, 6019):
        for count in (1, 2, 3, 7):
            ids = [str(i) for i in range(n)]
            parts = [Shard(k, count).select(ids) for k in range(count)]
            assert [i for p in parts for i in p] == ids
            assert max(map(len, parts)) - min(map(len, parts)) <= 1
    assert Shard.parse(" 2 / 5 ") == Shard(2, 5)
    assert str(Shard(2, 5)) == "2/5"
    for bad in ("3/3", "-1/2", "0/0", "1", "a/b", "1/2/3"):
        with pytest.raises(ValueError, match=r"expected I/N"):
            Shard.parse(bad)


def test_shard_argument_errors(fusion_model, tiny, tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        cli.main(_args(fusion_model, tiny, tmp_path / "x.json", "--shard", "3/3"))
    assert err.value.code == 2
    assert "--shard" in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        cli.main(_args(fusion_model, tiny, tmp_path / "x.json", "--workers", "2"))
    assert err.value.code == 2
    assert "--workers needs --ray" in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        cli.main(_args(fusion_model, tiny, tmp_path / "x.json", "--ray", "--workers", "0"))
    assert err.value.code == 2
    assert "--workers: expected a positive integer, got '0'" in capsys.readouterr().err


def test_records_in_any_finish_order_give_the_same_results(fusion_model, tiny, ref, tmp_path):
    def backwards(todo, job):
        yield from reversed(list(run_local(todo, job)))

    out = evaluate_source(fusion_model, source(fusion_model, tiny), threads=1, progress=False,
                          results=tmp_path / "backwards.json", execute=backwards)
    assert journal_ids(tmp_path / "backwards.json") == [f.frame_id for f in tiny.frames][::-1]
    assert (tmp_path / "backwards.json").read_bytes() == ref["bytes"]
    assert out["report"] == ref["report"]


def test_slices_merge_into_the_single_process_results(fusion_model, tiny, ref, slices, tmp_path, capsys):
    tokens = [f.frame_id for f in tiny.frames]
    for k, path in enumerate(slices):
        got = [r["sample_token"] for r in json.loads(path.read_text())["results"]]
        assert got == tokens[2 * k:2 * k + 2]
        assert json.loads(journal_path(path).read_text().splitlines()[0])["header"]["shard"] == \
            {"index": k, "count": 3, "of": FRAMES}
    merged, report = tmp_path / "merged.json", tmp_path / "report.json"
    capsys.readouterr()
    assert cli.main(["merge", "--model", str(fusion_model), "--results", str(merged), "--json", str(report),
                     *map(str, slices[::-1])]) == 0
    assert "merged from 3 slices" in capsys.readouterr().out
    assert merged.read_bytes() == ref["bytes"]
    rep = json.loads(report.read_text())
    assert rep["frames"] == FRAMES
    assert rep["report"]["mAP"] == ref["report"]["mAP"]
    assert rep["report"]["ACD"] == ref["report"]["ACD"]
    assert rep["report"]["AP"] == ref["report"]["AP"]
    # the merged journal is that of an unsharded run: a rerun resumes every frame
    assert journal_ids(merged) == tokens
    assert cli.main(_args(fusion_model, tiny, merged)) == 0
    assert f"{FRAMES} resumed" in capsys.readouterr().out
    assert merged.read_bytes() == ref["bytes"]


def _merge(model, parts, out, capsys) -> str:
    capsys.readouterr()
    assert cli.main(["merge", "--model", str(model), "--results", str(out), *map(str, parts)]) == 2
    assert not out.exists()
    return capsys.readouterr().err


def test_merge_refuses_missing_and_overlapping_slices(fusion_model, ref, slices, tmp_path, capsys):
    out = tmp_path / "merged.json"
    assert "missing slices: 2/3 of 3" in _merge(fusion_model, slices[:2], out, capsys)
    assert "slice 1/3 is given twice" in _merge(fusion_model, [slices[0], slices[1], slices[1], slices[2]], out,
                                                capsys)
    # slice 1's frames under slice 2's header: frames in two slices
    lines = journal_path(slices[1]).read_text().splitlines()
    header = json.loads(lines[0])
    header["header"]["shard"]["index"] = 2
    fake = tmp_path / "fake2.json"
    journal_path(fake).write_text("\n".join([json.dumps(header), *lines[1:]]) + "\n")
    err = _merge(fusion_model, [slices[0], slices[1], fake], out, capsys)
    assert "overlapping slices" in err
    assert "outside its slice" in err
    # a slice that stopped half way
    cut = tmp_path / "cut1.json"
    journal_path(cut).write_text("\n".join(lines[:-1]) + "\n")
    err = _merge(fusion_model, [slices[0], cut, slices[2]], out, capsys)
    assert "missing frames: slice 1/3" in err
    assert "has 1 of 2 frames" in err
    # slices of another N
    half = tmp_path / "half.json"
    assert cli.main(["--model", str(fusion_model), "--synthetic", "--count", "2", "--threads", "1", "--no-progress",
                     "--results", str(half), "--shard", "0/2"]) == 0
    assert "different runs" in _merge(fusion_model, [slices[0], half], out, capsys)
    assert "no such journal" in _merge(fusion_model, [slices[0], tmp_path / "nothing.json"], out, capsys)
    assert "not a slice" in _merge(fusion_model, [*slices[:2], ref["path"]], out, capsys)


def test_merge_refuses_other_backends_data_and_models(fusion_model, camera_model, tiny, slices, tmp_path, capsys):
    out = tmp_path / "merged.json"
    other_backend, other_data, other_model = (tmp_path / f"{n}.json" for n in ("ts", "sweeps", "camera"))
    assert cli.main(_args(fusion_model, tiny, other_backend, "--shard", "2/3", "--backend", "ts")) == 0
    assert cli.main(_args(fusion_model, tiny, other_data, "--shard", "2/3", "--sweeps", "0")) == 0
    assert cli.main(_args(camera_model, tiny, other_model, "--shard", "2/3")) == 0
    err = _merge(fusion_model, [*slices[:2], other_backend], out, capsys)
    assert "slices of different runs" in err
    assert "differ in backend" in err
    assert "differ in data" in _merge(fusion_model, [*slices[:2], other_data], out, capsys)
    assert "differ in model_files, model_id" in _merge(fusion_model, [*slices[:2], other_model], out, capsys)
    err = _merge(camera_model, slices, out, capsys)
    assert "run with another model than" in err
    assert "model_files, model_id" in err
