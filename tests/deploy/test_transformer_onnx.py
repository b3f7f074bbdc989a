"""ONNX export of the deploy path: onnxruntime must agree with PyTorch."""
import io
import warnings

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from torch import nn

from admap.deploy.onnx_export import export_onnx_graph
from admap.modeling.transformer.attention import MultiheadAttention
from tests.modeling.transformer.test_head import tiny_head

TOL = 1e-4


class _Deploy(nn.Module):
    """forward_deploy followed by the static-shape decode."""

    def __init__(self, head):
        super().__init__()
        self.head = head

    def forward(self, bev):
        cls, pts = self.head.forward_deploy(bev)
        dec = self.head.decode(cls, pts)
        return cls, pts, dec["scores"], dec["labels"], dec["pts"], dec["bboxes"], dec["valid"]


def _session(model: bytes | str) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


def test_head_forward_deploy_dynamo_onnx_matches_torch(tmp_path):
    head = tiny_head()
    model = _Deploy(head).eval()
    torch.manual_seed(2)
    bev = torch.randn(1, head.embed_dims, head.bev_h, head.bev_w)
    path = tmp_path / "head.onnx"
    export_onnx_graph(model, (bev,), path, input_names=["bev"])
    graph = onnx.load(str(path)).graph
    ops = {n.op_type for n in graph.node}
    assert "GridSample" in ops
    assert "TopK" in ops
    assert not ops & {"If", "Loop", "Scan"}, ops
    sess = _session(str(path))
    with torch.no_grad():
        want = model(bev)
    got = sess.run(None, {sess.get_inputs()[0].name: bev.numpy()})
    assert len(got) == len(want)
    names = ["cls", "pts", "scores", "labels", "pts_m", "bboxes", "valid"]
    for name, g, w in zip(names, got, want):
        w = w.numpy()
        assert g.shape == w.shape, name
        if w.dtype in (np.int64, np.bool_):
            assert np.array_equal(g, w), name
        else:
            assert np.abs(g - w).max() <= TOL, name


class _Attn(nn.Module):
    def __init__(self):
        super().__init__()
        self.mha = MultiheadAttention(16, 4, dropout=0.1)

    def forward(self, query, key, value, query_pos):
        return self.mha(query, key, value, query_pos=query_pos)


@pytest.mark.parametrize("trace_with_same_inputs", [True, False])
def test_mha_export_has_no_input_identity_specialisation(trace_with_same_inputs):
    """Tracing with key == query must not bake in a self-attention-only path (and vice versa)."""
    torch.manual_seed(0)
    model = _Attn().eval()
    nn.init.normal_(model.mha.attn.in_proj_bias)
    q, pos = torch.randn(6, 1, 16), torch.randn(6, 1, 16)
    other = torch.randn(6, 1, 16)
    trace_args = ((q, q.clone(), q.clone(), pos) if trace_with_same_inputs
                  else (q, other, other.flip(0), pos))
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, trace_args, buf, dynamo=False, opset_version=18,
                          input_names=["q", "k", "v", "pos"])
    sess = _session(buf.getvalue())
    for args in [(q, q.clone(), q.clone(), pos), (q, other, other.flip(0), pos), (q, other, other, pos)]:
        feed = dict(zip(["q", "k", "v", "pos"], (a.numpy() for a in args)))
        got = sess.run(None, feed)[0]
        with torch.no_grad():
            want = model(*args).numpy()
        assert np.abs(got - want).max() <= 1e-5
