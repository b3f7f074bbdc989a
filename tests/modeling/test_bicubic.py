"""Bicubic resize as two matrix products against torch's bicubic kernel and a float64 run."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from admap.deploy.onnx_export import export_onnx_graph
from admap.modeling.bicubic import bicubic_matrix, bicubic_resize


@pytest.mark.parametrize(("in_hw", "out_hw"), [((50, 25), (200, 100)), ((7, 5), (60, 30)), ((13, 9), (20, 7)),
                                          ((1, 3), (4, 5)), ((8, 8), (3, 5)), ((30, 15), (60, 30))])
def test_equals_torch_bicubic_to_float32_rounding(in_hw, out_hw):
    """Upsampling, downsampling, 1-pixel and non-integer scales: borders clamp as torch's do."""
    x = torch.randn(2, 4, *in_hw, generator=torch.Generator().manual_seed(sum(in_hw)))
    ref64 = F.interpolate(x.double(), size=out_hw, mode="bicubic", align_corners=False)
    ref = F.interpolate(x, size=out_hw, mode="bicubic", align_corners=False)
    got = bicubic_resize(x, out_hw)
    assert got.shape == ref.shape
    assert got.dtype == torch.float32
    scale = max(1.0, float(ref64.abs().max()))
    assert float((got.double() - ref64).abs().max()) < 2e-6 * scale
    assert float((got - ref).abs().max()) < 4e-6 * scale


def test_matrix_rows_sum_to_one_and_clamp_at_the_border():
    m = bicubic_matrix(6, 24, torch.float64)
    assert torch.allclose(m.sum(1), torch.ones(24, dtype=torch.float64), atol=1e-12)
    # the first output pixel's taps at -2 and -1 fold onto pixel 0
    assert m[0, 0] > 1.0
    assert (m[:, 3:].sum() > 0)
    with pytest.raises(ValueError, match="in_size"):
        bicubic_matrix(0, 4)


def test_exports_as_two_matmuls_with_constant_matrices(tmp_path):
    import onnx
    import onnxruntime as ort

    class Resize(torch.nn.Module):
        def forward(self, x):
            return bicubic_resize(x.permute(0, 1, 3, 2), (40, 20))

    x = torch.randn(1, 8, 5, 10)
    path = tmp_path / "bicubic.onnx"
    export_onnx_graph(Resize(), (x,), path)
    graph = onnx.load(str(path)).graph
    assert sorted(n.op_type for n in graph.node) == ["MatMul", "MatMul", "Transpose"]
    assert all(i.data_type == onnx.TensorProto.FLOAT for i in graph.initializer)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})[0]
    ref = F.interpolate(x.permute(0, 1, 3, 2), size=(40, 20), mode="bicubic", align_corners=False)
    assert np.abs(got - ref.numpy()).max() < 1e-5
