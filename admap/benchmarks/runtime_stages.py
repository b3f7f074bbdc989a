"""Per-stage tables of the runtime backends from their own profilers: the FPS harness's
ONNX Runtime and OpenVINO stage breakdowns.

Both map what the runtime executed back to the ONNX nodes of the graph and those to the one
stage table (:mod:`admap.modeling.stages`, through :func:`admap.deploy.quantize.profile_stages`)
by :func:`graph_node_stages` over the graph the runtime ran (ONNX Runtime's optimized graph,
OpenVINO's runtime model): a node's own name, the names of what it was made from (its output
tensors, the layers OpenVINO fused into it), and where none is an ONNX node or tensor, the
stage of its neighbours in that graph (layout reorders, the ops a node was decomposed into).
Every table has the same rows: the stages of the graph in table order, :data:`REST` (the
head's own nodes), then :data:`UNMAPPED` (executed nodes no name or neighbour ties to a
stage) and :data:`UNATTRIBUTED` (run time that no profiled node accounts for: scheduling,
shape inference, the runtime's own work), so that a table sums to the run and its
``attributed_share`` (named stages / run) hides nothing.
"""
from __future__ import annotations

import json
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from admap.deploy.geometry import graph_feeds
from admap.deploy.runtime import ModelDir, OpenVinoBackend, OpenVinoInt8Backend, OrtBackend
from admap.modeling.stages import REST, ordered

UNMAPPED = "unmapped nodes"
UNATTRIBUTED = "unattributed"
NOT_STAGES = (UNMAPPED, UNATTRIBUTED)
# the share of a run a stage table should put on named stages (rows outside NOT_STAGES)
ATTRIBUTED_SHARE_TARGET = 0.95
ORT_BACKENDS = ("ort", "ort-int8")
OPENVINO_BACKENDS = ("openvino", "openvino-int8")
PROFILED_BACKENDS = ORT_BACKENDS + OPENVINO_BACKENDS


def graph_stages(model: ModelDir) -> dict[str, str]:
    """Node and tensor name -> stage of the directory's ONNX graph (names and metadata only:
    the weights stay on disk)."""
    import onnx

    from admap.deploy.quantize import profile_stages

    return profile_stages(onnx.load(str(model.file("onnx")), load_external_data=False))


def stage_table(profile: str, stage_names, node_us: dict[str | None, float], run_us: float, runs: int,
                unmapped: Counter | None = None, by_neighbour_us: float = 0.0) -> dict:
    """One stage table: ``node_us`` is stage (None: unmapped) -> profiled µs over ``runs``
    runs that took ``run_us`` in all. Rows in ms per run: the stages of ``stage_names`` and
    :data:`REST`, then :data:`UNMAPPED` and :data:`UNATTRIBUTED`; the run is the larger of
    ``run_us`` and the profiled total (the counters round), so the rows add up to it."""
    named = {s: node_us.get(s, 0.0) for s in ordered(set(stage_names) | {REST})}
    unmapped_us = node_us.get(None, 0.0)
    profiled = sum(named.values()) + unmapped_us
    total = max(run_us, profiled)
    per_run = max(1, runs) * 1e3
    rows = [{"stage": s, "ms": t / per_run} for s, t in named.items()]
    rows += [{"stage": UNMAPPED, "ms": unmapped_us / per_run},
             {"stage": UNATTRIBUTED, "ms": (total - profiled) / per_run}]
    return {"profile": profile, "runs": runs, "run_ms": total / per_run, "stages": rows,
            "attributed_share": sum(named.values()) / total if total > 0 else 0.0,
            "mapped_by_neighbour_ms": by_neighbour_us / per_run,
            "unmapped_top": [{"node": n, "ms": t / per_run} for n, t in (unmapped or Counter()).most_common(5)
                             if t > 0]}


def ort_stage_breakdown(model: ModelDir, inputs: dict, threads: int, iters: int) -> dict:
    """Stage table (:func:`stage_table`) of an ONNX Runtime session from its per-node profile:
    ``iters`` runs after the first, each node's kernel time summed per stage, nodes staged by
    :func:`graph_node_stages` over the session's optimized graph."""
    from admap.deploy.quantize import profile_stage

    stages = graph_stages(model)
    with tempfile.TemporaryDirectory(prefix="admap_prof_") as d:
        backend = OrtBackend(model, threads, spin=False, profile=str(Path(d) / "ort"),
                             optimized=str(Path(d) / "optimized.onnx"))
        for _ in range(iters + 1):
            backend.run(inputs)
        events = json.loads(Path(backend.session.end_profiling()).read_text())
        by_node, by_neighbour = graph_node_stages(ort_graph(Path(d) / "optimized.onnx"), stages)
        del backend
    runs = sorted((e for e in events if e.get("cat") == "Session" and e.get("name") == "model_run"),
                  key=lambda e: e["ts"])
    node_us: Counter = Counter()
    unmapped: Counter = Counter()
    neighbour_us = 0.0
    if runs:
        after = runs[0]["ts"] + runs[0]["dur"]
        for e in events:
            if e.get("cat") == "Node" and e["name"].endswith("_kernel_time") and e["ts"] >= after:
                name = e["name"][: -len("_kernel_time")]
                stage = by_node[name] if name in by_node else profile_stage(name, stages)
                node_us[stage] += e["dur"]
                if stage is None:
                    unmapped[name] += e["dur"]
                elif name in by_neighbour:
                    neighbour_us += e["dur"]
    return stage_table("onnxruntime per-node profile", stages.values(), node_us,
                       sum(e["dur"] for e in runs[1:]), max(0, len(runs) - 1), unmapped, neighbour_us)


def graph_node_stages(nodes: dict[str, tuple[list[str], list[str], list[str]]],
                      stages: dict[str, str]) -> tuple[dict[str, str | None], set[str]]:
    """Node name -> stage (None: unmapped) for every node of an executed graph, and the names
    staged by their neighbours. ``nodes``: name -> (names it may carry, input edges, output
    edges), edges named alike at both ends.

    A node takes the stage of the first of its names that is an ONNX node or tensor
    (:func:`admap.deploy.quantize.profile_stage`); a node with none takes the most common
    stage among the nodes it feeds, else among those that feed it, repeated until nothing
    changes (a reorder belongs to the kernel it prepares the input of)."""
    from admap.deploy.quantize import profile_stage

    out: dict[str, str | None] = {
        name: next((s for s in (profile_stage(n, stages) for n in names if n) if s), None)
        for name, (names, _, _) in nodes.items()}
    producer = {e: name for name, (_, _, outs) in nodes.items() for e in outs}
    readers: dict[str, list[str]] = {}
    for name, (_, ins, _) in nodes.items():
        for e in ins:
            readers.setdefault(e, []).append(name)
    near = {name: ([r for e in outs for r in readers.get(e, [])], [producer[e] for e in ins if e in producer])
            for name, (_, ins, outs) in nodes.items()}
    by_neighbour: set[str] = set()
    changed = True
    while changed:
        changed = False
        for name in nodes:
            if out[name] is not None:
                continue
            for side in near[name]:
                found = Counter(out[n] for n in side if out.get(n))
                if found:
                    out[name] = found.most_common(1)[0][0]
                    by_neighbour.add(name)
                    changed = True
                    break
    return out, by_neighbour


def ort_graph(path: Path) -> dict[str, tuple[list[str], list[str], list[str]]]:
    """:func:`graph_node_stages` input of ONNX Runtime's optimized graph: a node may carry its
    name or the name of an output tensor (ONNX Runtime keeps the tensors of nodes it rewrites)."""
    import onnx

    graph = onnx.load(str(path), load_external_data=False).graph
    return {n.name: ([n.name, *n.output], list(n.input), list(n.output)) for n in graph.node if n.name}


def openvino_graph(compiled) -> dict[str, tuple[list[str], list[str], list[str]]]:
    """:func:`graph_node_stages` input of an OpenVINO compiled model's runtime graph: a layer
    may carry its name or one of the layers the plugin fused into it (``originalLayersNames``)."""
    out = {}
    for op in compiled.get_runtime_model().get_ops():
        rt = op.get_rt_info()
        fused = rt["originalLayersNames"].astype(str).split(",") if "originalLayersNames" in rt else []
        name = op.get_friendly_name()
        ins = [f"{i.get_source_output().get_node().get_friendly_name()}:{i.get_source_output().get_index()}"
               for i in op.inputs()]
        out[name] = ([name, *fused], ins, [f"{name}:{o.get_index()}" for o in op.outputs()])
    return out


def _layer_us(info) -> Counter:
    """Layer name -> reported µs of ``get_profiling_info()`` (summed over equal names)."""
    us: Counter = Counter()
    for p in info:
        us[p.node_name] += p.real_time.total_seconds() * 1e6
    return us


def openvino_stage_breakdown(model: ModelDir, inputs: dict, threads: int, iters: int,
                             backend: str = "openvino") -> dict:
    """Stage table (:func:`stage_table`) of OpenVINO's CPU plugin from its per-layer counters
    (a separate compiled model with ``PERF_COUNT`` on, the backend's other settings): ``iters``
    runs after the first, each timed around the infer request.

    The plugin reports each layer's mean over every run of the request so far, so the time of
    the counted runs is ``(iters + 1) * mean_after - first``; layers staged by
    :func:`graph_node_stages` over the runtime graph."""
    from admap.deploy.quantize import profile_stage

    stages = graph_stages(model)
    runner = (OpenVinoInt8Backend if backend == "openvino-int8" else OpenVinoBackend)(model, threads, profile=True)
    request = runner.request
    feeds = graph_feeds(runner.geometry, inputs)  # the kept plan: timed as served
    feed = {k: np.ascontiguousarray(feeds[k]) for k in runner.input_names}
    request.infer(feed, share_inputs=True)
    first = _layer_us(request.get_profiling_info())
    run_us = 0.0
    for _ in range(iters):
        t0 = time.perf_counter()
        request.infer(feed, share_inputs=True)  # the run, not a copy of the inputs
        run_us += (time.perf_counter() - t0) * 1e6
    after = _layer_us(request.get_profiling_info())
    by_layer, by_neighbour = graph_node_stages(openvino_graph(runner.compiled), stages)
    node_us: Counter = Counter()
    unmapped: Counter = Counter()
    neighbour_us = 0.0
    for name, mean in after.items():
        us = max(0.0, (iters + 1) * mean - first.get(name, 0.0))
        stage = by_layer[name] if name in by_layer else profile_stage(name, stages)
        node_us[stage] += us
        if stage is None:
            unmapped[name] += us
        elif name in by_neighbour:
            neighbour_us += us
    return stage_table("openvino per-layer counters", stages.values(), node_us, run_us, iters,
                       unmapped, neighbour_us)


def runtime_stage_breakdown(backend: str, model: ModelDir, inputs: dict, threads: int, iters: int) -> dict:
    """The stage table of one profiled runtime backend (:data:`PROFILED_BACKENDS`) over
    ``model`` (the int8 directory for the int8 backends)."""
    if backend in ORT_BACKENDS:
        return ort_stage_breakdown(model, inputs, threads, iters)
    if backend in OPENVINO_BACKENDS:
        return openvino_stage_breakdown(model, inputs, threads, iters, backend)
    raise ValueError(f"no runtime profile for backend {backend!r}; one of {PROFILED_BACKENDS}")
