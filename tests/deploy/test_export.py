"""admap.deploy.export and export/to_onnx.py: stripping, one standard-op graph, TorchScript,
parity gate, manifest, Triton."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from admap import build_model
from admap.deploy.export import ExportError, check_parity
from admap.deploy.runtime import ModelDir, OrtBackend, geometry_planner
from admap.deploy.sample_inputs import lidar_points, sample_inputs
from admap.deploy.strip import DeployModule, strip_for_deploy
from admap.deploy.torch_runtime import EagerBackend, TorchScriptBackend
from admap.deploy.triton import check_triton_entry, model_config_pb2
from tests import REPO


@pytest.fixture(scope="module")
def fusion_dir(fusion_model):
    return fusion_model


@pytest.fixture(scope="module")
def camera_dir(camera_model):
    return camera_model


def _manifest(d: Path) -> dict:
    return json.loads((d / "manifest.json").read_text())


def test_stripped_equals_final_branch_of_training_structure():
    model = build_model("tiny_fusion", seed=1).eval()
    stripped, removed = strip_for_deploy(model)
    groups = {r["group"]: r for r in removed}
    cfg = model.cfg
    for i in range(cfg.num_decoders):
        if i != cfg.final_decoder_index:
            assert groups[f"pts_bbox_head.transformer.decoder.{i}"]["params"] > 0
    for j in range(cfg.num_decoder_layers - 1):
        assert groups[f"pts_bbox_head.cls_branches.{j}"]["params"] > 0
    n_full = sum(p.numel() for p in model.parameters())
    n_dep = sum(p.numel() for p in stripped.parameters())
    removed_built = sum(r["params"] for r in removed if not r.get("from_checkpoint"))
    assert n_full - n_dep == removed_built > 0
    inputs = sample_inputs(cfg, num_points=4000, seed=3)
    with torch.no_grad():
        full = model.forward_full(**inputs)
        dep = DeployModule(stripped)(*[inputs[k] for k in ("img", "camera2ego", "camera_intrinsics",
                                                              "img_aug_matrix", "lidar2ego", "points")])
    out = dict(zip(DeployModule(stripped).output_names, dep))
    torch.testing.assert_close(out["cls_logits"], full["final_cls_logits"], atol=1e-6, rtol=0)
    torch.testing.assert_close(out["pts_norm"], full["final_pts_norm"], atol=1e-6, rtol=0)


def test_fusion_graph_and_manifest(fusion_dir):
    m = _manifest(fusion_dir)
    graph = onnx.load(str(fusion_dir / m["onnx"]["file"]))
    names = [i.name for i in graph.graph.input]
    assert names == ["img", "camera2ego", "camera_intrinsics", "img_aug_matrix", "lidar2ego", "points",
                     "lss_pair_entry", "lss_cell_pairs", "lss_cell_slot"]
    pts_dims = graph.graph.input[5].type.tensor_type.shape.dim
    assert pts_dims[0].dim_param
    assert not pts_dims[0].HasField("dim_value")
    assert [o.name for o in graph.graph.output] == ["scores", "labels", "pts", "cls_logits", "pts_norm"]
    ops = {n.op_type for n in graph.graph.node}
    assert {n.domain for n in graph.graph.node} <= {"", "ai.onnx"}
    assert "Inverse" not in ops
    # LSS sum pooling: gathers and matmuls over the plan, no additive scatter (ORT runs
    # ScatterND(add) in parallel and loses updates, ScatterElements(add) one update at a time)
    reductions = {(n.op_type, a.s.decode()) for n in graph.graph.node for a in n.attribute
                  if n.op_type.startswith("Scatter") and a.name == "reduction"}
    assert not {r for r in reductions if r[1] == "add"}
    # the plan's sizes are dynamic; the geometry graph maps the calibration to the cells
    dims = {i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in graph.graph.input}
    assert all(isinstance(d, str) for d in dims["lss_cell_pairs"])
    assert isinstance(dims["lss_pair_entry"][1], str)
    geometry = onnx.load(str(fusion_dir / m["geometry"]["file"])).graph
    assert [i.name for i in geometry.input] == ["camera2ego", "camera_intrinsics", "img_aug_matrix", "lidar2ego"]
    assert [o.name for o in geometry.output] == ["lss_cell_index"]
    assert sorted(ops) == [o for o in m["onnx"]["op_types"] if "::" not in o]
    frames = m["parity"]["frames"]
    assert len(frames) >= 2
    assert m["parity"]["trace_points"] not in [f["num_points"] for f in frames]
    for f in frames:
        for k, v in f.items():
            if k.endswith(("cls_logits.max_abs_err", "pts_norm.max_abs_err")):
                assert v <= 1e-4
        assert f["onnxruntime.labels_identical"]
        assert f["torchscript.labels_identical"]
    removed = {r["group"] for r in m["stripped"]["removed"]}
    assert "pts_bbox_head.transformer.decoder.0" in removed
    assert "grid_mask" in removed
    assert m["weights"]["init"] == "random"
    assert m["gflops"] > 0
    assert m["params"] > 0
    import hashlib
    for name, info in m["files"].items():
        assert hashlib.sha256((fusion_dir / name).read_bytes()).hexdigest() == info["sha256"]
    # the weights live in the external data file that the graph names (ONNX Runtime holds them once)
    assert m["onnx"]["external_data"] == "1/model.onnx.data"
    assert m["files"]["1/model.onnx.data"]["bytes"] >= 0.9 * 4 * m["params"]
    graph = onnx.load(str(fusion_dir / "1" / "model.onnx"), load_external_data=False).graph
    assert {e.value for t in graph.initializer for e in t.external_data if e.key == "location"} == {"model.onnx.data"}


def _awkward_clouds(cfg):
    x0, y0, z0, x1, y1, z1 = cfg.lidar_range
    g = torch.Generator().manual_seed(7)
    dense = torch.rand(3000, 3, generator=g) * 0.05  # one voxel, far over the point cap
    spread = torch.stack([torch.rand(60000, generator=g) * (x1 - x0) + x0,
                          torch.rand(60000, generator=g) * (y1 - y0) + y0,
                          torch.rand(60000, generator=g) * (z1 - z0) + z0], 1)  # > max_voxels occupied
    outside = torch.tensor([[x1 + 5, 0, 0], [0, y0 - 3, 0], [0, 0, z1 + 1], [x0 - 0.01, 0, 0]]).repeat(50, 1)

    def cloud(xyz):
        return torch.cat([xyz, torch.rand(len(xyz), 2, generator=g)], 1).float()

    return {"duplicates_over_point_cap": cloud(torch.cat([dense, spread[:500]])),
            "more_voxels_than_cap": cloud(spread),
            "all_out_of_range": cloud(outside),
            "two_points": cloud(torch.tensor([[0.1, 0.2, 0.0], [0.1, 0.2, 0.0]])),
            "mixed": lidar_points(cfg, 17_000, seed=11)}


def test_ort_and_torchscript_match_eager_on_awkward_clouds(fusion_dir):
    m = _manifest(fusion_dir)
    model = build_model("tiny_fusion", seed=0).eval()
    wrapper = DeployModule(strip_for_deploy(model)[0]).eval()
    base = sample_inputs(model.cfg, num_points=10, seed=5)
    sess = ort.InferenceSession(str(fusion_dir / m["onnx"]["file"]), providers=["CPUExecutionProvider"])
    planner = geometry_planner(ModelDir.open(fusion_dir))
    ts = torch.jit.load(str(fusion_dir / "model.ts"))
    for name, pts in _awkward_clouds(model.cfg).items():
        args = [base[k] for k in wrapper.input_names[:-1]] + [pts]
        with torch.no_grad():
            ref = dict(zip(wrapper.output_names, wrapper(*args)))
            got_ts = dict(zip(wrapper.output_names, ts(*args)))
        # the graph as a user calls it: sensor inputs plus the plan of their calibration
        feeds = planner.feeds({k: v.numpy() for k, v in zip(wrapper.input_names, args)})
        got = dict(zip(wrapper.output_names, sess.run(None, feeds)))
        for key in ("cls_logits", "pts_norm"):
            err = float(np.abs(ref[key].numpy() - got[key]).max())
            err_ts = float((ref[key] - got_ts[key]).abs().max())
            print(f"{name}: {key} ort={err:.2e} ts={err_ts:.2e}")
            assert err <= 1e-4, name
            assert err_ts <= 1e-4, name
        assert np.array_equal(ref["labels"].numpy(), got["labels"]), name


def test_torchscript_runs_without_admap(fusion_dir, tmp_path):
    inputs = sample_inputs(build_model("tiny_fusion").cfg, num_points=5000, seed=2)
    np.savez(tmp_path / "in.npz", **{k: v.numpy() for k, v in inputs.items()})
    code = (
        "import sys; sys.modules['admap'] = None\n"
        "import numpy as np, torch\n"
        f"z = np.load({str(tmp_path / 'in.npz')!r})\n"
        "names = ['img', 'camera2ego', 'camera_intrinsics', 'img_aug_matrix', 'lidar2ego', 'points']\n"
        f"m = torch.jit.load({str(fusion_dir / 'model.ts')!r})\n"
        "out = m(*[torch.from_numpy(z[n]) for n in names])\n"
        "print(len(out), tuple(out[2].shape))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().startswith("5 (1, ")


def test_camera_only_export(camera_dir):
    m = _manifest(camera_dir)
    assert [i["name"] for i in m["inputs"]] == ["img", "camera2ego", "camera_intrinsics", "img_aug_matrix", "lidar2ego"]
    sess = ort.InferenceSession(str(camera_dir / m["onnx"]["file"]), providers=["CPUExecutionProvider"])
    plan = [i["name"] for i in m["geometry"]["plan_inputs"]]
    assert plan == ["lss_pair_entry", "lss_cell_pairs", "lss_cell_slot"]
    assert [i.name for i in sess.get_inputs()] == [i["name"] for i in m["inputs"]] + plan
    assert m["point_cloud_range"] is None


def test_exported_directory_is_a_triton_entry(fusion_dir, camera_dir):
    for d in (fusion_dir, camera_dir):
        assert check_triton_entry(d) == []
        assert f'name: "{d.name}"' in (d / "config.pbtxt").read_text()


def test_triton_config_matches_graph(fusion_dir):
    from google.protobuf import text_format

    pb = model_config_pb2()
    cfg = text_format.Parse((fusion_dir / "config.pbtxt").read_text(), pb.ModelConfig())
    assert cfg.backend == "onnxruntime"
    assert cfg.max_batch_size == 0
    assert cfg.name == fusion_dir.name
    assert (fusion_dir / "1" / cfg.default_model_filename).is_file()
    graph = onnx.load(str(fusion_dir / "1" / "model.onnx")).graph
    types = {onnx.TensorProto.FLOAT: "TYPE_FP32", onnx.TensorProto.INT64: "TYPE_INT64",
             onnx.TensorProto.INT32: "TYPE_INT32"}
    for ours, theirs in ((cfg.input, graph.input), (cfg.output, graph.output)):
        assert [t.name for t in ours] == [t.name for t in theirs]
        for a, b in zip(ours, theirs):
            assert pb.DataType.Name(a.data_type) == types[b.type.tensor_type.elem_type]
            want = [d.dim_value if d.HasField("dim_value") else -1 for d in b.type.tensor_type.shape.dim]
            assert list(a.dims) == want


def test_parity_gate_catches_a_wrong_graph(fusion_dir):
    m = _manifest(fusion_dir)
    model = build_model("tiny_fusion", seed=0).eval()
    with torch.no_grad():
        model.pts_bbox_head.cls_branches[-1][-1].bias.add_(0.5)
    md = ModelDir.open(fusion_dir)
    frame = {k: v.numpy() for k, v in sample_inputs(model.cfg, num_points=3000).items()}
    with pytest.raises(ValueError, match="LSS cell plan"):
        OrtBackend(fusion_dir / m["onnx"]["file"])  # the bare graph needs its plan made
    backends = {"onnxruntime": OrtBackend(md), "torchscript": TorchScriptBackend(md)}
    with pytest.raises(ExportError, match=r"onnxruntime cls_logits.*torchscript cls_logits"):
        check_parity(EagerBackend(strip_for_deploy(model)[0]), backends, [frame])
    good = EagerBackend(strip_for_deploy(build_model("tiny_fusion", seed=0).eval())[0])
    rows = check_parity(good, backends, [frame])
    assert rows[0]["onnxruntime.cls_logits.max_abs_err"] <= 1e-4
    assert rows[0]["torchscript.labels_identical"]


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, str(REPO / "export" / "to_onnx.py"), *args],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO)


def test_cli_errors_are_one_clear_line(tmp_path):
    res = _cli(str(tmp_path / "missing.pth"), "--out", str(tmp_path / "o"))
    assert res.returncode == 1
    assert "checkpoint not found" in res.stderr
    assert "Traceback" not in res.stderr
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    res = _cli(str(junk), "--config", "tiny_camera", "--out", str(tmp_path / "o"))
    assert res.returncode == 1
    assert "weights-only checkpoint" in res.stderr
    assert "Traceback" not in res.stderr
    ckpt = tmp_path / "cam.pth"
    torch.save({"state_dict": build_model("tiny_camera", seed=0).state_dict()}, ckpt)
    res = _cli(str(ckpt), "--config", "tiny_fusion", "--out", str(tmp_path / "o"))
    assert res.returncode == 1
    assert "lacks" in res.stderr
    assert "lidar_modal_extractor" in res.stderr
    res = _cli("--help")
    assert res.returncode == 0
    assert "--init" in res.stdout
    assert "--opset" in res.stdout
