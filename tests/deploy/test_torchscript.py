"""The traced TorchScript artifact as users call it: plainly, under no_grad, under inference_mode.

Each call order runs in a fresh interpreter (only torch imported), since the TorchScript
executor specialises on what the first calls in a process saw.
"""
import copy
import json
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from admap import build_model
from admap.deploy.sample_inputs import sample_inputs
from admap.deploy.strip import DeployModule, strip_for_deploy
from admap.deploy.torch_runtime import EagerBackend
from tests import REPO

TRACE_POINTS = 3000
CALL_POINTS = 5000
ATOL = 1e-5

# Runs in a subprocess: argv = artifact dir, then the call modes in order.
CALLER = r"""
import contextlib, json, sys
import torch

torch.set_num_threads(1)
d, modes = sys.argv[1], sys.argv[2:]
data = torch.load(d + "/inputs.pt")
module = torch.jit.load(d + "/model.ts")
contexts = {"plain": contextlib.nullcontext, "no_grad": torch.no_grad, "inference_mode": torch.inference_mode}
report = {"param_requires_grad": sum(p.requires_grad for p in module.parameters()), "calls": []}
outputs = {}
for i, mode in enumerate(modes):
    row = {"mode": mode}
    try:
        with contexts[mode]():
            out = module(*data["args"])
        row["requires_grad"] = [bool(o.requires_grad) for o in out]
        try:
            outputs[str(i)] = [torch.from_numpy(o.numpy().copy()) for o in out]
            row["numpy"] = True
        except RuntimeError as exc:
            row["numpy"] = False
            row["numpy_error"] = str(exc)
            outputs[str(i)] = [o.detach().clone() for o in out]
    except Exception as exc:  # reported, asserted in the parent
        row["error"] = f"{type(exc).__name__}: {str(exc)[-800:]}"
    report["calls"].append(row)
torch.save(outputs, d + "/outputs.pt")
print(json.dumps(report))
"""


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    """(dir holding model.ts and inputs.pt, eager reference outputs, deploy wrapper)."""
    d = tmp_path_factory.mktemp("torchscript")
    model = build_model("tiny_fusion", seed=0).eval()
    stripped, _ = strip_for_deploy(model)
    wrapper = DeployModule(stripped).eval()
    cfg = model.cfg
    example = sample_inputs(cfg, num_points=TRACE_POINTS)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(wrapper, tuple(example[k] for k in wrapper.input_names),
                                 check_trace=False, strict=False)
    torch.jit.save(traced, str(d / "model.ts"))
    inputs = sample_inputs(cfg, num_points=CALL_POINTS, seed=1)
    args = [inputs[k] for k in wrapper.input_names]
    with torch.no_grad():
        ref = list(wrapper(*args))
    torch.save({"args": args}, d / "inputs.pt")
    return d, ref, wrapper, inputs


def _call_in_fresh_process(d, modes):
    proc = subprocess.run([sys.executable, "-c", CALLER, str(d), *modes], capture_output=True, text=True,
                          timeout=300, cwd=str(REPO))
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    return report, torch.load(d / "outputs.pt")


def test_deploy_module_freezes_parameters(artifact):
    _, _, wrapper, _ = artifact
    assert not any(p.requires_grad for p in wrapper.parameters())
    loaded = torch.jit.load(str(artifact[0] / "model.ts"))
    assert not any(p.requires_grad for p in loaded.parameters())


def test_inputs_are_realistic_and_differ_from_trace(artifact):
    _, _, _, inputs = artifact
    pts = inputs["points"]
    assert pts.shape[0] == CALL_POINTS != TRACE_POINTS
    assert torch.unique(torch.floor(pts[:, :3] / 0.15), dim=0).shape[0] < pts.shape[0]  # shared voxels


@pytest.mark.parametrize("modes", [("plain", "no_grad", "inference_mode", "plain"),
                                   ("inference_mode", "plain", "no_grad")],
                         ids=lambda m: "-".join(m))
def test_torchscript_any_grad_mode_any_order(artifact, modes):
    d, ref, wrapper, _ = artifact
    report, outputs = _call_in_fresh_process(d, modes)
    names = wrapper.output_names
    labels = names.index("labels")
    for i, row in enumerate(report["calls"]):
        assert "error" not in row, f"call {i} ({row['mode']}) raised: {row['error']}"
        assert not any(row["requires_grad"]), f"call {i} ({row['mode']}): outputs require grad {row['requires_grad']}"
        assert row["numpy"], f"call {i} ({row['mode']}): .numpy() failed: {row.get('numpy_error')}"
        got = outputs[str(i)]
        for name, g, r in zip(names, got, ref):
            if name == "labels":
                assert torch.equal(g, r), f"call {i} ({row['mode']}): labels differ from eager"
            else:
                err = float((g - r).abs().max())
                assert err <= ATOL, f"call {i} ({row['mode']}): {name} max abs err {err:.2e} vs eager"
        for name, g, first in zip(names, got, outputs["0"]):
            assert torch.equal(g, first), f"call {i} ({row['mode']}): {name} differs from call 0"
    assert torch.equal(outputs["0"][labels], ref[labels])
    assert report["param_requires_grad"] == 0


def test_eager_deploy_module_and_backend_plain_call(artifact):
    """The eager deploy module called without no_grad, and the eager backend, give the same."""
    _, ref, wrapper, inputs = artifact
    out = wrapper(*[inputs[k] for k in wrapper.input_names])
    assert not any(o.requires_grad for o in out)
    for o, r in zip(out, ref):
        assert torch.equal(o, r)
    backend = EagerBackend(copy.deepcopy(wrapper.model))
    got = backend.run({k: v.numpy() for k, v in inputs.items()})
    for name, r in zip(wrapper.output_names, ref):
        if name == "labels":
            np.testing.assert_array_equal(got[name], r.numpy())
        else:
            np.testing.assert_allclose(got[name], r.numpy(), atol=ATOL, rtol=0)
