"""Evaluation on a local Ray cluster (127.0.0.1, started once for the module, stopped at its end):
the single process's bytes whatever the workers, SIGKILLed workers, unreadable frames."""
import json
import os
import shutil
import signal
import subprocess
import time

import pytest
import ray

from admap import evaluate as cli
from admap.evaluation.dataset_eval import evaluate_source
from admap.evaluation.frame_runner import FrameFailed
from admap.evaluation.journal import journal_path
from admap.evaluation.ray_pool import RayEvalError, RayExecutor, connect
from tests.evaluation.support import FRAMES, journal_ids, source


@pytest.fixture(scope="module")
def cluster():
    assert connect(None, object_store_mb=256, num_cpus=2, log_to_driver=False)
    try:
        yield ray.get_runtime_context()
    finally:
        ray.shutdown()


def _pid(record) -> int:
    return int(record["worker"].rsplit(":", 1)[1])


def _once_each(results, tokens):
    ids = journal_ids(results)
    assert sorted(ids) == sorted(tokens)
    assert len(ids) == len(set(ids))


def test_the_cluster_listens_on_the_loopback(cluster):
    assert cluster.gcs_address.startswith("127.0.0.1:")
    sockets = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout.splitlines()
    ours = [line.split() for line in sockets if any(f'"{p}"' in line for p in ("gcs_server", "raylet"))
            or "ray::" in line]
    assert len(ours) >= 3
    for fields in ours:
        assert fields[3].rsplit(":", 1)[0] in ("127.0.0.1", "[::ffff:127.0.0.1]"), fields
    assert ray.cluster_resources()["CPU"] == 2
    assert not connect(None)        # already connected: the caller that started it stops it


@pytest.mark.parametrize("workers", [1, 2])
def test_ray_results_are_the_single_process_bytes(cluster, fusion_model, tiny, ref, tmp_path, workers):
    execute = RayExecutor(workers=workers)
    out = evaluate_source(fusion_model, source(fusion_model, tiny), threads=1, progress=False,
                          results=tmp_path / "ray.json", execute=execute)
    assert (tmp_path / "ray.json").read_bytes() == ref["bytes"]
    for key in ("mAP", "AP", "ACD", "counts"):
        assert out["report"][key] == ref["report"][key]
    assert list(out["predictions"]) == [f.frame_id for f in tiny.frames]
    _once_each(tmp_path / "ray.json", [f.frame_id for f in tiny.frames])
    per = out["speed"]["per_worker"]
    assert len(per) == workers
    assert sum(w["frames"] for w in per.values()) == FRAMES
    assert all(int(w.rsplit(":", 1)[1]) != os.getpid() for w in per)
    stats = out["workers"]["workers"]
    assert len(stats) == workers
    assert all(s["peak_rss_mb"] > 50 for s in stats)
    assert out["workers"]["deaths"] == []
    assert out["workers"]["retried"] == 0


def test_a_sigkilled_worker_loses_and_duplicates_no_frame(cluster, fusion_model, tiny, ref, tmp_path):
    killed = []

    def kill_first_worker(record):
        if not killed:
            killed.append(_pid(record))
            os.kill(killed[0], signal.SIGKILL)     # its other queued frames have not come back

    t0 = time.perf_counter()
    execute = RayExecutor(workers=2, depth=3, restarts=1)
    out = evaluate_source(fusion_model, source(fusion_model, tiny), threads=1, progress=False,
                          results=tmp_path / "killed.json", execute=execute, on_record=kill_first_worker)
    wall = time.perf_counter() - t0
    assert (tmp_path / "killed.json").read_bytes() == ref["bytes"]
    _once_each(tmp_path / "killed.json", [f.frame_id for f in tiny.frames])
    summary = out["workers"]
    assert len(summary["deaths"]) == 1
    assert summary["deaths"][0]["worker"].endswith(f":{killed[0]}")
    lost = summary["deaths"][0]["frames_lost"]
    assert lost
    assert summary["retried"] == len(lost)
    ran_on = {r["id"]: _pid(r) for r in map(json.loads, journal_path(tmp_path / "killed.json").read_text()
                                           .splitlines()[1:])}
    assert all(ran_on[f] != killed[0] for f in lost)
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)
    print(f"\nSIGKILL of worker pid {killed[0]} after the first record: {len(lost)} frames lost and run again "
          f"elsewhere ({lost}), {FRAMES} frames once each, wall {wall:.1f} s")


def test_no_worker_left_stops_and_the_rerun_resumes(cluster, fusion_model, tiny, ref, tmp_path, capsys):
    results = tmp_path / "stopped.json"
    killed = []

    def kill(record):
        if not killed:
            killed.append(_pid(record))
            os.kill(killed[0], signal.SIGKILL)

    with pytest.raises(RayEvalError, match=r"every Ray worker died .* rerun the same command to resume"):
        evaluate_source(fusion_model, source(fusion_model, tiny), threads=1, progress=False, results=results,
                        execute=RayExecutor(workers=1, restarts=0), on_record=kill)
    done = journal_ids(results)
    assert 1 <= len(done) < FRAMES
    assert len(done) == len(set(done))
    capsys.readouterr()
    assert cli.main(["--model", str(fusion_model), "--nuscenes", str(tiny.root), "--info", str(tiny.info), "--gt",
                     str(tiny.gt), "--threads", "1", "--no-progress", "--results", str(results),
                     "--ray", "--workers", "2"]) == 0
    printed = capsys.readouterr().out
    assert f"({len(done)} resumed" in printed
    assert "ray worker" in printed
    assert results.read_bytes() == ref["bytes"]
    _once_each(results, [f.frame_id for f in tiny.frames])
    print(f"\nno worker left after {len(done)} frames; the rerun resumed them and ran {FRAMES - len(done)}")


def test_an_unreadable_frame_is_named_by_its_token(cluster, fusion_model, tiny, tmp_path):
    root = tmp_path / "damaged"
    shutil.copytree(tiny.root, root)
    bad = tiny.infos[3]
    image = root / bad["cams"]["CAM_FRONT"]["data_path"].removeprefix("./data/nuscenes/")
    image.write_bytes(b"not a jpeg")
    damaged = type(tiny)(root, root / tiny.info.name, root / tiny.gt.name, tiny.frames, tiny.infos)
    errors = []
    for name, execute in (("single", None), ("ray", RayExecutor(workers=2))):
        results = tmp_path / f"{name}.json"
        with pytest.raises(FrameFailed) as err:
            evaluate_source(fusion_model, source(fusion_model, damaged), threads=1, progress=False,
                            results=results, execute=execute)
        assert err.value.frame_id == bad["token"]
        assert err.value.phase == "read"
        assert str(err.value).startswith(f"frame {bad['token']}: read failed: ")
        assert "CAM_FRONT" in str(err.value)
        errors.append(str(err.value))
        assert bad["token"] not in journal_ids(results)
        assert not results.exists()
    assert errors[0] == errors[1]


def test_the_scaling_benchmark_runs_its_configurations(cluster, fusion_model, tiny):
    """admap.benchmarks.eval_scaling on this cluster (its figures are for the README, not asserted)."""
    from admap.benchmarks.eval_scaling import benchmark, iter_table

    data = ["--nuscenes", str(tiny.root), "--info", str(tiny.info), "--gt", str(tiny.gt), "--limit", "3"]
    result = benchmark(fusion_model, data, threads=1, repeat=1, configs=("single", "ray2"))
    assert ray.is_initialized()
    single, two = result["configs"]["single"], result["configs"]["ray2"]
    assert result["frames"] == 3
    assert single["ratio_vs_single"]["best_over_best"] == 1.0
    assert len(two["worker_peak_rss_mb"]) == 2
    assert len(two["per_worker_stage_ms"]) == 2
    assert all(v > 0 for w in two["per_worker_stage_ms"] for v in w["stage_ms"].values())
    table = list(iter_table(result))
    assert table[3].startswith("| single | ")
    assert table[4].startswith("| ray2 | ")
    assert len(table) == 5
