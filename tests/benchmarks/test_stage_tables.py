"""The eager and the runtime stage tables of the FPS harness come from one stage table; the
runtime tables put every profiled µs on a stage, the unmapped row or the unattributed row."""
import importlib.util
from collections import Counter

import pytest

from admap import build_model
from admap.benchmarks.fps import stage_breakdown
from admap.benchmarks.runtime_stages import (
    NOT_STAGES,
    UNATTRIBUTED,
    UNMAPPED,
    graph_node_stages,
    openvino_stage_breakdown,
    ort_stage_breakdown,
    stage_table,
)
from admap.data.synthetic import generate_frame
from admap.deploy.frame_inputs import frame_inputs
from admap.deploy.quantize import profile_stage
from admap.deploy.runtime import ModelDir
from admap.deploy.strip import strip_for_deploy
from admap.modeling.stages import REST, STAGE_NAMES

HAVE_OPENVINO = importlib.util.find_spec("openvino") is not None


def check_runtime_table(table: dict, stage_names: list[str]) -> None:
    """The rows are the stages, then the unmapped and unattributed rows; every stage that has
    work is timed, the rows add up to the run, the share is the named rows' part of it."""
    rows = {r["stage"]: r["ms"] for r in table["stages"]}
    assert [r["stage"] for r in table["stages"]] == [*stage_names, UNMAPPED, UNATTRIBUTED], table
    assert all(rows[s] > 0 for s in stage_names), table
    assert min(rows.values()) >= 0, table
    assert table["runs"] == 2
    assert sum(rows.values()) == pytest.approx(table["run_ms"], rel=1e-9)
    assert 0.0 <= table["attributed_share"] <= 1.0
    named = sum(ms for s, ms in rows.items() if s not in NOT_STAGES)
    assert table["attributed_share"] == pytest.approx(named / table["run_ms"], rel=1e-9)


def test_every_stage_of_a_fusion_model_is_timed_in_every_table(fusion_model):
    md = ModelDir.open(fusion_model)
    model = build_model(md.manifest["config"], seed=0).eval()
    stripped, _ = strip_for_deploy(model, exportable=False)
    inputs = frame_inputs(generate_frame(0), model.cfg).arrays
    eager = stage_breakdown(stripped, inputs, 2)
    names = [r["stage"] for r in eager]
    assert names == [*STAGE_NAMES, REST]
    assert all(r["ms"] > 0 for r in eager), eager
    assert {r["stage"]: r["gflop"] > 0 for r in eager}["sparse encoder"]
    ort = ort_stage_breakdown(md, inputs, 1, 2)
    assert ort["profile"] == "onnxruntime per-node profile"
    check_runtime_table(ort, names)
    if HAVE_OPENVINO:
        ov = openvino_stage_breakdown(md, inputs, 1, 2)
        assert ov["profile"] == "openvino per-layer counters"
        check_runtime_table(ov, names)
        assert [r["stage"] for r in ov["stages"]] == [r["stage"] for r in ort["stages"]]


def test_profile_stage_leaves_unknown_names_unmapped():
    stages = {"node_Conv_1": "MPN", "relu_3": "decoder", "node_TopK_2": REST}
    assert profile_stage("node_Conv_1/WithoutBiases", stages) == "MPN"
    assert profile_stage("fused node_Conv_1/MatMulAddFusion", stages) == "MPN"
    assert profile_stage("node_Conv_1_token_7", stages) == "MPN"
    assert profile_stage("node_TopK_2", stages) == REST
    assert profile_stage("Gather_token_12", stages) is None


def test_graph_node_stages_stage_made_nodes_by_names_then_neighbours():
    stages = {"node_Conv_1": "MPN", "relu_3": "decoder"}
    nodes = {
        "node_Conv_1/WithoutBiases": (["node_Conv_1/WithoutBiases"], ["t0"], ["t1"]),
        "Reorder_9": (["Reorder_9"], ["t1"], ["t2"]),       # feeds the fused node: its stage
        "fused x": (["fused x", "relu_3"], ["t2"], ["t3"]),   # an output tensor's name
        "Convert_out": (["Convert_out"], ["t3"], ["out"]),  # feeds nothing: the producer's stage
        "Lonely_5": (["Lonely_5"], ["p"], ["q"]),           # no name, no staged neighbour
    }
    got, by_neighbour = graph_node_stages(nodes, stages)
    assert got == {"node_Conv_1/WithoutBiases": "MPN", "Reorder_9": "decoder", "fused x": "decoder",
                   "Convert_out": "decoder", "Lonely_5": None}
    assert by_neighbour == {"Reorder_9", "Convert_out"}


def test_stage_table_reports_unmapped_and_unattributed_apart():
    t = stage_table("p", ["MPN", REST], Counter({"MPN": 6000.0, REST: 1000.0, None: 1000.0}), 10000.0, 2,
                    Counter({"Gather_token_1": 1000.0, "Zero_2": 0.0}), 500.0)
    assert t["stages"] == [{"stage": "MPN", "ms": 3.0}, {"stage": REST, "ms": 0.5},
                           {"stage": UNMAPPED, "ms": 0.5}, {"stage": UNATTRIBUTED, "ms": 1.0}]
    assert t["run_ms"] == 5.0
    assert t["attributed_share"] == pytest.approx(0.7)
    assert t["mapped_by_neighbour_ms"] == 0.25
    assert t["unmapped_top"] == [{"node": "Gather_token_1", "ms": 0.5}]
    # counters that round above the timed run: the run is their sum, nothing is negative
    over = stage_table("p", ["MPN"], Counter({"MPN": 1100.0}), 1000.0, 1)
    assert over["run_ms"] == 1.1
    assert over["attributed_share"] == 1.0
    assert {r["stage"]: r["ms"] for r in over["stages"]}[UNATTRIBUTED] == 0.0
