"""The assembled model: deploy/full forwards, train vs eval, input validation, paper shapes."""
import pytest
import torch

from admap import build_model
from admap.deploy.sample_inputs import sample_inputs
from admap.structures.specs import InputError

DEPLOY_KEYS = ("img", "camera2ego", "camera_intrinsics", "img_aug_matrix", "lidar2ego", "points")


def _args(inputs):
    return [inputs.get(k) for k in DEPLOY_KEYS]


@pytest.fixture(scope="module", params=["tiny_fusion", "tiny_camera"])
def tiny(request):
    model = build_model(request.param, seed=0).eval()
    return model, sample_inputs(model.cfg, num_points=3000, seed=1)


def test_deploy_outputs(tiny):
    model, inputs = tiny
    cfg = model.cfg
    with torch.no_grad():
        out = model.predict(*_args(inputs))
    assert out["scores"].shape == (1, cfg.max_num)
    assert out["labels"].dtype == torch.int64
    assert out["pts"].shape == (1, cfg.max_num, cfg.num_pts, 2)
    assert out["cls_logits"].shape == (1, cfg.num_vec, cfg.num_classes)
    assert out["pts_norm"].shape == (1, cfg.num_vec, cfg.num_pts, 2)
    assert bool((out["scores"][0, :-1] >= out["scores"][0, 1:]).all())
    assert bool(((out["pts_norm"] >= 0) & (out["pts_norm"] <= 1)).all())
    x = out["pts"][..., 0]
    assert float(x.min()) >= cfg.pc_range[0] - 1e-4
    assert float(x.max()) <= cfg.pc_range[3] + 1e-4
    assert bool((out["labels"] < cfg.num_classes).all())


def test_deploy_equals_final_branch_of_full_structure(tiny):
    model, inputs = tiny
    cfg = model.cfg
    with torch.no_grad():
        dep = model.forward_deploy(*_args(inputs))
        full = model.forward_full(*_args(inputs))
    s = len(full["bev_embed"])
    assert full["all_cls_scores"].shape == (s, cfg.num_decoder_layers, 1, cfg.num_vec, cfg.num_classes)
    assert s == (1 if cfg.mpn_test_mode else cfg.num_decoders)
    torch.testing.assert_close(dep["cls_logits"], full["final_cls_logits"], atol=1e-5, rtol=0)
    torch.testing.assert_close(dep["pts_norm"], full["final_pts_norm"], atol=1e-5, rtol=0)


def test_train_mode_differs_and_eval_is_deterministic(tiny):
    model, inputs = tiny
    with torch.no_grad():
        a = model.forward_deploy(*_args(inputs))["cls_logits"]
        b = model.forward_deploy(*_args(inputs))["cls_logits"]
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)  # multi-threaded scatter-add order only
        model.train()
        try:
            torch.manual_seed(0)
            c = model.forward_full(*_args(inputs))["final_cls_logits"]
        finally:
            model.eval()
    assert float((a - c).abs().max()) > 1e-3


def test_seeded_build_is_reproducible():
    a = build_model("tiny_camera", seed=5).state_dict()
    b = build_model("tiny_camera", seed=5).state_dict()
    c = build_model("tiny_camera", seed=6).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point())


@pytest.mark.parametrize(("field", "mutate", "match"), [
    ("img", lambda d: d.update(img=d["img"][:, :-1]), "cameras"),
    ("img", lambda d: d.update(img=d["img"][..., :-32]), "expected images of"),
    ("img", lambda d: d.update(img=d["img"].double()), "float32"),
    ("camera2ego", lambda d: d["camera2ego"].__setitem__((0, 0, 0, 3), float("nan")), "NaN"),
    ("camera2ego", lambda d: d["camera2ego"].__setitem__((0, 1, 0, 0), 3.0), "rigid"),
    ("camera_intrinsics", lambda d: d.update(camera_intrinsics=torch.zeros(1, d["img"].shape[1], 3, 3)), "invertible"),
    ("camera_intrinsics", lambda d: d.update(camera_intrinsics=d["camera_intrinsics"][..., :2]), "shape"),
    ("lidar2ego", lambda d: d.update(lidar2ego=d["lidar2ego"][0]), "shape"),
    ("img_aug_matrix", lambda d: d["img_aug_matrix"].__setitem__((0, 0, 0, 0), float("inf")), "NaN or inf"),
    ("points", lambda d: d.update(points=d["points"][:, :3]), r"\(N, 5\)"),
    ("points", lambda d: d["points"].__setitem__((5, 1), float("nan")), "NaN"),
    ("points", lambda d: d.update(points=d["points"].numpy()), "torch.Tensor"),
])
def test_bad_inputs_name_the_field(field, mutate, match):
    model = build_model("tiny_fusion", seed=0).eval()
    d = {k: v.clone() for k, v in sample_inputs(model.cfg, num_points=500).items()}
    mutate(d)
    with pytest.raises(InputError, match=match) as ei:
        model.predict(*_args(d))
    assert ei.value.field == field


def test_camera_model_rejects_points_and_accepts_3x3_intrinsics():
    # both formulations sum each BEV cell in a fixed order, so the outputs compare exactly;
    # the eager one also reuses its geometry (the same 4x4 intrinsics reach the LSS)
    model = build_model("tiny_camera", seed=0).eval()
    d = sample_inputs(model.cfg)
    with pytest.raises(InputError, match="no points"):
        model.predict(*_args(d)[:5], torch.zeros(3, 5))
    k3 = d["camera_intrinsics"][..., :3, :3].contiguous()
    a = model.predict(d["img"], d["camera2ego"], k3, d["img_aug_matrix"], d["lidar2ego"])
    b = model.predict(*_args(d)[:5])
    torch.testing.assert_close(a["pts_norm"], b["pts_norm"], atol=0, rtol=0)
    assert model.pts_bbox_head.transformer.encoder.geometry_cache.hits >= 1


def test_paper_size_fusion_shapes():
    """The published nuScenes fusion model runs end to end on one frame (random weights)."""
    model = build_model("nuscenes_fusion", seed=0).eval()
    cfg = model.cfg
    d = sample_inputs(cfg, num_points=30000)
    with torch.no_grad():
        bev, inter = model.bev(*_args(d), return_intermediates=True)
        out = model.forward_deploy(*_args(d))
    assert inter["img_feats"].shape == (1, 6, 256, 15, 25)
    assert inter["depth"].shape == (1, 6, 68, 15, 25)
    assert inter["lidar_bev"].shape == (1, 256, 25, 50)
    assert bev.shape == (1, 256, 200, 100)
    assert out["pts"].shape == (1, 50, 20, 2)
    assert out["cls_logits"].shape == (1, 50, 3)
    n_params = sum(p.numel() for p in model.parameters())
    assert 60e6 < n_params < 130e6


FLAGGED = {"LSSTransform", "Voxelization", "SparseEncoder", "SubMConv3d", "SparseConv3d"}


def _flags(model):
    return [(type(m).__name__, m.exportable) for m in model.modules() if hasattr(m, "exportable")]


def test_export_formulation_equals_eager():
    """``build_model(..., exportable=True)`` and the default eager build (same seed, so the
    same weights) give the same deploy outputs on the sample frame."""
    eager = build_model("tiny_fusion", seed=0).eval()
    export = build_model("tiny_fusion", seed=0, exportable=True).eval()
    a, b = eager.state_dict(), export.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert {t for t, _ in _flags(export)} == FLAGGED
    assert all(f for _, f in _flags(export))
    assert not any(f for _, f in _flags(eager))
    inputs = sample_inputs(eager.cfg)
    with torch.no_grad():
        out_eager, out_export = eager.forward_deploy(**inputs), export.forward_deploy(**inputs)
    assert out_eager.keys() == out_export.keys()
    for k in out_eager:
        if out_eager[k].is_floating_point():
            torch.testing.assert_close(out_export[k], out_eager[k], rtol=1e-5, atol=1e-5)
        else:
            assert torch.equal(out_export[k], out_eager[k]), k


def test_set_exportable_flips_every_flagged_layer():
    """``set_exportable`` switches every layer with two formulations, in place; the deploy
    copy of ``strip_for_deploy`` is switched to the export one (the model is left as it is)
    and the eager backend switches its model back."""
    from admap.deploy.strip import set_exportable, strip_for_deploy
    from admap.deploy.torch_runtime import EagerBackend

    model = build_model("tiny_fusion", seed=0).eval()
    n = len(_flags(model))
    assert n > 10
    assert {t for t, _ in _flags(model)} == FLAGGED
    assert set_exportable(model, True) is model
    assert [f for _, f in _flags(model)] == [True] * n
    set_exportable(model, False)
    assert [f for _, f in _flags(model)] == [False] * n
    stripped = strip_for_deploy(model)[0]
    assert [f for _, f in _flags(stripped)] == [True] * n
    assert [f for _, f in _flags(model)] == [False] * n
    assert not any(f for _, f in _flags(strip_for_deploy(model, exportable=False)[0]))
    EagerBackend(stripped, threads=torch.get_num_threads())
    assert [f for _, f in _flags(stripped)] == [False] * n
