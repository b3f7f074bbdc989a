"""The export's graph optimisation is the exporter's default one, less its quadratic rule."""
import onnx
import torch
from onnxscript import rewriter
from torch import nn

from admap.deploy.onnx_export import SKIPPED_RULES, export_onnx_graph, rewrite_rules


class Sliced(nn.Module):
    """Conv + BN (folded by a rule), chained reshapes (collapsed), slices of leading axes."""

    def __init__(self):
        super().__init__()
        self.conv, self.bn = nn.Conv2d(3, 8, 3, padding=1), nn.BatchNorm2d(8)

    def forward(self, x):
        y = self.bn(self.conv(x)).relu()
        parts = [y[:, i:i + 2] * (i + 1) for i in range(0, 8, 2)]
        parts += [y[:, :, 1:5], y[:, :, :, ::2].mean(-1, keepdim=True)]
        flat = torch.cat([p.flatten(1) for p in parts], 1)
        return flat.reshape(1, -1, 4).reshape(1, -1), y[0, 1:3, 2:]


def test_same_graph_as_the_default_optimisation(tmp_path):
    model = Sliced().eval()
    x = (torch.randn(1, 3, 12, 10),)
    torch.onnx.export(model, x, str(tmp_path / "default.onnx"), dynamo=True, opset_version=18, optimize=True,
                      external_data=False)
    export_onnx_graph(model, x, tmp_path / "ours.onnx")
    ours, default = onnx.load(str(tmp_path / "ours.onnx")), onnx.load(str(tmp_path / "default.onnx"))
    assert "BatchNormalization" not in {n.op_type for n in ours.graph.node}, "the rewrite rules ran"
    assert ours.SerializeToString() == default.SerializeToString()
    unoptimized = export_onnx_graph(model, x, tmp_path / "raw.onnx", optimize=False)
    assert len(unoptimized.model.graph) > len(ours.graph.node)


def test_only_the_named_rules_are_left_out():
    names = [r.name for r in rewriter._DEFAULT_REWRITE_RULES]
    assert SKIPPED_RULES <= set(names)
    assert [r.name for r in rewrite_rules()] == [n for n in names if n not in SKIPPED_RULES]
