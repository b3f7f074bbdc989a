"""The whole lidar branch as one ONNX graph (dynamic point count) on stock onnxruntime CPU, and
on OpenVINO's CPU plugin where it is installed (it computes int64 in 32 bits and its sort does
not keep the order of ties: the voxelizer must not depend on either).

Built in the export formulation and exported once with 3000 points, then compared with eager
PyTorch (the same weights switched to the eager formulation) on other point counts and on the
awkward cases: duplicate voxels, voxels over the point cap, more occupied voxels than the
voxel cap, points out of range, non-finite points, no point in range, no point at all. The
encoder has one strided stage (the export's graph grows with each); the four-stage encoder
of the official configs is exported inside the tiny models (tests/deploy/test_export.py).
"""
import copy
import importlib.util

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from admap.deploy.onnx_export import export_onnx_graph
from admap.deploy.strip import set_exportable
from admap.modeling.lidar.branch import LidarBranch
from admap.modeling.lidar.voxelize import hard_voxelize

CAP = 150
VOXELIZE = dict(max_num_points=10, point_cloud_range=[-15.0, -30.0, -5.0, 15.0, 30.0, 3.0],
                voxel_size=[0.15, 0.15, 0.2], max_voxels=[90000, CAP])
BACKBONE = dict(in_channels=5, sparse_shape=[200, 400, 41], output_channels=8, base_channels=4,
                encoder_channels=[[4, 4, 6], [6, 6]], encoder_paddings=[[0, 0, 1], [0, 0]],
                block_type="basicblock")
OUTPUTS = ["voxels", "coors", "num_points", "lidar_bev"]


class Exported(torch.nn.Module):
    """LidarBranch plus its voxelization outputs, so both can be checked from one graph."""

    def __init__(self, branch: LidarBranch):
        super().__init__()
        self.branch = branch

    def forward(self, points):
        voxels, coors, num_points = self.branch.voxelize(points)
        return voxels, coors, num_points, self.branch(points)


def cloud(seed: int, n: int, clusters: int = 30, spread: float = 0.35, outside: float = 0.15):
    """Clustered points (shared voxels, > 10 points per voxel) + spread + out-of-range."""
    rng = np.random.default_rng(seed)
    n_out = int(n * outside)
    n_spread = int(n * spread)
    n_clu = n - n_out - n_spread
    centers = rng.uniform([-14, -29, -4.5], [14, 29, 2.5], (clusters, 3))
    a = centers[rng.integers(0, clusters, n_clu)] + rng.normal(0, 0.06, (n_clu, 3))
    b = rng.uniform([-15, -30, -5], [15, 30, 3], (n_spread, 3))
    c = rng.uniform([-30, -45, -9], [30, 45, 7], (n_out, 3))
    xyz = np.concatenate([a, b, c])
    pts = np.concatenate([xyz, rng.uniform(0, 1, (n, 1)), rng.choice([0.0, 0.05, 0.1], (n, 1))], 1)
    return pts[rng.permutation(n)].astype(np.float32)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(0)
    branch = LidarBranch(VOXELIZE, BACKBONE, exportable=True)
    g = torch.Generator().manual_seed(0)
    for name, t in branch.state_dict().items():
        if t.dtype.is_floating_point:
            t.copy_(torch.rand(t.shape, generator=g) + 0.5 if name.endswith("running_var")
                    else torch.randn(t.shape, generator=g) * (0.4 if t.dim() > 1 else 0.2))
    model = Exported(branch).eval()
    path = tmp_path_factory.mktemp("onnx") / "lidar_branch.onnx"
    example = torch.from_numpy(cloud(0, 3000))
    export_onnx_graph(model, (example,), path, input_names=["points"], output_names=OUTPUTS,
                      dynamic_shapes={"points": {0: torch.export.Dim("num_points", min=0)}})
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    runtimes = {"ORT": lambda pts: session.run(OUTPUTS, {"points": pts})}
    if importlib.util.find_spec("openvino"):
        import openvino as ov

        compiled = ov.Core().compile_model(str(path), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
        runtimes["OpenVINO"] = lambda pts: [np.array(v) for v in compiled({"points": pts}).values()]
    eager = set_exportable(copy.deepcopy(model), False)
    assert not any(m.exportable for m in eager.modules() if hasattr(m, "exportable"))
    return eager, runtimes, onnx.load(str(path))


def compare(exported, points: np.ndarray) -> dict:
    model, runtimes, _ = exported
    with torch.no_grad():
        ref = [t.numpy() for t in model(torch.from_numpy(points))]
    errs = {}
    for runtime, run in runtimes.items():
        got = run(points)
        for name, r, o in zip(OUTPUTS, ref, got):
            assert o.shape == r.shape, f"{name}: {runtime} {o.shape} vs torch {r.shape}"
            if np.issubdtype(r.dtype, np.integer):
                np.testing.assert_array_equal(o, r, err_msg=f"{runtime} {name}")
            err = errs[f"{runtime}.{name}"] = float(np.abs(o.astype(np.float64) - r).max()) if r.size else 0.0
            assert err <= 1e-4, f"{runtime} {name}: max abs err {err}"
    print(f"N={len(points)} M={len(ref[1])}: " + ", ".join(f"{k} {v:.2e}" for k, v in errs.items()))
    return {"ref": ref, "errs": errs}


def test_graph_is_standard_onnx(exported):
    _, _, proto = exported
    ops = {node.op_type for node in proto.graph.node}
    assert "MaxPool" in ops, "strided output sites of the export formulation"
    assert {op.domain for op in proto.opset_import} <= {"", "ai.onnx"}
    assert all(node.domain in ("", "ai.onnx") for node in proto.graph.node)
    assert not ops & {"BitShift", "BitwiseOr", "BitwiseAnd"}, "no packed int64 sort keys"
    assert len(proto.graph.input) == 1
    assert proto.graph.input[0].type.tensor_type.shape.dim[0].dim_param


@pytest.mark.parametrize(("seed", "n"), [(1, 1777), (2, 5000)])
def test_parity_over_voxel_cap(exported, seed, n):
    pts = cloud(seed, n)
    full = hard_voxelize(torch.from_numpy(pts), VOXELIZE["voxel_size"], VOXELIZE["point_cloud_range"],
                         10, 10**6)
    assert len(full[1]) > CAP, "the cloud must occupy more voxels than the cap"
    assert (full[2] > 10).sum() == 0
    assert (full[2] == 10).any()
    assert len(torch.unique(full[1], dim=0)) == len(full[1])
    res = compare(exported, pts)
    _voxels, coors, num_points, bev = res["ref"]
    assert len(coors) == CAP
    assert (num_points == 10).any()
    assert (num_points > 1).sum() > 10
    assert np.abs(bev).max() > 0.1


def test_parity_under_cap_with_duplicates_and_point_cap(exported):
    pts = cloud(3, 900, clusters=4, spread=0.02, outside=0.3)
    res = compare(exported, pts)
    _voxels, coors, num_points, bev = res["ref"]
    assert 0 < len(coors) < CAP
    assert (num_points == 10).sum() >= 4
    assert np.count_nonzero(bev) > 0


def test_parity_non_finite_points(exported):
    pts = cloud(4, 1200)
    pts[::97, 0] = np.nan
    pts[5::89, 3] = np.inf
    pts[7::101, 2] = -np.inf
    res = compare(exported, pts)
    assert np.isfinite(res["ref"][3]).all()


@pytest.mark.parametrize("points", [np.zeros((0, 5), np.float32),
                                    np.array([[50.0, 0, 0, 1, 0], [0, 0, 9.0, 1, 0]], np.float32)],
                         ids=["empty", "none_in_range"])
def test_parity_empty_bev(exported, points):
    res = compare(exported, points)
    voxels, _coors, _num_points, bev = res["ref"]
    assert voxels.shape == (0, 10, 5)
    assert bev.shape == (1, 80, 100, 200)
    assert not bev.any()
