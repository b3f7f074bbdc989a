"""LSS view-transform benchmark: geometry + cell pooling, the sequential scatter it replaced
vs the blocked segmented sum, in eager PyTorch, ONNX Runtime and OpenVINO (the library
behind ``benchmarks/lss.py``).

The stage timed is what the FPS harness calls "LSS geometry + pooling": from the DepthNet's
depth softmax and context (random, fixed) and the rig's calibration to the pooled BEV map
``bev_pooled`` (B, C * nz, ny, nx), at the preset's real sizes (``nuscenes_fusion``: six
cameras, 15 x 25 features, 68 depth bins, 256 channels, 400 x 200 cells). Two formulations:

* ``old``: frustum features ``depth * context`` of every (pixel, bin), summed into cells by
  ``scatter_add`` (one sequential ScatterElements(add) in ONNX, with its int64 index
  expanded to (entries, C)); kept here only as the reference;
* ``new``: ``LSSTransform``'s export formulation without a plan: entries sorted by cell in
  the graph, each run summed by blocked masked matmuls (``admap.modeling.camera.lss.pool_cells``);
  eager also with its per-calibration geometry cache (``new_torch_cached``);
* ``planned``: what the deploy graphs run: the cell plan made once per calibration (geometry
  graph + :mod:`admap.structures.cell_plan`) and fed in, the pooling
  (``admap.modeling.camera.lss.pool_planned``) in the graph; ``plan`` times making one plan
  (geometry graph on ONNX Runtime + planning), what an uncached run adds.

Fusion presets also time ``ADMap.fuse``'s bicubic resize of the lidar BEV: one bicubic
``F.interpolate`` (a Resize node) vs two matmuls with constant matrices.

Every backend of a formulation runs the same inputs; the rounds are interleaved (each round
calls every column once, in a rotated order), so the machine's slow spells fall on all of
them. Exactness: max abs difference of each output to a float64 sum of the same entries.

    python benchmarks/lss.py [--config nuscenes_fusion] [--threads 2] [--repeat 7] [--json OUT]
                             [--no-openvino]
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from admap.benchmarks.common import machine
from admap.config.resolve import resolve_config
from admap.deploy.onnx_export import export_onnx_graph
from admap.deploy.sample_inputs import camera_rig
from admap.modeling.bicubic import bicubic_resize
from admap.modeling.camera.geometry import frustum_to_lidar
from admap.modeling.camera.lss import LSSTransform, flat_cell_index, pool_planned, voxel_cells
from admap.structures.cell_plan import PLAN_INPUTS, plan_cells

__all__ = [
    "NewPooling",
    "NewResize",
    "OldPooling",
    "OldResize",
    "build_lss",
    "lidar_bev_input",
    "main",
    "reference_pooled",
    "stage_inputs",
]


def build_lss(cfg, exportable: bool, seed: int = 0) -> LSSTransform:
    """The preset's LSS view transform with seeded random weights."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return LSSTransform(cfg.embed_dims, cfg.embed_dims, cfg.feat_down_sample, list(cfg.pc_range),
                            list(cfg.lss_voxel_size), list(cfg.dbound), downsample=cfg.lss_downsample,
                            depthnet_cfg=dict(use_dcn=cfg.depthnet_dcn, aspp_mid_channels=cfg.aspp_mid_channels),
                            exportable=exportable).eval()


def stage_inputs(cfg, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """(depth (N, D, fH, fW) softmax, context (N, C, fH, fW), camera2ego, intrinsics,
    img_aug, lidar2ego) of one frame of the preset's rig."""
    gen = torch.Generator().manual_seed(seed)
    fh, fw = (s // cfg.feat_down_sample for s in cfg.image_size)
    n = cfg.num_cams
    d = int((cfg.dbound[1] - cfg.dbound[0]) / cfg.dbound[2])
    depth = torch.randn(n, d, fh, fw, generator=gen).mul(3.0).softmax(dim=1)
    context = torch.randn(n, cfg.embed_dims, fh, fw, generator=gen)
    c2e, k, aug = camera_rig(cfg)
    l2e = torch.eye(4)
    l2e[:3, 3] = torch.tensor([0.9, 0.0, 1.8])
    return depth, context, c2e[None], k[None], aug[None], l2e[None]


class _Stage(nn.Module):
    def __init__(self, lss: LSSTransform, image_hw: tuple[int, int]):
        super().__init__()
        self.lss = lss
        self.image_hw = tuple(image_hw)

    def _geom(self, depth, c2e, k, aug, l2e):
        fh, fw = depth.shape[-2:]
        return self.lss.geometry(c2e, k, aug, l2e, self.image_hw, (fh, fw), depth.dtype)


class NewPooling(_Stage):
    """Geometry + pooling of ``LSSTransform`` as it is built (``exportable`` or eager)."""

    def forward(self, depth, context, c2e, k, aug, l2e):
        _, plan = self._geom(depth, c2e, k, aug, l2e)
        return self.lss.pool(depth, context, plan, c2e.shape[0])


class OldPooling(_Stage):
    """The replaced formulation: frustum features summed by ``scatter_add`` (reference only)."""

    def forward(self, depth, context, c2e, k, aug, l2e):
        lss, b = self.lss, c2e.shape[0]
        frustum = lss.frustum(self.image_hw, depth.shape[-2:], depth.device).to(depth.dtype)
        geom = frustum_to_lidar(frustum, c2e, k, aug, l2e)
        index = flat_cell_index(*voxel_cells(geom.reshape(b, -1, 3), lss.dx, lss.bx, lss.grid), lss.grid)
        feats = depth.unsqueeze(-1) * context.permute(0, 2, 3, 1).unsqueeze(1)
        feats = feats.reshape(-1, lss.C)
        nx, ny, nz = lss.grid
        rows = b * nz * ny * nx
        out = feats.new_zeros(rows + 1, lss.C)
        out = out.scatter_add(0, index.reshape(-1, 1).expand(feats.shape[0], lss.C), feats)
        return out[:rows].view(b, nz, ny, nx, lss.C).permute(0, 1, 4, 2, 3)


class PlannedPooling(nn.Module):
    """The deploy graphs' pooling from a cell plan (made outside, once per calibration)."""

    def __init__(self, lss: LSSTransform):
        super().__init__()
        self.lss = lss

    def forward(self, depth, context, pair_entry, cell_pairs, cell_slot):
        return pool_planned(depth, context, pair_entry, cell_pairs, cell_slot, self.lss.grid)


class CellIndex(_Stage):
    """The geometry graph: calibration -> the cell of every frustum entry."""

    def forward(self, depth, c2e, k, aug, l2e):
        return self.lss.cell_index(c2e, k, aug, l2e, self.image_hw, tuple(depth.shape[-2:]), depth.dtype)


class OldResize(nn.Module):
    """``ADMap.fuse``'s resize as it was: one bicubic ``F.interpolate`` (a Resize node)."""

    def __init__(self, size: tuple[int, int]):
        super().__init__()
        self.size = tuple(size)

    def forward(self, lidar_bev):
        return F.interpolate(lidar_bev.permute(0, 1, 3, 2), size=self.size, mode="bicubic", align_corners=False)


class NewResize(OldResize):
    """``ADMap.fuse``'s resize now: two matmuls with constant interpolation matrices."""

    def forward(self, lidar_bev):
        return bicubic_resize(lidar_bev.permute(0, 1, 3, 2), self.size)


def lidar_bev_input(cfg, seed: int = 0) -> torch.Tensor:
    """A random sparse-encoder output (1, C * Z', X', Y') of the preset's size (three
    stride-2 stages, each padded as the config says)."""
    xy = list(cfg.sparse_shape[:2])
    for pads in cfg.sparse_encoder_paddings[:-1]:
        p = pads[-1]
        pxy = p[:2] if isinstance(p, (tuple, list)) else (p, p)
        xy = [(n + 2 * q - 3) // 2 + 1 for n, q in zip(xy, pxy)]
    return torch.randn(1, cfg.lidar_bev_channels, *xy, generator=torch.Generator().manual_seed(seed))


def reference_pooled(lss: LSSTransform, inputs, image_hw) -> torch.Tensor:
    """float64 cell sums of ``depth * context`` over the same cells (index_put accumulate)."""
    depth, context, c2e, k, aug, l2e = inputs
    b = c2e.shape[0]
    frustum = lss.frustum(image_hw, depth.shape[-2:]).to(depth.dtype)
    geom = frustum_to_lidar(frustum, c2e, k, aug, l2e)
    index = flat_cell_index(*voxel_cells(geom.reshape(b, -1, 3), lss.dx, lss.bx, lss.grid), lss.grid)
    feats = (depth.double().unsqueeze(-1) * context.double().permute(0, 2, 3, 1).unsqueeze(1)).reshape(-1, lss.C)
    nx, ny, nz = lss.grid
    rows = b * nz * ny * nx
    out = feats.new_zeros(rows + 1, lss.C).index_put((index.reshape(-1),), feats, accumulate=True)
    return out[:rows].view(b, nz, ny, nx, lss.C).permute(0, 1, 4, 2, 3).reshape(b, nz, lss.C, ny * nx)


def _ort_session(path: str, threads: int):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.enable_cpu_mem_arena = False
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.enable_profiling = False
    return ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])


def _openvino_request(path: str, threads: int):
    import openvino as ov

    core = ov.Core()
    config = {"INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
              "INFERENCE_PRECISION_HINT": "f32"}
    compiled = core.compile_model(core.read_model(path), "CPU", config)
    return compiled, compiled.create_infer_request()


def backends(name: str, module: nn.Module, exportable: nn.Module, inputs, tmp: str, threads: int,
             openvino: bool, res: dict) -> dict:
    """Callables (returning a numpy ``bev_pooled``) of one formulation on every backend."""
    feeds = [t.numpy() for t in inputs]

    def eager():
        with torch.no_grad():
            return module(*inputs).contiguous().numpy()

    fns = {f"{name}_torch": eager}
    path = f"{tmp}/{name}.onnx"
    t = time.perf_counter()
    export_onnx_graph(exportable, tuple(inputs), path)
    res[f"{name}_export_s"] = time.perf_counter() - t
    import onnx

    res[f"{name}_onnx_ops"] = sorted({n.op_type for n in onnx.load(path).graph.node})
    sess = _ort_session(path, threads)
    names = [i.name for i in sess.get_inputs()]
    fns[f"{name}_ort"] = lambda: sess.run(None, dict(zip(names, feeds)))[0]
    if openvino:
        try:
            compiled, request = _openvino_request(path, threads)
        except Exception as exc:  # a missing or failing OpenVINO skips the column
            res[f"{name}_openvino"] = f"skipped ({type(exc).__name__}: {exc})"
        else:
            port = compiled.outputs[0]
            fns[f"{name}_openvino"] = lambda: np.array(request.infer(feeds)[port])
    return fns


def measure(fns: dict, repeat: int) -> dict:
    """One warm-up call each, then ``repeat`` interleaved rounds in rotated order: per column
    the wall times (ms), best, median and spread (max - min over min), and the CPU time of
    the process (all its threads, ms; what a shared machine's other load inflates least)."""
    res = {name: {"out": fn(), "times": [], "cpu_times": []} for name, fn in fns.items()}
    names = list(fns)
    for r in range(repeat):
        shift = r % len(names)
        for name in names[shift:] + names[:shift]:
            c, t = time.process_time(), time.perf_counter()
            fns[name]()
            res[name]["times"].append((time.perf_counter() - t) * 1e3)
            res[name]["cpu_times"].append((time.process_time() - c) * 1e3)
    for v in res.values():
        ts = v["times"]
        v["best"], v["median"] = min(ts), statistics.median(ts)
        v["spread"] = (max(ts) - min(ts)) / min(ts)
        v["cpu_median"] = statistics.median(v["cpu_times"])
    return res


def run(cfg_name: str = "nuscenes_fusion", threads: int = 2, repeat: int = 7, openvino: bool = True) -> dict:
    torch.set_num_threads(threads)
    cfg = resolve_config(cfg_name)
    inputs = stage_inputs(cfg)
    eager_lss, export_lss = build_lss(cfg, False), build_lss(cfg, True)
    hw = tuple(cfg.image_size)
    res: dict = {"config": cfg_name, "threads": threads, "repeat": repeat, "machine": machine(),
                 "entries": int(inputs[0].numel()), "channels": cfg.embed_dims}
    fns = {}
    with tempfile.TemporaryDirectory() as tmp:
        fns.update(backends("old", OldPooling(eager_lss, hw), OldPooling(export_lss, hw), inputs, tmp,
                            threads, openvino, res))
        fns.update(backends("new", NewPooling(export_lss, hw), NewPooling(export_lss, hw), inputs, tmp,
                            threads, openvino, res))
        depth, context, c2e, k, aug, l2e = inputs
        geo = CellIndex(export_lss, hw)
        with torch.no_grad():
            index = geo(depth, c2e, k, aug, l2e).numpy()
        n, d, fh, fw = depth.shape

        def make_plan(index):
            return plan_cells(index, export_lss.grid, n, d, fh * fw)

        plan = make_plan(index)
        res["plan_shapes"] = {name: list(plan[name].shape) for name in PLAN_INPUTS}
        planned_inputs = (depth, context, *(torch.from_numpy(plan[name]) for name in PLAN_INPUTS))
        fns.update(backends("planned", PlannedPooling(export_lss), PlannedPooling(export_lss), planned_inputs,
                            tmp, threads, openvino, res))
        geo_inputs = (depth, c2e, k, aug, l2e)
        export_onnx_graph(geo, geo_inputs, f"{tmp}/geometry.onnx")
        geo_sess = _ort_session(f"{tmp}/geometry.onnx", threads)
        geo_feeds = dict(zip([i.name for i in geo_sess.get_inputs()], [t.numpy() for t in geo_inputs]))
        fns["plan_ort"] = lambda: make_plan(geo_sess.run(None, geo_feeds)[0])
        cached = NewPooling(eager_lss, hw)

        def eager_cached():
            with torch.no_grad():
                return cached(*inputs).contiguous().numpy()

        fns["new_torch_cached"] = eager_cached
        rows = measure(fns, repeat)
        resize = {}
        if cfg.fusion:
            lidar = lidar_bev_input(cfg)
            size = (cfg.bev_h, cfg.bev_w)
            resize.update(backends("resize_old", OldResize(size), OldResize(size), (lidar,), tmp, threads,
                                   openvino, res))
            resize.update(backends("resize_new", NewResize(size), NewResize(size), (lidar,), tmp, threads,
                                   openvino, res))
            resize_rows = measure(resize, repeat)
            with torch.no_grad():
                ref64 = F.interpolate(lidar.double().permute(0, 1, 3, 2), size=size, mode="bicubic",
                                      align_corners=False).numpy()
            for row in resize_rows.values():
                row["max_abs_err_vs_f64"] = float(np.abs(row.pop("out").astype(np.float64) - ref64).max())
            res["resize_rows"] = resize_rows
    with torch.no_grad():
        ref = reference_pooled(eager_lss, inputs, hw).numpy()
    plan_row = rows.pop("plan_ort")
    plan_out = plan_row.pop("out")
    res["plan_identical_to_eager_geometry"] = all(np.array_equal(plan_out[k], plan[k]) for k in PLAN_INPUTS)
    res["plan_row"] = plan_row
    for row in rows.values():
        out = row.pop("out")
        row["max_abs_err_vs_f64"] = float(np.abs(out.astype(np.float64).reshape(ref.shape) - ref).max())
    res["reference_max_abs"] = float(np.abs(ref).max())
    res["rows"] = rows
    for backend in ("torch", "ort", "openvino"):
        o, n = rows.get(f"old_{backend}"), rows.get(f"new_{backend}")
        if o and n:
            per_round = [a / b for a, b in zip(n["times"], o["times"])]
            res[f"ratio_{backend}"] = {"best": n["best"] / o["best"], "median": n["median"] / o["median"],
                                       "paired_median": statistics.median(per_round),
                                       "cpu_median": n["cpu_median"] / o["cpu_median"]}
        p = rows.get(f"planned_{backend}")
        if o and p:
            res[f"ratio_planned_{backend}"] = {"best": p["best"] / o["best"], "median": p["median"] / o["median"],
                                               "paired_median": statistics.median(
                                                   a / b for a, b in zip(p["times"], o["times"])),
                                               "with_plan_median": (p["median"] + plan_row["median"]) / o["median"]}
    if "old_torch" in rows and "new_torch_cached" in rows:
        n, o = rows["new_torch_cached"], rows["old_torch"]
        res["ratio_torch_cached"] = {"best": n["best"] / o["best"], "median": n["median"] / o["median"],
                                     "cpu_median": n["cpu_median"] / o["cpu_median"]}
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="nuscenes_fusion")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--no-openvino", action="store_true")
    args = ap.parse_args(argv)
    res = run(args.config, args.threads, args.repeat, not args.no_openvino)
    m = res["machine"]
    print(f"{m['cpu']} ({m['cores']} cores), vector extensions: {' '.join(m['vector_extensions'])}, "
          f"torch dispatch {m['torch_cpu_capability']}, {res['threads']} threads")
    print(f"{res['config']}: {res['entries']} (pixel, bin) entries x {res['channels']} channels, "
          f"{res['repeat']} interleaved rounds")
    print(f"{'column':<18} {'best ms':>9} {'median ms':>10} {'spread':>7} {'cpu ms (median)':>16} "
          f"{'max |err| vs f64':>17}")
    for name, row in res["rows"].items():
        print(f"{name:<18} {row['best']:>9.1f} {row['median']:>10.1f} {row['spread']:>6.0%} "
              f"{row['cpu_median']:>16.1f} {row['max_abs_err_vs_f64']:>17.2e}")
    if "resize_rows" in res:
        print("bicubic resize of the lidar BEV in ADMap.fuse:")
        for name, row in res["resize_rows"].items():
            print(f"{name:<18} {row['best']:>9.1f} {row['median']:>10.1f} {row['spread']:>6.0%} "
                  f"{row['cpu_median']:>16.1f} {row['max_abs_err_vs_f64']:>17.2e}")
    pr = res["plan_row"]
    print(f"making one plan (geometry graph on ONNX Runtime + planning): best {pr['best']:.1f} ms, median "
          f"{pr['median']:.1f} ms; plan {res['plan_shapes']}, identical to the eager geometry's: "
          f"{res['plan_identical_to_eager_geometry']}")
    for k, v in res.items():
        if k.startswith("ratio_"):
            print(f"{k[6:].split('_')[0] if k.startswith('ratio_planned') else 'new'} / old, {k[6:]}: "
                  + ", ".join(f"{a} {b:.3f}" for a, b in v.items()))
    print(f"(reference max |value| {res['reference_max_abs']:.2f})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0
