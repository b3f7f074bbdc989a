"""The runtimes' calibration-keyed LSS plan (admap.deploy.geometry): the same outputs with and
without the cache, and a changed calibration never served from a stale plan."""
import importlib.util

import numpy as np
import pytest

from admap import build_model
from admap.config.presets import ADMapConfig
from admap.deploy.geometry import calibration_digest
from admap.deploy.parity_frames import parity_frames
from admap.deploy.runtime import ModelDir, open_backend
from admap.deploy.strip import strip_for_deploy
from admap.deploy.torch_runtime import EagerBackend
from admap.structures.cell_plan import GEOMETRY_INPUTS

HAVE_OPENVINO = importlib.util.find_spec("openvino") is not None
BACKENDS = ["ort"] + (["openvino"] if HAVE_OPENVINO else [])
GATED = ("cls_logits", "pts_norm")


def _cfg(md: ModelDir) -> ADMapConfig:
    return ADMapConfig.from_dict(md.manifest["config"])


def _frames(cfg):
    a = parity_frames(cfg, [20_000], seed=7)[0]
    b = {k: v.copy() for k, v in a.items()}
    b["camera2ego"][0, :, 0, 3] += 0.6  # every camera 0.6 m forward: other cells
    ulp = {k: v.copy() for k, v in a.items()}
    ulp["lidar2ego"].view(np.int32)[0, 1, 3] += 1  # one bit of one matrix
    return a, b, ulp


@pytest.mark.parametrize("backend", BACKENDS)
def test_cached_and_uncached_outputs_are_identical(fusion_model, backend):
    md = ModelDir.open(fusion_model)
    a, b, _ = _frames(_cfg(md))
    cached = open_backend(md, backend, 1)
    fresh = open_backend(md, backend, 1, geometry_cache=False)
    for frame in (a, b, a, b):
        got, want = cached.run(frame), fresh.run(frame)
        assert got.keys() == want.keys()
        for k in want:
            assert np.array_equal(got[k], want[k]), (backend, k)
    assert (cached.geometry.misses, cached.geometry.hits) == (2, 2)
    assert fresh.geometry.misses == 4
    assert fresh.geometry.hits == 0


def test_a_changed_calibration_is_never_served_a_stale_plan(fusion_model):
    md = ModelDir.open(fusion_model)
    cfg = _cfg(md)
    a, b, ulp = _frames(cfg)
    ort = open_backend(md, "ort", 1)
    out_a = ort.run(a)
    plan_a = ort.geometry.plan(a)
    out_b = ort.run(b)
    plan_b = ort.geometry.plan(b)
    assert not np.array_equal(plan_a["lss_cell_slot"], plan_b["lss_cell_slot"])

    def graph(frame, plan):
        names = [o.name for o in ort.session.get_outputs()]
        feeds = {i.name: np.ascontiguousarray({**frame, **plan}[i.name]) for i in ort.session.get_inputs()}
        return dict(zip(names, ort.session.run(None, feeds)))

    # frame b was run with b's plan, bit for bit, and a stale plan would have shown
    with_b, with_a = graph(b, plan_b), graph(b, plan_a)
    assert all(np.array_equal(out_b[k], with_b[k]) for k in GATED)
    assert not np.array_equal(with_a["cls_logits"], with_b["cls_logits"])
    # the eager model (its own geometry, no plan) agrees with the planned graph on both
    eager = EagerBackend(strip_for_deploy(build_model(cfg, seed=int(md.manifest["weights"]["seed"])).eval())[0])
    for frame, out in ((a, out_a), (b, out_b)):
        ref = eager.run(frame)
        for k in GATED:
            assert np.abs(ref[k] - out[k]).max() <= 1e-4, k
    # one flipped bit of one calibration matrix is another key: planned afresh
    assert calibration_digest(ulp) != calibration_digest(a)
    misses = ort.geometry.misses
    ort.run(ulp)
    assert ort.geometry.misses == misses + 1
    # a kept plan cannot be written to by whoever runs the graph
    with pytest.raises(ValueError, match="read-only"):
        plan_a["lss_pair_entry"][0, 0, 0] = 0


def test_the_key_covers_every_calibration_input_and_nothing_else(fusion_model):
    cfg = _cfg(ModelDir.open(fusion_model))
    a = parity_frames(cfg, [5_000], seed=3)[0]
    base = calibration_digest(a)
    for name in GEOMETRY_INPUTS:
        changed = {**a, name: a[name].copy()}
        changed[name].reshape(-1)[-2] += 1e-3
        assert calibration_digest(changed) != base, name
    other = {**a, "img": a["img"] + 1.0, "points": a["points"][:100]}
    assert calibration_digest(other) == base
