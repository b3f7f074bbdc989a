"""benchmarks/fps.py --quick runs end to end and writes every figure (schema, not speed)."""
import importlib.util
import json
import subprocess
import sys

from admap.benchmarks.runtime_stages import NOT_STAGES, UNATTRIBUTED, UNMAPPED
from admap.deploy.runtime import cpu_flags
from admap.modeling.stages import REST
from tests import REPO

HAVE_OPENVINO = importlib.util.find_spec("openvino") is not None
BACKENDS = ["torch", "ts", "ort", "official"] + (["openvino"] if HAVE_OPENVINO else [])


def test_fps_quick_json_schema(tmp_path, fusion_model):
    out, png = tmp_path / "fps.json", tmp_path / "fps.png"
    res = subprocess.run([sys.executable, str(REPO / "benchmarks" / "fps.py"), "--quick", "--model", str(fusion_model),
                          "--iters", "2", "--warmup", "1", "--json", str(out), "--plot", str(png),
                          "--backends", ",".join(BACKENDS), "--geometry-cache", "both"],
                         capture_output=True, text=True, timeout=1200, cwd=REPO)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["config"] == "tiny_fusion"
    assert r["iters"] == 2
    assert r["threads"] >= 1
    # every ONNX backend also timed making the LSS plan each run; the cached one made it once
    uncached = [b + ":nocache" for b in BACKENDS if b in ("ort", "openvino")]
    assert set(r["backends"]) == set(BACKENDS) | set(uncached)
    for b in uncached:
        cached, fresh = r["backends"][b.split(":")[0]]["geometry"], r["backends"][b]["geometry"]
        assert (cached["misses"], cached["hits"]) == (1, 2)  # one warm-up, two timed runs
        assert (fresh["misses"], fresh["hits"]) == (3, 0)
        assert fresh["plan_ms"] > 0
    assert "LSS cell plan" in res.stdout
    assert "avx2" in r["machine"]["vector_extensions"] or "avx2" not in cpu_flags()
    assert "CPU vector extensions" in res.stdout
    # a runtime stage table per profiled backend, the same rows in each: the stages, then the
    # unmapped and unattributed rows; every stage with work timed, the attributed share in
    # [0, 1] (its value, like the tables' ratio to the timed runs, is a speed figure: CI
    # machines are shared, so neither is asserted)
    tables = r["runtime_stages"]
    assert set(tables) == {"ort"} | ({"openvino"} if HAVE_OPENVINO else set())
    rows = [s["stage"] for s in tables["ort"]["stages"]]
    assert rows[-2:] == [UNMAPPED, UNATTRIBUTED]
    assert {"image backbone+FPN", "voxelization", "sparse encoder", "decoder", REST} <= set(rows)
    for b, t in tables.items():
        ms = {s["stage"]: s["ms"] for s in t["stages"]}
        assert list(ms) == rows, b
        assert all(ms[s] > 0 for s in rows if s not in NOT_STAGES), (b, ms)
        assert min(ms.values()) >= 0, (b, ms)
        assert 0.0 <= t["attributed_share"] <= 1.0, b
        assert t["run_ms"] > 0, b
    assert "attributed share" in res.stdout
    assert UNATTRIBUTED in res.stdout
    for name, b in r["backends"].items():
        for kind in ("model", "end_to_end"):
            s = b[kind]
            assert s["n"] == 2
            assert 0 < s["median_ms"]
            assert s["mean_ms"] > 0
            assert s["p99_ms"] >= s["median_ms"]
            assert abs(s["fps"] - 1000.0 / s["mean_ms"]) < 1e-6 * s["fps"] + 1e-9
        assert b["end_to_end"]["mean_ms"] >= b["model"]["mean_ms"]
        if name not in uncached:  # the memory of a backend is probed once, cached
            assert b["peak_rss_mb"] > 50
    assert r["backends"]["torch"]["model_ratio_to_torch"] == 1.0
    stages = {s["stage"] for s in r["stages"]}
    assert {"image backbone+FPN", "DepthNet", "voxelization", "sparse encoder", "MPN"} <= stages
    assert r["gemm_gflops_per_s"] > 0
    assert r["total_gflop"] > 0
    assert r["floor_ms"] > 0
    assert "torch" in r["machine"]
    assert png.stat().st_size > 10_000
    assert "Method" in res.stdout
    assert "stage breakdown" in res.stdout


def test_lidar_benchmark_json_schema(tmp_path):
    """benchmarks/lidar.py on one cloud without the ONNX column: both stages timed, the
    encoder work counted, the matmul yardstick timed among the encoder rounds."""
    out = tmp_path / "lidar.json"
    res = subprocess.run([sys.executable, str(REPO / "benchmarks" / "lidar.py"), "--no-onnx", "--clouds", "street",
                          "--repeat", "2", "--json", str(out)], capture_output=True, text=True, timeout=1200, cwd=REPO)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads(out.read_text())["clouds"]["street"]
    assert r["voxels"] > 20000
    assert r["points_in_range"] < r["points"]
    for stage in ("voxelize", "encoder"):
        row = r["rows"][stage]["ours_torch"]
        assert len(row["times"]) == 2
        assert 0 < row["best"] <= row["median"]
        assert "out" not in row
        assert "ours_ort" not in r["rows"][stage]
        if "spconv" in r["rows"][stage]:
            assert r["rows"][stage]["ratio_torch_vs_spconv"]["best"] > 0
    assert 0 < r["encoder_gflop_useful"] <= r["encoder_gflop_planned"]
    assert r["encoder_gflop_exported"] <= r["encoder_gflop_planned"] + 1e-9
    assert r["matmul_gflops"] > 0
    assert r["encoder_gflops_useful_ours_torch"] > 0
    assert 0 < r["encoder_floor_ms"] < r["rows"]["encoder"]["ours_torch"]["best"]
    assert 0 < r["encoder_gemms_only_ms"]
    assert not {"gemms", "matmul"} & set(r["rows"]["encoder"])
    if "spconv" in r["rows"]["encoder"]:
        assert r["encoder_target_ms"] == 0.5 * r["rows"]["encoder"]["spconv"]["best"]
        assert r["encoder_target_matmul_fraction"] > 0


def test_stage_breakdown_times_the_maptrv2_decoder():
    """MapTRv2's single decoder stack (no MPN) is timed as a stage, not left in the rest."""
    import torch

    from admap import build_model
    from admap.benchmarks.fps import stage_breakdown
    from admap.deploy.sample_inputs import sample_inputs
    from admap.deploy.strip import strip_for_deploy

    model = build_model("tiny_maptrv2", seed=0).eval()
    stripped, _ = strip_for_deploy(model, exportable=False)
    inputs = {k: v.numpy() for k, v in sample_inputs(model.cfg, seed=1).items()}
    with torch.no_grad():
        rows = {r["stage"]: r for r in stage_breakdown(stripped, inputs, 1)}
    assert "MPN" not in rows
    assert "voxelization" not in rows
    assert rows["decoder"]["ms"] > 0
    assert rows["decoder"]["gflop"] > 0


def test_rss_probe_runs_the_runtime_backends_without_torch(tmp_path, fusion_model):
    """The memory column of the ONNX Runtime / OpenVINO backends is a process without torch,
    as the service that runs them is."""
    import numpy as np

    from admap.config.resolve import resolve_config
    from admap.data.synthetic import generate_frame
    from admap.deploy.frame_inputs import frame_inputs

    npz = tmp_path / "inputs.npz"
    np.savez(npz, **frame_inputs(generate_frame(0), resolve_config("tiny_fusion")).arrays)
    for backend in ["ort"] + (["openvino"] if HAVE_OPENVINO else []):
        code = ("import sys; from admap.benchmarks.rss_probe import main; "
                f"main(['--backend', {backend!r}, '--model', {str(fusion_model)!r}, '--inputs', {str(npz)!r}, "
                "'--threads', '1']); print('torch' in sys.modules)")
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO)
        assert res.returncode == 0, res.stderr[-2000:]
        peak_line, torch_loaded = res.stdout.strip().splitlines()[-2:]
        assert json.loads(peak_line)["peak_rss_mb"] > 50, (backend, res.stdout)
        assert torch_loaded == "False", (backend, res.stdout)
