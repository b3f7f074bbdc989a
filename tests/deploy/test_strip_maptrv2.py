"""Stripping MapTRv2 / ADMapv2 for deploy: the auxiliary segmentation heads, the depth-loss
path and MapTRv2's one-to-many queries go; ADMap's one-to-many queries stay (measured); the
stripped model and the exported graph equal the official inference of the full model."""
import json
import math

import numpy as np
import pytest
import torch

from admap import build_model
from admap.config.constants import AV2_CAMERAS
from admap.config.presets import PRESETS, padded_size
from admap.deploy.sample_inputs import sample_inputs
from admap.deploy.strip import (
    DeployModule,
    OfficialInference,
    not_built,
    one2many_drop_effect,
    removed_params,
    strip_for_deploy,
)
from admap.modeling.checkpoint import DEAD_PREFIXES
from tests import REPO, built_once
from tests.modeling.test_admapv2_checkpoint import BASE as ADMAPV2_BASE
from tests.modeling.test_admapv2_checkpoint import admapv2_official_keys, load_official_layout, meta_model
from tests.models import shared_export

TOL = 1e-4
# tiny_admapv2 laid out as ADMapv2 on Argoverse2 camera-only: 7 ring cameras, 60 x 30 m map,
# and the test-mode MPN of the published camera / AV2 configs (decodes decoder stack 0)
_TINY_VARIANTS = {
    "tiny_admapv2_av2_camera": PRESETS["tiny_admapv2"].replace(
        name="tiny_admapv2_av2_camera", modality="camera", mpn_test_mode=True, camera_names=AV2_CAMERAS,
        source_image_size=(2048, 2048), image_scale=0.1, image_size=padded_size((2048, 2048), 0.1),
        pc_range=(-30.0, -15.0, -10.0, 30.0, 15.0, 10.0), bev_h=30, bev_w=60,
        post_center_range=(-35.0, -20.0, -35.0, -20.0, 35.0, 20.0, 35.0, 20.0)),
}


def _params(model) -> int:
    return sum(p.numel() for p in model.parameters())


def _run(name: str):
    """(model, stripped, removed, inputs, official outputs, stripped outputs) of one tiny preset."""
    model = build_model(_TINY_VARIANTS.get(name, name), seed=0).eval()
    stripped, removed = strip_for_deploy(model, exportable=False)
    inputs = sample_inputs(model.cfg, num_points=3000, seed=4)
    official = OfficialInference(model)
    args = [inputs[k] for k in official.input_names]
    with torch.no_grad():
        ref = dict(zip(official.output_names, official(*args)))
        got = stripped.forward_deploy(**inputs)
        dep = model.forward_deploy(**inputs)
    for k in ("cls_logits", "pts_norm"):  # the official structure = the unstripped deploy forward
        torch.testing.assert_close(dep[k], ref[k], atol=1e-5, rtol=0)
    return model, stripped, removed, inputs, ref, got


@pytest.fixture(scope="module")
def runs():
    """name -> :func:`_run` of it, each built once for this module."""
    return built_once(_run)


@pytest.fixture(params=["tiny_maptrv2", "tiny_admapv2", "tiny_admapv2_av2_camera"])
def run(request, runs):
    return runs(request.param)


def test_stripped_equals_official_inference(run):
    _, _, _, _, ref, got = run
    for k in ("cls_logits", "pts_norm", "scores", "pts"):
        assert float((got[k] - ref[k]).abs().max()) <= TOL, k
    assert torch.equal(got["labels"], ref["labels"])


def test_removed_groups_and_param_counts(run):
    model, stripped, removed, _, _, _ = run
    cfg, head = model.cfg, model.pts_bbox_head
    groups = {r["group"]: r for r in removed}
    assert all(r["reason"] and r["params"] >= 0 for r in removed)
    assert removed_params(removed) == _params(model) - _params(stripped) > 0
    for name in ("seg_head", "pv_seg_head"):
        entry = groups[f"pts_bbox_head.{name}"]
        assert entry["params"] == _params(getattr(head, name)) > 0
        assert not entry.get("not_built")
        assert _params(getattr(stripped.pts_bbox_head, name)) == 0
    assert groups["depth_loss"]["params"] == 0
    assert not groups["depth_loss"].get("not_built")
    assert set(not_built(cfg)) == {"grid_mask"}  # every auxiliary part is built in these presets
    assert not any(r.get("not_built") and r["group"] != "grid_mask" for r in removed)
    q, m, e = cfg.num_vec, cfg.num_vec_one2many, 2 * cfg.embed_dims
    rows = groups[f"pts_bbox_head.instance_embedding.weight[{q}:{q + m}]"]
    assert rows["params"] == m * e
    emb = stripped.pts_bbox_head.instance_embedding.weight
    if cfg.family == "maptrv2":
        assert not rows.get("kept")
        assert tuple(emb.shape) == (q, e)
        torch.testing.assert_close(emb, head.instance_embedding.weight[:q], atol=0, rtol=0)
        assert set(stripped.state_dict()) <= set(model.state_dict())  # names kept
    else:
        assert rows["kept"] is True
        assert tuple(emb.shape) == (q + m, e)
        assert len(groups) == len(removed)


def test_one2many_drop_effect(run):
    model, _, _, inputs, _, _ = run
    effect = one2many_drop_effect(model, inputs)
    assert effect["num_vec_one2many"] == model.cfg.num_vec_one2many
    if model.cfg.family == "maptrv2":  # the one2one queries run alone: exact up to float rounding
        assert effect["cls_logits.max_abs_change"] <= 1e-5
        assert effect["pts_norm.max_abs_change"] <= 1e-5
        assert not effect["labels_changed"]
    else:
        assert effect["cls_logits.max_abs_change"] > 1e-4
        assert effect["pts_norm.max_abs_change"] > 1e-5
    assert one2many_drop_effect(build_model("tiny_camera", seed=0).eval(), inputs) is None


def test_deploy_wrapper_of_stripped_maptrv2_runs_the_sliced_queries(runs):
    model, _stripped, _, inputs, ref, _ = runs("tiny_maptrv2")
    wrapper = DeployModule(strip_for_deploy(model)[0]).eval()
    with torch.no_grad():
        out = dict(zip(wrapper.output_names, wrapper(*[inputs[k] for k in wrapper.input_names])))
    assert out["cls_logits"].shape[1] == model.cfg.num_vec
    assert float((out["cls_logits"] - ref["cls_logits"]).abs().max()) <= TOL


@pytest.fixture(scope="module")
def admapv2_dir():
    return shared_export("tiny_admapv2")


def test_admapv2_export_manifest(admapv2_dir, runs):
    from admap.deploy.triton import check_triton_entry

    m = json.loads((admapv2_dir / "manifest.json").read_text())
    st = m["stripped"]
    model, stripped, removed, _, _, _ = runs("tiny_admapv2")
    want = {r["group"]: r for r in removed if not r.get("kept")}
    got = {r["group"]: r for r in st["removed"]}
    assert got.keys() == want.keys()
    for g, r in want.items():
        assert got[g]["params"] == r["params"]
        assert got[g]["reason"] == r["reason"]
    for g in ("pts_bbox_head.seg_head", "pts_bbox_head.pv_seg_head", "depth_loss",
              "pts_bbox_head.transformer.decoder.0", "pts_bbox_head.cls_branches.0"):
        assert g in got
    assert st["removed_params_built"] == st["removed_params_listed"] == _params(model) - _params(stripped)
    assert st["params_deploy"] == m["params"] == _params(stripped)
    [kept] = st["kept"]
    assert kept["kept"]
    assert kept["params"] == 30 * 64
    assert kept["reason"]
    effect = st["one2many_drop_effect"]
    assert effect["cls_logits.max_abs_change"] > 0
    assert effect["pts_norm.max_abs_change"] > 0
    for section in (m["parity"]["frames"], st["official_inference_parity"]["frames"]):
        assert section
        for row in section:
            errs = [v for k, v in row.items() if k.endswith(("cls_logits.max_abs_err", "pts_norm.max_abs_err"))]
            assert errs
            assert max(errs) <= TOL
            assert all(v for k, v in row.items() if k.endswith("labels_identical"))
    import importlib.util

    extra = {"openvino"} if importlib.util.find_spec("openvino") else set()
    assert {k.split(".")[0] for k in st["official_inference_parity"]["frames"][0] if "." in k} == {
        "torch_stripped", "torchscript", "onnxruntime", *extra}
    assert check_triton_entry(admapv2_dir) == []


@pytest.fixture(scope="module")
def maptrv2_3d_dir():
    """A tiny MapTRv2 with the AV2 3-D head (x, y, z points) and the centerline class."""
    return shared_export("tiny_maptrv2_3d_centerline")


@pytest.mark.parametrize("model_dir", ["admapv2_dir", "maptrv2_3d_dir"])
def test_maptrv2_and_admapv2_exports_are_served(model_dir, request, frames):
    """The service's model side answers a frame with the exported graph, as the eager stripped
    model decodes it (one-to-many rows, 3-D points and the fourth class included)."""
    from admap.deploy.elements import elements_for
    from serve.predictor import Predictor
    from serve.settings import Settings

    d = request.getfixturevalue(model_dir)
    predictor = Predictor(Settings(model_dir=str(d), threads=1).check())
    cfg = predictor.cfg
    prepared = predictor.prepare({k: v for k, v in frames[1].items() if k != "gt.json"})
    outputs, _ = predictor.infer(prepared.inputs)
    answer = predictor.elements(outputs, 0.0)
    assert len(answer) == cfg.max_num
    assert all(len(e["points"]) == cfg.num_pts and all(len(p) == cfg.code_size for p in e["points"])
               and e["class"] == cfg.class_names[e["label"]] for e in answer)
    model = build_model(cfg.to_dict(), seed=0).eval()
    stripped, _ = strip_for_deploy(model, exportable=False)
    with torch.no_grad():
        eager = stripped.forward_deploy(**{k: torch.from_numpy(v) for k, v in prepared.inputs.items()})
    want = elements_for(cfg, eager)
    assert [e["class"] for e in answer] == [w.cls for w in want]
    got_pts = torch.tensor([e["points"] for e in answer], dtype=torch.float64)
    want_pts = torch.tensor(np.stack([w.points for w in want]))
    assert float((got_pts - want_pts).abs().max()) <= TOL + 1e-4  # answers are rounded to 0.1 mm


_BN_STATS = ("running_mean", "running_var", "num_batches_tracked")


def _numel(keys: dict[str, tuple], prefix: str, with_buffers: bool = False) -> int:
    return sum(math.prod(shape) for k, shape in keys.items() if k.startswith(prefix)
               and (with_buffers or not k.endswith(_BN_STATS)))


def _readme_params(preset: str) -> tuple[float, float]:
    """The "params full / deploy" column of ``preset``'s row in the README's Models table."""
    rows = [line for line in (REPO / "README.md").read_text().splitlines() if line.startswith(f"| `{preset}` |")]
    assert len(rows) == 1, f"README Models table: {len(rows)} rows for {preset}"
    full, deploy = rows[0].strip("| ").split("|")[-1].split("/")
    return float(full), float(deploy)


@pytest.mark.parametrize("preset", sorted(ADMAPV2_BASE))
def test_paper_size_admapv2_strip_report(preset):
    """Each ADMapv2 preset at paper size (meta tensors: nothing allocated), loaded from an
    official-layout checkpoint and stripped: the report names every removed group with the
    parameter count the official key list gives it, the one-to-many rows stay, the deploy
    model keeps the official names, and the README's figures are these."""
    keys = admapv2_official_keys(preset)
    model = meta_model(preset).eval()
    report = load_official_layout(model, keys)
    stripped, removed = strip_for_deploy(model, report, exportable=False)
    cfg = model.cfg
    groups = {r["group"]: r for r in removed}
    assert len(groups) == len(removed)
    assert all(r["reason"] for r in removed)
    final = cfg.final_decoder_index
    assert final == (2 if preset == "admapv2_nuscenes_fusion" else 0)
    built = [f"pts_bbox_head.transformer.decoder.{i}" for i in range(3) if i != final]
    built += [f"pts_bbox_head.cls_branches.{j}" for j in range(5)] + ["pts_bbox_head.seg_head",
                                                                      "pts_bbox_head.pv_seg_head"]
    dead = sorted(p.rstrip(".") for p in DEAD_PREFIXES)
    rows = "pts_bbox_head.instance_embedding.weight[50:200]"
    assert set(groups) == {*built, "depth_loss", rows, *dead, "grid_mask"}
    for g in built:  # counted from the official key list, not from our modules
        assert groups[g]["params"] == _numel(keys, g + ".") > 0, g
        assert not groups[g].get("kept"), g
    for g in dead:
        assert groups[g]["from_checkpoint"], g
        assert groups[g]["params"] == _numel(keys, g, with_buffers=True) > 0, g
    assert groups["depth_loss"]["params"] == 0
    assert groups["grid_mask"]["not_built"]
    assert groups[rows]["kept"] is True
    assert groups[rows]["params"] == 150 * 512
    full = _params(model)
    live = {k: v for k, v in keys.items() if not k.startswith(tuple(DEAD_PREFIXES))}
    assert full == _numel(live, "")
    deploy = _params(stripped)
    assert deploy == full - removed_params(removed) == full - sum(_numel(keys, g + ".") for g in built)
    assert tuple(stripped.pts_bbox_head.instance_embedding.weight.shape) == (200, 512)
    # the deploy model takes the same official checkpoint: every key loaded or named
    unused = {g + ".": groups[g]["reason"] for g in built}
    again = load_official_layout(stripped, keys, unused_prefixes=unused)
    assert set(again.loaded) == set(stripped.state_dict())
    assert set(again.unused) == set(keys) - set(stripped.state_dict())
    assert _readme_params(preset) == (round(full / 1e6, 1), round(deploy / 1e6, 1))
