"""Lidar branch benchmark: voxelization and sparse encoder, PyTorch vs ONNX Runtime vs spconv
(the library behind ``benchmarks/lidar.py``).

Two nuScenes-like 10-sweep clouds (columns x, y, z, intensity, time lag): ``street``, the lidar
sweep stack of the synthetic frame of the run's seed (:mod:`admap.data.synthetic.lidar`, the
one lidar simulator: a 32-beam spinning lidar over a road with walls and poles, ego moving),
and ``cluttered``, the same plus vegetation clumps (:func:`add_clutter`), which give each voxel
more active neighbours, as real clouds have. Each cloud is voxelized and encoded with the lidar
branch of the ``nuscenes_fusion`` preset (one set of weights, BN calibrated on the street
cloud) by

* ours, eager PyTorch (the eager formulation: ``LidarBranch.voxel_features``, i.e. voxel
  means, and the plane-span grouped encoder of ``admap.modeling.kernels.planned_matmul``);
* ours, exported to ONNX (a copy of the same branch switched to the export formulation,
  dynamo exporter, one graph per stage; the encoder graph groups output sites by plane span
  as eager does, without merging small groups) on onnxruntime CPU;
* spconv 2.3.8 CPU (``PointToVoxel``, which returns the padded voxels without a mean, and
  ``SubMConv3d``/``SparseConv3d`` with the same weights, on our voxels), when importable.

Each stage's backends run interleaved: every round calls each of them once, in a rotated
order, so that a noisy machine's slow spells fall on all of them; ratios are given best over
best and as the median of the per-round ratios. A large fp32 matmul runs among the encoder
rounds as a yardstick for the encoder's GFLOP/s (counted over the valid rule pairs, i.e. the
useful work, over the plane-span taps that eager inference gathers, and over the unmerged
plane spans of the exported graph). The useful work at that matmul rate is a floor for any
exact fp32 gather -> GEMM encoder (it leaves out the gathers and the rule tables); the run
prints it, the share of the matmul rate that 0.5x spconv's time would need, and the time of
the eager encoder's GEMMs alone (its block shapes on cached operands, timed among the
encoder rounds too).

    python benchmarks/lidar.py [--threads 2] [--repeat 7] [--clouds street,cluttered] [--json OUT] [--no-onnx]
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from admap.benchmarks.common import machine
from admap.config.presets import PRESETS
from admap.data.synthetic import generate_frame
from admap.data.synthetic.cameras import LIDAR_TRANSLATION
from admap.deploy.memory import PeakRSS
from admap.deploy.onnx_export import export_onnx_graph
from admap.deploy.strip import set_exportable
from admap.modeling import kernels
from admap.modeling.lidar.branch import LidarBranch
from admap.modeling.lidar.sparse_conv import (
    SparseConv3d,
    SubMConv3d,
    TapPlan,
    plane_span_group,
    strided_output_coords,
    tap_rules,
)
from admap.modeling.lidar.sparse_encoder import SparseBasicBlock, SparseSequential

CONFIG = PRESETS["nuscenes_fusion"]


def street_cloud(seed: int) -> np.ndarray:
    """The lidar sweep stack of the synthetic frame ``seed`` (the frame the FPS harness times)."""
    return generate_frame(seed).points


def add_clutter(cloud: np.ndarray, n: int, seed: int = 1) -> np.ndarray:
    """``cloud`` plus ``n`` returns from vegetation and small clutter: Gaussian clumps
    (sigma 0.2 m) around 1000 centres spread over the range, time lags over the sweeps. Real
    10-sweep clouds spread over more voxels than the street alone, with more active neighbours
    per voxel; the run prints the point and voxel counts of both clouds."""
    rng = np.random.default_rng(seed)
    r = CONFIG.lidar_range  # clumps from the ground (the lidar's mounting height below it) to 1.2 m above the sensor
    lo, hi = np.array([r[0], r[1], -LIDAR_TRANSLATION[2]]), np.array([r[3], r[4], 1.2])
    centres = rng.uniform(lo, hi, (1000, 3))
    xyz = centres[rng.integers(0, len(centres), n)] + rng.normal(0, 0.2, (n, 3))
    extra = np.column_stack([xyz, rng.uniform(0, 255, n), 0.05 * rng.integers(0, 10, n)])
    return np.concatenate([cloud, extra[rng.permutation(n)]]).astype(np.float32)


CLOUDS = {"street": 0, "cluttered": 90000}


def init_weights(branch: LidarBranch, points: torch.Tensor, seed: int = 0) -> None:
    """Random conv weights; BN statistics calibrated on ``points`` so that activations
    have the unit scale of a trained network (errors below are then meaningful)."""
    g = torch.Generator().manual_seed(seed)
    bns = []
    for m in branch.modules():
        if isinstance(m, (SubMConv3d, SparseConv3d)):
            fan_in = m.weight[..., 0].numel()
            m.weight.data = torch.randn(m.weight.shape, generator=g) * math.sqrt(2.0 / fan_in)
        elif isinstance(m, torch.nn.BatchNorm1d):
            m.weight.data = 0.5 + torch.rand(m.num_features, generator=g)
            m.bias.data = 0.1 * torch.randn(m.num_features, generator=g)
            m.momentum = None
            m.reset_running_stats()
            bns.append(m)
    branch.train()
    with torch.no_grad():
        branch(points)
    branch.eval()
    for m in bns:
        m.momentum = 0.01


def measure(fns: dict, repeat: int) -> dict[str, dict]:
    """Time the callables of one stage side by side: after a warm-up and one call measured
    for peak memory growth (MiB) each, ``repeat`` rounds call every backend once, in an
    order rotated from round to round, so that the machine's slow and fast spells fall on
    all of them alike. Per backend: ``best`` and ``median`` latency (ms), ``mib``, the
    per-round ``times`` and the result of the memory call (``out``).

    The memory call runs after the free heap is trimmed and with every allocation above
    64 KiB served by mmap (glibc), so the peak is not hidden by memory kept from earlier
    calls; the timed calls run with a 32 MiB threshold (heap reuse, what glibc converges to).
    """
    res = {}
    for name, fn in fns.items():
        del_me = fn()
        del del_me
        _mallopt(64 * 1024, trim=True)
        with PeakRSS() as mem:
            out = fn()
        res[name] = {"mib": mem.mib, "out": out, "times": []}
    _mallopt(32 * 1024 * 1024)
    names = list(fns)
    for r in range(repeat):
        shift = r % len(names)
        for name in names[shift:] + names[:shift]:
            t = time.perf_counter()
            fns[name]()
            res[name]["times"].append((time.perf_counter() - t) * 1e3)
    for r in res.values():
        r["best"], r["median"] = min(r["times"]), statistics.median(r["times"])
    return res


def ratio(res: dict, a: str, b: str) -> dict:
    """``a``'s time over ``b``'s: best over best, and the median of the per-round ratios
    (each round ran both back to back)."""
    per_round = [x / y for x, y in zip(res[a]["times"], res[b]["times"])]
    return {"best": res[a]["best"] / res[b]["best"], "paired_median": statistics.median(per_round)}


def _mallopt(mmap_threshold: int, trim: bool = False) -> None:
    """glibc allocator knobs; ``trim`` returns the free heap to the OS first."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, mmap_threshold)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, 2 * mmap_threshold)  # M_TRIM_THRESHOLD
        if trim:
            libc.malloc_trim(0)
    except (OSError, AttributeError):
        pass


def matmul_fn(n: int = 2048):
    """A large fp32 matmul and its FLOP count: the GEMM-rate yardstick, timed among the
    encoder backends."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return (lambda: a @ b), 2.0 * n**3


def encoder_flops(backbone, feats, coords) -> tuple[float, float, float, list]:
    """(useful, planned, exported) FLOPs of the encoder's convolutions on these voxels:
    useful counts the taps that hit an active site, planned the taps that eager inference
    gathers (``TapPlan`` plane spans, small groups merged into the full span), exported the
    taps of the exported graph's unmerged plane spans (``span_groups``); and the (rows, K,
    N) shapes of the GEMM blocks that eager inference multiplies."""
    useful, planned, exported = 0.0, 0.0, 0.0
    blocks = []

    def hook(mod, inp):
        nonlocal useful, planned, exported
        x, geom = inp[0], mod.geometry()
        out = x.coords if mod.subm else strided_output_coords(x, *geom)[0]
        rules = tap_rules(out, x, *geom)
        n, planes = x.features.shape[0], mod.kernel_size[2]
        per_tap = 2 * mod.in_channels * mod.out_channels
        useful += per_tap * float((rules < n).sum())
        plan = TapPlan(rules, n, planes)
        planned += per_tap * sum((b - a) * (hi - lo) for a, b, lo, hi, _ in plan.groups)
        for a, b, lo, hi, _ in plan.groups:
            kc = (hi - lo) * mod.in_channels
            step = kernels.block_rows(kc)
            blocks.extend((min(step, b - i), kc, mod.out_channels) for i in range(a, b, step))
        group = plane_span_group(rules, n, planes)
        span = group % planes - torch.div(group, planes, rounding_mode="floor") + 1
        exported += per_tap * (rules.shape[1] // planes) * float(span.sum())

    hooks = [m.register_forward_pre_hook(hook) for m in backbone.modules()
             if isinstance(m, (SubMConv3d, SparseConv3d))]
    with torch.no_grad():
        backbone(feats, coords, 1)
    for h in hooks:
        h.remove()
    return useful, planned, exported, blocks


def gemm_fn(blocks: list):
    """The eager encoder's GEMMs alone: every block shape of ``encoder_flops`` multiplied
    once, on operands that stay in cache, without the gathers, rule tables and epilogues."""
    a = torch.randn(max(r * k for r, k, _ in blocks))
    w = torch.randn(max(k * n for _, k, n in blocks))
    out = torch.empty(max(r * n for r, _, n in blocks))
    bias = torch.zeros(max(n for *_, n in blocks))

    def run():
        for r, k, n in blocks:
            torch.addmm(bias[:n], a[:r * k].view(r, k), w[:k * n].view(k, n), out=out[:r * n].view(r, n))

    return run


def spconv_encoder(backbone):
    """spconv 2.x network with the weights of our SparseEncoder (weights (Cout, k0, k1, k2, Cin));
    returns a function (feats, coords) -> dense BEV in our layout."""
    import spconv.pytorch as sp

    def conv(m: torch.nn.Module, key: str | None):
        cls = sp.SubMConv3d if isinstance(m, SubMConv3d) else sp.SparseConv3d
        out = cls(m.in_channels, m.out_channels, m.kernel_size, stride=m.stride,
                  padding=m.padding, bias=False, indice_key=key)
        out.weight.data = m.weight.detach().permute(4, 0, 1, 2, 3).contiguous()
        return out

    def convert(seq, level):
        layers = []
        for m in seq:
            if isinstance(m, SparseSequential):
                layers.append(convert(m, level))
            elif isinstance(m, SparseBasicBlock):
                layers.append(_SpBlock(conv(m.conv1, f"subm{level}"), m.bn1,
                                       conv(m.conv2, f"subm{level}"), m.bn2))
            elif isinstance(m, (SubMConv3d, SparseConv3d)):
                layers.append(conv(m, f"subm{level}" if isinstance(m, SubMConv3d) else None))
                if isinstance(m, SparseConv3d):
                    level += 1
            else:
                layers.append(m)
        return sp.SparseSequential(*layers)

    class _SpBlock(sp.SparseModule):
        def __init__(self, c1, b1, c2, b2):
            super().__init__()
            self.c1, self.b1, self.c2, self.b2 = c1, b1, c2, b2

        def forward(self, x):
            out = self.c1(x)
            out = out.replace_feature(torch.relu(self.b1(out.features)))
            out = self.c2(out)
            return out.replace_feature(torch.relu(self.b2(out.features) + x.features))

    stages = [convert(backbone.conv_input, 1)]
    level = 1
    for stage in backbone.encoder_layers:
        stages.append(convert(stage, level))
        level += 1
    stages.append(convert(backbone.conv_out, 99))
    net = sp.SparseSequential(*stages).eval()

    def run(feats, coords):
        x = sp.SparseConvTensor(feats, coords.int(), backbone.sparse_shape, 1)
        dense = net(x).dense()
        b, c, d0, d1, d2 = dense.shape
        return dense.permute(0, 1, 4, 2, 3).reshape(b, c * d2, d0, d1)

    return run


class _VoxelStage(torch.nn.Module):
    def __init__(self, branch):
        super().__init__()
        self.branch = branch

    def forward(self, points):
        return self.branch.voxel_features(points)[:2]


class _EncoderStage(torch.nn.Module):
    def __init__(self, backbone):
        super().__init__()
        self.backbone = backbone

    def forward(self, feats, coords):
        return self.backbone(feats, coords, 1)


def onnx_sessions(branch, points, feats, coords, threads, res) -> tuple:
    """Export voxelization and encoder (one graph each, dynamic point / voxel counts) of a
    copy of ``branch`` in the export formulation and open them on onnxruntime CPU."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.enable_cpu_mem_arena = False
    # no busy-waiting between runs: the backends are timed interleaved, and spinning ORT
    # threads would take the cores from the torch and spconv calls that follow
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    exportable = set_exportable(copy.deepcopy(branch), True)
    with tempfile.TemporaryDirectory() as tmp:
        te = time.perf_counter()
        export_onnx_graph(_VoxelStage(exportable), (points,), f"{tmp}/vox.onnx",
                          dynamic_shapes={"points": {0: torch.export.Dim("n", min=0)}})
        m = torch.export.Dim("m", min=0)
        export_onnx_graph(_EncoderStage(exportable.backbone), (feats, coords), f"{tmp}/enc.onnx",
                          dynamic_shapes={"feats": {0: m}, "coords": {0: m}})
        res["onnx_export_s"] = time.perf_counter() - te
        vox = ort.InferenceSession(f"{tmp}/vox.onnx", opts, providers=["CPUExecutionProvider"])
        enc = ort.InferenceSession(f"{tmp}/enc.onnx", opts, providers=["CPUExecutionProvider"])
    return vox, enc


def onnx_fns(sessions, points, feats, coords) -> tuple:
    """(voxelize, encoder) callables on the onnxruntime sessions."""
    vox, enc = sessions
    vfeed = {vox.get_inputs()[0].name: points.numpy()}
    efeed = dict(zip((i.name for i in enc.get_inputs()), (feats.numpy(), coords.numpy())))
    return (lambda: vox.run(None, vfeed)), (lambda: enc.run(None, efeed))


def spconv_fns(branch, points, feats, coords) -> tuple | str:
    """(voxelize, encoder, version) callables of spconv on the same points and voxels, or
    why spconv is not available."""
    try:
        import spconv
        from spconv.pytorch.utils import PointToVoxel
    except Exception as exc:  # any import failure skips the column
        return f"not importable ({type(exc).__name__}: {exc})"
    p2v = PointToVoxel(vsize_xyz=list(CONFIG.lidar_voxel_size), coors_range_xyz=list(CONFIG.lidar_range),
                       num_point_features=points.shape[1], max_num_voxels=CONFIG.max_voxels[1],
                       max_num_points_per_voxel=CONFIG.max_points_per_voxel)
    run = spconv_encoder(branch.backbone)

    def encode():
        with torch.no_grad():
            return run(feats, coords)

    return (lambda: p2v(points)), encode, spconv.__version__


def bench_cloud(branch: LidarBranch, cloud: np.ndarray, args, sessions=None) -> tuple[dict, tuple]:
    """All columns for one cloud; returns its result dict and the ONNX sessions (opened on
    the first cloud and reused: the graphs are dynamic in points and voxels)."""
    points = torch.from_numpy(cloud)
    lo, hi = np.array(CONFIG.lidar_range[:3]), np.array(CONFIG.lidar_range[3:])
    res: dict = {"points": len(cloud),
                 "points_in_range": int(((cloud[:, :3] >= lo) & (cloud[:, :3] < hi)).all(1).sum())}
    with torch.no_grad():
        feats, coords = branch.voxel_features(points)[:2]

    def encode():
        with torch.no_grad():
            return branch.backbone(feats, coords, 1)

    vox_fns = {"ours_torch": lambda: branch.voxel_features(points)[:2]}
    enc_fns = {"ours_torch": encode}
    if not args.no_onnx:
        if sessions is None:
            sessions = onnx_sessions(branch, points, feats, coords, args.threads, res)
        vox_fns["ours_ort"], enc_fns["ours_ort"] = onnx_fns(sessions, points, feats, coords)
    sp = spconv_fns(branch, points, feats, coords)
    if isinstance(sp, str):
        print(f"spconv column skipped: {sp}")
        res["spconv"] = sp
    else:
        vox_fns["spconv"], enc_fns["spconv"], res["spconv"] = sp
    useful, planned, exported, blocks = encoder_flops(branch.backbone, feats, coords)
    matmul, matmul_flop = matmul_fn()
    enc_fns["matmul"] = matmul
    enc_fns["gemms"] = gemm_fn(blocks)
    rows = {"voxelize": measure(vox_fns, args.repeat), "encoder": measure(enc_fns, args.repeat)}
    matmul_row = rows["encoder"].pop("matmul")
    res["matmul_gflops"] = matmul_flop / (matmul_row["best"] * 1e6)
    res["encoder_gemms_only_ms"] = rows["encoder"].pop("gemms")["best"]
    bev = rows["encoder"]["ours_torch"]["out"]
    res["voxels"] = int(feats.shape[0])
    res["points_per_voxel_at_cap"] = int((branch.voxelize(points)[2] == CONFIG.max_points_per_voxel).sum())
    if "ours_ort" in rows["voxelize"]:
        of, oc = rows["voxelize"]["ours_ort"]["out"]
        res["ort_voxel_coords_equal"] = bool(np.array_equal(oc, coords.numpy()))
        res["ort_voxel_feats_max_err"] = float(np.abs(of - feats.numpy()).max()) if len(of) else 0.0
        res["ort_bev_max_err"] = float(np.abs(rows["encoder"]["ours_ort"]["out"][0] - bev.numpy()).max())
    if "spconv" in rows["voxelize"]:
        sp_coords = rows["voxelize"]["spconv"]["out"][1]
        ours = {tuple(r) for r in coords[:, 1:].tolist()}
        res["spconv_same_voxel_set"] = ours == {tuple(r) for r in sp_coords.flip(1).tolist()}
        res["spconv_bev_max_err"] = float((rows["encoder"]["spconv"]["out"] - bev).abs().max())
        for stage in rows.values():
            stage["ratio_torch_vs_spconv"] = ratio(stage, "ours_torch", "spconv")
            if "ours_ort" in stage:
                stage["ratio_ort_vs_spconv"] = ratio(stage, "ours_ort", "spconv")
    for stage in rows.values():
        for r in stage.values():
            if isinstance(r, dict):
                r.pop("out", None)
    res["encoder_gflop_useful"] = useful / 1e9
    res["encoder_gflop_planned"], res["encoder_gflop_exported"] = planned / 1e9, exported / 1e9
    enc = rows["encoder"]
    for key in ("ours_torch", "ours_ort", "spconv"):
        if key in enc:
            res[f"encoder_gflops_useful_{key}"] = useful / (enc[key]["best"] * 1e6)
    res["encoder_gflops_planned_ours_torch"] = planned / (enc["ours_torch"]["best"] * 1e6)
    res["encoder_floor_ms"] = useful / (res["matmul_gflops"] * 1e6)
    if "spconv" in enc:
        target = 0.5 * enc["spconv"]["best"]
        res["encoder_target_ms"] = target
        res["encoder_target_matmul_fraction"] = useful / (target * 1e6) / res["matmul_gflops"]
    res["rows"] = rows
    res["bev_abs_max"] = float(bev.abs().max())
    return res, sessions


def main(argv=None, prog: str = "benchmarks/lidar.py") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2, help="intra-op threads for all three")
    ap.add_argument("--repeat", type=int, default=7,
                    help="timed rounds after a warm-up, every backend once per round (best and median kept)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--clouds", default=",".join(CLOUDS),
                    help=f"comma-separated clouds out of {', '.join(CLOUDS)} (default: all)")
    ap.add_argument("--no-onnx", action="store_true", help="skip the ONNX Runtime column")
    ap.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    names = [c for c in args.clouds.split(",") if c]
    unknown = sorted(set(names) - set(CLOUDS))
    if unknown:
        ap.error(f"unknown cloud(s) {unknown}; choose from {sorted(CLOUDS)}")

    t0 = time.perf_counter()
    street = street_cloud(args.seed)
    out: dict = {"threads": args.threads, "repeat": args.repeat, "torch": torch.__version__,
                 "machine": machine(), "clouds": {}}
    branch = LidarBranch.from_config(CONFIG)
    init_weights(branch, torch.from_numpy(street))
    sessions = None
    for name in names:
        cloud = add_clutter(street, CLOUDS[name], args.seed + 1) if CLOUDS[name] else street
        res, sessions = bench_cloud(branch, cloud, args, sessions)
        out["clouds"][name] = res
        _print(name, res, out)
    out["wall_s"] = time.perf_counter() - t0
    print(f"wall {out['wall_s']:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


def _print(name: str, res: dict, run: dict) -> None:
    print(f"\ncloud {name!r}: {res['points']} points, {res['points_in_range']} in range, {res['voxels']} voxels "
          f"(cap {CONFIG.max_voxels[1]}, {res['points_per_voxel_at_cap']} at the point cap); "
          f"threads={run['threads']}; torch {run['torch']}; spconv {res['spconv']}")
    cols = [("ours torch", "ours_torch"), ("ours ORT", "ours_ort"), ("spconv", "spconv")]
    head = (f"{'stage':<10}" + "".join(f"{c:>14}{'MiB':>7}" for c, _ in cols)
            + f"{'torch/sp':>16}{'ORT/sp':>16}")
    print(head)
    print("-" * len(head))
    for stage, r in res["rows"].items():
        line = f"{stage:<10}"
        for _, key in cols:
            if key not in r:
                line += f"{'-':>14}{'-':>7}"
            else:
                mib = r[key]["mib"]
                line += f"{r[key]['best']:>11.1f} ms" + (f"{mib:>7.0f}" if mib is not None else f"{'?':>7}")
        for key in ("ratio_torch_vs_spconv", "ratio_ort_vs_spconv"):
            line += (f"{r[key]['best']:>8.2f}x ({r[key]['paired_median']:.2f})" if key in r
                     else f"{'-':>16}")
        print(line)
    print(f"ms = best of {run['repeat']} rounds, backends interleaved (medians in --json); MiB = peak "
          f"resident-memory growth during one call; ratios = best / best (median of the per-round "
          f"ratios). fp32 matmul 2048^3, timed among the encoder rounds: {res['matmul_gflops']:.1f} GFLOP/s")
    print(f"encoder work: {res['encoder_gflop_useful']:.2f} GFLOP useful (active taps), "
          f"{res['encoder_gflop_planned']:.2f} GFLOP gathered by eager torch (plane spans), "
          f"{res['encoder_gflop_exported']:.2f} GFLOP in the exported graph (unmerged plane spans)")
    print(f"useful GFLOP/s: torch {res['encoder_gflops_useful_ours_torch']:.1f} "
          f"({res['encoder_gflops_planned_ours_torch']:.1f} on the gathered work)"
          + (f", ORT {res['encoder_gflops_useful_ours_ort']:.1f}" if "encoder_gflops_useful_ours_ort" in res else "")
          + (f", spconv {res['encoder_gflops_useful_spconv']:.1f}" if "encoder_gflops_useful_spconv" in res else "")
          + f"; fp32 matmul {res['matmul_gflops']:.1f}")
    line = (f"floor: the useful work alone at the matmul rate takes {res['encoder_floor_ms']:.0f} ms, "
            f"our GEMMs alone {res['encoder_gemms_only_ms']:.0f} ms (same blocks in cache; no gather, no rules)")
    if "encoder_target_ms" in res:
        line += (f"; 0.5x spconv = {res['encoder_target_ms']:.0f} ms needs "
                 f"{100 * res['encoder_target_matmul_fraction']:.0f} % of the matmul rate on the useful work")
    print(line)
    for k in ("ort_voxel_coords_equal", "ort_voxel_feats_max_err", "ort_bev_max_err",
              "spconv_same_voxel_set", "spconv_bev_max_err", "bev_abs_max", "onnx_export_s"):
        if k in res:
            v = res[k]
            print(f"  {k}: {v:.3g}" if isinstance(v, float) else f"  {k}: {v}")


if __name__ == "__main__":
    raise SystemExit(main())
