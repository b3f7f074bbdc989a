"""admap.modeling.stages: one table of stages by module path, exclusive per-stage figures."""
import pytest
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from admap import build_model
from admap.deploy.sample_inputs import sample_inputs
from admap.deploy.strip import count_flops, strip_for_deploy
from admap.modeling.stages import REST, STAGE_NAMES, StageMeter, model_stages, ordered, stage_flops, stage_of


@pytest.mark.parametrize(("path", "stage"), [
    ("img_backbone.layer1.0.conv1", "image backbone+FPN"),
    ("pts_bbox_head.transformer.encoder", "LSS geometry+pooling"),
    ("pts_bbox_head.transformer.encoder.depth_net.mlp", "DepthNet"),
    ("pts_bbox_head.transformer.encoder.downsample.0", "LSS convs"),
    ("lidar_modal_extractor.voxelize", "voxelization"),
    ("lidar_modal_extractor.backbone.conv_input", "sparse encoder"),
    ("pts_bbox_head.transformer.decoder.2.layers.0", "decoder"),
    ("pts_bbox_head.cls_branches.5", "decoder"),
    ("pts_bbox_head.coder", REST),
    ("img_backbone_extra", REST),  # a prefix matches whole path components only
    ("", REST),
])
def test_stage_of_takes_the_longest_prefix(path, stage):
    assert stage_of(path) == stage


def test_ordered_is_table_order_rest_last():
    assert ordered({REST, "decoder", "image backbone+FPN"}) == ["image backbone+FPN", "decoder", REST]


@pytest.fixture(scope="module")
def tiny_fusion():
    model = build_model("tiny_fusion", seed=0).eval()
    stripped, inputs = strip_for_deploy(model, exportable=False)[0], sample_inputs(model.cfg, seed=1)
    with torch.no_grad():
        stripped.forward_deploy(**inputs)  # the first call does one-time work (cached workspaces)
    return stripped, inputs


def test_a_fusion_model_has_every_stage(tiny_fusion):
    model, _ = tiny_fusion
    assert model_stages(model) == list(STAGE_NAMES)
    assert "voxelization" not in model_stages(build_model("tiny_camera", seed=0))


def test_stage_flops_add_up_to_the_forward(tiny_fusion):
    """Exclusive counts: the DepthNet's FLOPs are not also counted in the LSS transform, and
    the stages plus the rest are the whole forward."""
    model, inputs = tiny_fusion
    flops = stage_flops(model, inputs)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model.forward_deploy(**inputs)
    assert sum(flops.values()) == pytest.approx(counter.get_total_flops()) == count_flops(model, inputs)
    weighted = ("image backbone+FPN", "DepthNet", "LSS convs", "sparse encoder", "fuser", "MPN", "decoder")
    assert all(flops[s] > 0 for s in weighted), flops
    assert flops["voxelization"] == 0  # integer work only


class _Clock:
    now = 0.0


class _Work(nn.Module):
    """Advances the clock by ``cost`` and runs its children."""

    def __init__(self, cost: float, **children):
        super().__init__()
        self.cost = cost
        for name, child in children.items():
            setattr(self, name, child)

    def forward(self):
        _Clock.now += self.cost
        for child in self.children():
            child()


class _Toy(nn.Module):
    def __init__(self):
        super().__init__()
        self.img_backbone = _Work(3.0)
        self.lidar_modal_extractor = _Work(2.0, voxelize=_Work(5.0), backbone=_Work(7.0))
        self.pts_bbox_head = nn.Module()
        self.pts_bbox_head.cls_branches = nn.ModuleList([_Work(11.0), _Work(13.0)])  # never called itself

    def forward_deploy(self):
        _Clock.now += 1.0
        self.img_backbone()
        self.lidar_modal_extractor()
        self.pts_bbox_head.cls_branches[1]()


def test_meter_attributes_to_the_innermost_stage_running():
    """Exclusive figures: the voxelizer's time is its own, not its branch's; the members of a
    module list are measured though the list is never called; the rest is outside every stage."""
    toy = _Toy()
    with StageMeter(toy, lambda: _Clock.now) as meter:
        toy.forward_deploy()  # outside measure(): not attributed
        got = meter.measure(toy.forward_deploy)
    assert got == {"image backbone+FPN": 3.0, "voxelization": 5.0, "sparse encoder": 9.0, "decoder": 13.0, REST: 1.0}
    assert not toy.img_backbone._forward_pre_hooks  # hooks live inside the context only
