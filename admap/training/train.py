"""Train ADMap on synthetic frames: full training structure, official losses and optimiser.

    python -m admap.training --config demo_fusion --data synthetic --steps 4000 --lr 1e-3 --augment \
        --out demo.pth [--seed 0] [--vddl-mode paper|official|off] [--eval-every 1000] [--init CKPT]
    python -m admap.training --eval CKPT [--eval-frames 40]

Every MPN branch and decoder layer is supervised (:class:`admap.training.losses.MapCriterion`);
AdamW (lr 6e-4 by default, weight decay 0.01, image backbone lr x0.1), linear warm-up from lr/3 then
cosine decay to lr * 1e-3 (the official mmcv schedule, per iteration), gradient-norm
clipping at 35, batch size 1 (the lidar branch takes one sample).

Data: a fixed pool of synthetic training frames (``--train-frames``, seed ``--data-seed``)
and held-out frames from another seed (``--eval-seed``) for the periodic chamfer-AP
evaluation. Rendering a frame is slow next to a training step, so each frame is prepared
once: deploy inputs (:func:`admap.deploy.frame_inputs`) with the lidar points reduced to
those the hard voxelizer
keeps (exactly the same voxels, so the same model outputs) plus its targets, cached on disk
(``--cache-dir``) and in memory. ``--augment`` adds photometric jitter per camera and random
lidar point dropout / intensity jitter. ``--init CKPT`` continues from a checkpoint (a new
schedule); the new checkpoint keeps the parent's training record under ``train.init``.

Configs with MapTRv2's auxiliary parts (``aux_bev_seg``, ``aux_pv_seg``, ``use_depth_loss``)
also get their GT per frame (:func:`aux_gt`: BEV / PV masks from the map GT and calibration,
depth bins from the full lidar cloud), cached with the frame under a key that includes those
settings; the criterion then adds those losses and the one-to-many set loss.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from admap.config.presets import ADMapConfig
from admap.config.resolve import resolve_config
from admap.data.frame import MapElement
from admap.deploy.elements import elements_for
from admap.training.losses import VDDL_MODES, MapCriterion
from admap.training.targets import MapTargets, build_targets

CACHE_VERSION = 1
AUX_VERSION = 1   # of the auxiliary GT arrays (part of the cache key of configs that use them)
DEFAULT_CACHE = Path.home() / ".cache" / "admap" / "synthetic"


# ----------------------------------------------------------------------------- data

@dataclass
class Sample:
    """One prepared frame: model inputs (torch, batch 1), training targets, GT for evaluation,
    and the auxiliary GT the config's losses need (batch 1; :func:`aux_gt`): ``bev_seg``
    (1, S, bev_h, bev_w), ``pv_seg`` (1, N, S, fh, fw), ``depth`` (1, N, fh, fw) bins."""

    frame_id: str
    inputs: dict[str, Tensor]
    targets: MapTargets
    gt: list[MapElement]
    aux: dict[str, Tensor] = field(default_factory=dict)


# npz array name of each auxiliary GT
AUX_ARRAYS = {"bev_seg": "aux_bev_seg", "pv_seg": "aux_pv_seg", "depth": "aux_depth"}


def aux_keys(cfg: ADMapConfig) -> tuple[str, ...]:
    """The auxiliary GT the config's losses need (``bev_seg``, ``pv_seg``, ``depth``)."""
    return tuple(k for k, on in (("bev_seg", cfg.aux_bev_seg), ("pv_seg", cfg.aux_pv_seg),
                                 ("depth", cfg.use_depth_loss)) if on)


def aux_gt(cfg: ADMapConfig, arrays: dict, gt: Sequence[MapElement], points: np.ndarray) -> dict[str, np.ndarray]:
    """Auxiliary GT of one frame (no batch axis), for the parts ``cfg`` turns on.

    ``arrays``: the deploy inputs (calibration, batch 1); ``gt``: the map elements (lidar
    frame); ``points``: the FULL lidar cloud (M, >=3), lidar frame, not the voxel-reduced one.
    BEV mask on the (bev_h, bev_w) grid over ``pc_range``; PV mask at the stride
    ``feat_down_sample`` with the lines at ground height (z = -lidar height above ground, the
    lidar2ego z translation; nuScenes' official value is -1.6); depth bins from all points,
    accepted on the resized image (not the padding).
    """
    from admap.data.preprocess import lidar2img
    from admap.training import aux_targets as at

    keys = aux_keys(cfg)
    out: dict[str, np.ndarray] = {}
    if not keys:
        return out
    l2i = lidar2img(arrays)[0]
    if "bev_seg" in keys:
        out["bev_seg"] = at.bev_seg_mask(gt, cfg.pc_range, (cfg.bev_h, cfg.bev_w), cfg.seg_classes,
                                         class_names=cfg.class_names).numpy()
    if "pv_seg" in keys:
        z = -float(np.asarray(arrays["lidar2ego"])[0][2, 3])
        out["pv_seg"] = at.pv_seg_mask(gt, l2i, cfg.image_size, cfg.feat_down_sample, z=z,
                                       num_seg_classes=cfg.seg_classes, class_names=cfg.class_names).numpy()
    if "depth" in keys:
        resized = tuple(int(s * cfg.image_scale) for s in cfg.source_image_size)
        out["depth"] = at.depth_targets(np.asarray(points)[:, :3], l2i, cfg.image_size, cfg.dbound,
                                        cfg.feat_down_sample, valid_hw=resized).numpy()
    return out


def voxel_kept_points(points: np.ndarray, cfg: ADMapConfig) -> np.ndarray:
    """The points hard voxelization keeps (at the larger of the train/test voxel caps), in an
    order that voxelizes to the same voxels, so the lidar branch sees identical input."""
    from admap.modeling.lidar.voxelize import hard_voxelize

    voxels, _, num = hard_voxelize(torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
                                   cfg.lidar_voxel_size, cfg.lidar_range, cfg.max_points_per_voxel,
                                   max(cfg.max_voxels))
    used = torch.arange(voxels.shape[1])[None] < num[:, None]
    return voxels[used].numpy()


def _cache_key(cfg: ADMapConfig) -> str:
    spec = dict(v=CACHE_VERSION, cams=cfg.camera_names, size=cfg.image_size, scale=cfg.image_scale,
                mean=cfg.img_mean, std=cfg.img_std, fusion=cfg.fusion, lr=cfg.lidar_range,
                lv=cfg.lidar_voxel_size, mp=cfg.max_points_per_voxel, mv=max(cfg.max_voxels))
    keys = aux_keys(cfg)
    if keys:   # frames with auxiliary GT get their own folder (configs without keep theirs)
        spec["aux"] = dict(keys=keys, classes=cfg.class_names, pc=cfg.pc_range, bev=(cfg.bev_h, cfg.bev_w),
                           seg=cfg.seg_classes, stride=cfg.feat_down_sample, db=cfg.dbound,
                           src=cfg.source_image_size, v=AUX_VERSION)
    return hashlib.sha1(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]


def _prepare_arrays(cfg: ADMapConfig, seed: int, index: int, layout: str | None) -> dict[str, np.ndarray]:
    from admap.data.synthetic import generate_frame
    from admap.deploy.frame_inputs import frame_inputs

    frame = generate_frame(seed, index, layout)
    arrays = frame_inputs(frame, cfg, validate=False).arrays
    classes = {c: i for i, c in enumerate(cfg.class_names)}
    gt = [e for e in frame.gt or [] if e.cls in classes]
    # auxiliary GT from the full cloud, before the voxel reduction
    for k, v in aux_gt(cfg, arrays, gt, frame.points).items():
        arrays[AUX_ARRAYS[k]] = v
    arrays["points"] = voxel_kept_points(arrays["points"], cfg) if cfg.fusion else \
        np.zeros((0, frame.points.shape[1]), np.float32)
    arrays["gt_cls"] = np.array([classes[e.cls] for e in gt], dtype=np.int64)
    arrays["gt_offsets"] = np.cumsum([0] + [len(e.points) for e in gt]).astype(np.int64)
    arrays["gt_points"] = (np.concatenate([e.points for e in gt]) if gt else np.zeros((0, 2))).astype(np.float64)
    arrays["frame_id"] = np.array(frame.frame_id)
    return arrays


def _sample_from_arrays(arrays: dict, cfg: ADMapConfig) -> Sample:
    off = arrays["gt_offsets"]
    gt = [MapElement(cfg.class_names[int(c)], arrays["gt_points"][off[i]:off[i + 1]])
          for i, c in enumerate(arrays["gt_cls"])]
    inputs = {k: torch.from_numpy(np.ascontiguousarray(arrays[k]))
              for k in ("img", "camera2ego", "camera_intrinsics", "img_aug_matrix", "lidar2ego", "points")}
    aux = {k: torch.from_numpy(np.ascontiguousarray(arrays[AUX_ARRAYS[k]]))[None] for k in aux_keys(cfg)}
    return Sample(str(arrays["frame_id"]), inputs, build_targets(gt, cfg.class_names, cfg.pc_range, cfg.num_pts), gt,
                  aux)


def load_samples(cfg: ADMapConfig, seed: int, indices: Sequence[int], cache_dir: Path | None = DEFAULT_CACHE,
                 layout: str | None = None, progress: bool = True, desc: str = "frames") -> list[Sample]:
    """Prepared synthetic frames ``(seed, index)``, read from / written to ``cache_dir``."""
    from tqdm import tqdm

    folder = None
    if cache_dir is not None:
        folder = Path(cache_dir) / _cache_key(cfg)
        folder.mkdir(parents=True, exist_ok=True)
    out = []
    for index in tqdm(list(indices), desc=desc, disable=not progress, leave=False):
        path = folder / f"{seed}_{index}_{layout or 'any'}.npz" if folder else None
        arrays = None
        if path is not None and path.exists():
            try:
                with np.load(path, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
            except (OSError, ValueError):
                arrays = None
            if arrays is not None and any(AUX_ARRAYS[k] not in arrays for k in aux_keys(cfg)):
                arrays = None   # prepared without the auxiliary GT this config needs
        if arrays is None:
            arrays = _prepare_arrays(cfg, seed, index, layout)
            if path is not None:
                tmp = path.with_name(path.stem + ".tmp.npz")
                np.savez(tmp, **arrays)
                tmp.replace(path)
        out.append(_sample_from_arrays(arrays, cfg))
    return out


def augment_inputs(inputs: dict[str, Tensor], gen: torch.Generator) -> dict[str, Tensor]:
    """Photometric jitter per camera (contrast, brightness on normalised images) and lidar
    point dropout (10 %) with intensity jitter; geometry is untouched, so targets stay valid."""
    out = dict(inputs)
    img = inputs["img"]
    n = img.shape[1]
    contrast = 0.8 + 0.4 * torch.rand((1, n, 1, 1, 1), generator=gen)
    bright = 0.3 * (torch.rand((1, n, 1, 1, 1), generator=gen) - 0.5)
    out["img"] = img * contrast + bright
    pts = inputs["points"]
    if len(pts):
        keep = torch.rand(len(pts), generator=gen) > 0.1
        pts = pts[keep].clone()
        pts[:, 3] *= 0.9 + 0.2 * torch.rand(len(pts), generator=gen)
        out["points"] = pts
    return out


# ----------------------------------------------------------------------------- evaluation

@torch.no_grad()
def predict_elements(model, inputs: dict[str, Tensor], score_threshold: float = 0.0) -> list[MapElement]:
    """Deploy-path predictions of one frame as scored :class:`MapElement` s (metres)."""
    was_training = model.training
    model.eval()
    try:
        dec = model.forward_deploy(**inputs)
    finally:
        model.train(was_training)
    return elements_for(model.cfg, dec, score_threshold)


def evaluate_model(model, samples: Sequence[Sample]) -> dict:
    """Chamfer AP / ACD / jitter report (:func:`admap.eval.evaluate`) on prepared frames."""
    from admap.eval import evaluate

    preds = {s.frame_id: predict_elements(model, s.inputs) for s in samples}
    return evaluate(preds, {s.frame_id: s.gt for s in samples}, classes=model.cfg.class_names)


def summary(report: dict) -> dict:
    """The headline numbers of an evaluation report."""
    jit = [j for j in report["jitter"].values() if j["pairs"]]
    pairs = sum(j["pairs"] for j in jit)
    turn = sum(j["turning_deg"] * j["pairs"] for j in jit) / pairs if pairs else None
    energy = sum(j["energy"] * j["pairs"] for j in jit) / pairs if pairs else None
    return {"mAP": report["mAP"], "mAP_classes_with_gt": report["mAP_classes_with_gt"],
            "AP_class": report["AP_class"],
            "AP_thr": {t: float(np.mean([report["AP"][c][t] for c in report["AP"]])) for t in
                       next(iter(report["AP"].values()))},
            "ACD": report["ACD"], "jitter_turning_deg": turn, "jitter_energy": energy, "jitter_pairs": pairs}


# ----------------------------------------------------------------------------- optimisation

def param_groups(model, lr: float, backbone_lr_mult: float = 0.1) -> list[dict]:
    """Two AdamW groups: ``img_backbone.*`` at lr x ``backbone_lr_mult``, the rest at lr."""
    backbone, rest = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (backbone if name.startswith("img_backbone.") else rest).append(p)
    return [g for g in ({"params": rest, "lr": lr, "lr_mult": 1.0},
                        {"params": backbone, "lr": lr * backbone_lr_mult, "lr_mult": backbone_lr_mult})
            if g["params"]]


def lr_factor(step: int, total: int, warmup: int, warmup_ratio: float = 1 / 3, min_ratio: float = 1e-3) -> float:
    """mmcv CosineAnnealing (per iteration) with linear warm-up: factor on the base lr at ``step``."""
    progress = min(step, total) / max(total, 1)
    cos = min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
    if step < warmup:
        return cos * (1 - (1 - step / warmup) * (1 - warmup_ratio))
    return cos


@torch.no_grad()
def recalibrate_batchnorm(model, samples: Sequence[Sample], count: int = 16) -> None:
    """Replace BN running statistics by their plain average over ``count`` training frames
    (train-mode forwards, no gradient); short runs otherwise evaluate with lagging stats."""
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    saved = [(m.momentum, m.training) for m in bns]
    was_training = model.training
    model.train()
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    for s in list(samples)[:count]:
        model.forward_full(**s.inputs)
    for m, (mom, _) in zip(bns, saved):
        m.momentum = mom
    model.train(was_training)


@dataclass
class TrainConfig:
    """Settings of one training run (plain data, stored in the checkpoint)."""

    steps: int = 2000
    lr: float = 6e-4
    weight_decay: float = 0.01
    backbone_lr_mult: float = 0.1
    warmup: int | None = None
    grad_clip: float = 35.0
    seed: int = 0
    vddl_mode: str = "paper"
    augment: bool = False
    eval_every: int = 0
    precise_bn: int = 0
    log_every: int = 50

    def warmup_steps(self) -> int:
        return self.warmup if self.warmup is not None else min(500, max(1, self.steps // 10))


def train(model, train_samples: Sequence[Sample], tc: TrainConfig, eval_samples: Sequence[Sample] = (),
          out: Path | None = None, progress: bool = True, log: Callable[[dict], None] | None = None,
          extra: dict | None = None, stop_when: Callable[[dict], bool] | None = None) -> list[dict]:
    """Run ``tc.steps`` optimisation steps on frames drawn at random from ``train_samples``.

    Evaluates every ``tc.eval_every`` steps and at the end (on ``eval_samples``; without them
    only the checkpoint is written), saving the checkpoint to ``out`` each time; stops early
    once ``stop_when(evaluation record)`` is true. Returns the evaluation history.
    """
    from tqdm import tqdm

    from admap.modeling.checkpoint import save_checkpoint

    if not train_samples:
        raise ValueError("no training frames")
    torch.manual_seed(tc.seed)
    gen = torch.Generator().manual_seed(tc.seed)
    rng = np.random.default_rng(tc.seed)
    cfg = model.cfg
    criterion = MapCriterion.from_config(cfg, vddl_mode=tc.vddl_mode)
    opt = torch.optim.AdamW(param_groups(model, tc.lr, tc.backbone_lr_mult), lr=tc.lr, weight_decay=tc.weight_decay,
                            foreach=True)
    warmup = tc.warmup_steps()
    history: list[dict] = []
    model.train()
    t_start = time.time()

    def do_eval(step: int) -> None:
        if tc.precise_bn:
            recalibrate_batchnorm(model, train_samples, tc.precise_bn)
        t0 = time.time()
        s = summary(evaluate_model(model, eval_samples)) if eval_samples else {}
        rec = {"step": step, "elapsed_s": round(time.time() - t_start, 1), "eval_s": round(time.time() - t0, 1), **s}
        history.append(rec)
        if log:
            log(rec)
        if out is not None:
            save_checkpoint(model, out, extra={"train": {**_plain(tc.__dict__), "step": step,
                                                         "history": _plain(history), **_plain(extra or {})}})

    bar = tqdm(range(1, tc.steps + 1), desc=f"train[{tc.vddl_mode}]", disable=not progress, dynamic_ncols=True)
    running = None
    for step in bar:
        f = lr_factor(step - 1, tc.steps, warmup)
        for g in opt.param_groups:
            g["lr"] = tc.lr * g["lr_mult"] * f
        sample = train_samples[int(rng.integers(len(train_samples)))]
        inputs = augment_inputs(sample.inputs, gen) if tc.augment else sample.inputs
        outputs = model.forward_full(**inputs)
        losses = criterion(outputs, [sample.targets], sample.aux or None)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()
        vals = {k: float(v.detach()) for k, v in losses.items() if k.startswith("loss")}
        running = vals if running is None else {k: 0.95 * running[k] + 0.05 * vals[k] for k in vals}
        every = max(1, tc.log_every)
        if step % 10 == 0 or step == tc.steps:
            bar.set_postfix(loss=f"{running['loss']:.2f}", pts=f"{running['loss_pts']:.2f}",
                            cls=f"{running['loss_cls']:.2f}", vddl=f"{running['loss_vddl']:.2f}",
                            gn=f"{float(gnorm):.1f}")
        if log and (step == 1 or step % every == 0 or step == tc.steps):
            # loss_*: running average (EMA 0.95); step_loss_*: this step's values
            log({"step": step, "lr": tc.lr * f, "grad_norm": float(gnorm),
                 **{k: round(v, 5) for k, v in running.items()},
                 **{f"step_{k}": round(v, 5) for k, v in vals.items()}})
        if (tc.eval_every and step % tc.eval_every == 0) or step == tc.steps:
            do_eval(step)
            if stop_when is not None and stop_when(history[-1]):
                break
    bar.close()
    return history


def _plain(obj):
    """JSON round trip: only plain data goes into a weights-only checkpoint."""
    return json.loads(json.dumps(obj, default=str))


# ----------------------------------------------------------------------------- CLI

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m admap.training", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="demo_fusion",
                    help="preset (demo_fusion: the shipped demo model), JSON config file or official config file")
    ap.add_argument("--data", default="synthetic", choices=["synthetic"])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--out", type=Path, help="checkpoint path (admap format)")
    ap.add_argument("--seed", type=int, default=0, help="model init, frame order and augmentation seed")
    ap.add_argument("--vddl-mode", default="paper", choices=VDDL_MODES)
    ap.add_argument("--eval-every", type=int, default=0, help="evaluate (and save) every K steps; 0: at the end")
    ap.add_argument("--train-frames", type=int, default=300, help="size of the training frame pool")
    ap.add_argument("--eval-frames", type=int, default=40, help="held-out frames for evaluation")
    ap.add_argument("--data-seed", type=int, default=0, help="seed of the synthetic training frames")
    ap.add_argument("--eval-seed", type=int, default=1000, help="seed of the held-out frames")
    ap.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE, help="prepared-frame cache ('' for none)")
    ap.add_argument("--lr", type=float, default=6e-4)
    ap.add_argument("--warmup", type=int, help="warm-up iterations (default min(500, steps/10))")
    ap.add_argument("--backbone-lr-mult", type=float, default=0.1)
    ap.add_argument("--augment", action="store_true")
    ap.add_argument("--precise-bn", type=int, default=0, help="recompute BN statistics on N frames before each eval")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    ap.add_argument("--log", type=Path, help="append JSON lines of losses and evaluations here")
    ap.add_argument("--log-every", type=int, default=50, help="log the losses every K steps (and at step 1)")
    ap.add_argument("--init", type=Path, help="start from this admap checkpoint")
    ap.add_argument("--eval", type=Path, metavar="CKPT", help="only evaluate this checkpoint on held-out frames")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cache = args.cache_dir if str(args.cache_dir) else None
    progress = not args.no_progress

    def log(rec: dict) -> None:
        if "mAP" in rec or "AP_class" in rec:
            print(json.dumps(rec), file=sys.stderr, flush=True)
        if args.log:
            with open(args.log, "a") as fh:
                fh.write(json.dumps(rec) + "\n")

    if args.eval:
        from admap.modeling.checkpoint import load_model

        model, _ = load_model(args.eval)
        samples = load_samples(model.cfg, args.eval_seed, range(args.eval_frames), cache, progress=progress,
                               desc="held-out frames")
        report = evaluate_model(model, samples)
        from admap.eval.chamfer_ap import iter_table

        for line in iter_table(report):
            print(line)
        print(json.dumps(summary(report)))
        return 0

    if args.out is None:
        ap.error("--out is required for training")
    if args.steps < 1:
        ap.error("--steps must be at least 1")
    parent = None
    if args.init:
        from admap.modeling.checkpoint import load_model, read_checkpoint

        model, _ = load_model(args.init)
        cfg = model.cfg
        parent = {"path": str(args.init), "train": read_checkpoint(args.init).get("train")}
    else:
        from admap.modeling.model import build_model

        cfg = resolve_config(args.config)
        model = build_model(cfg, seed=args.seed)
    train_samples = load_samples(cfg, args.data_seed, range(args.train_frames), cache, progress=progress,
                                 desc="training frames")
    eval_samples = load_samples(cfg, args.eval_seed, range(args.eval_frames), cache, progress=progress,
                                desc="held-out frames") if args.eval_frames else []
    tc = TrainConfig(steps=args.steps, lr=args.lr, backbone_lr_mult=args.backbone_lr_mult, warmup=args.warmup,
                     seed=args.seed, vddl_mode=args.vddl_mode, augment=args.augment,
                     eval_every=args.eval_every, precise_bn=args.precise_bn, log_every=args.log_every)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    history = train(model, train_samples, tc, eval_samples, out=args.out, progress=progress, log=log,
                    extra={"config_name": cfg.name, "data_seed": args.data_seed, "train_frames": args.train_frames,
                           "eval_seed": args.eval_seed, "eval_frames": args.eval_frames,
                           "command": " ".join(["python -m admap.training", *(sys.argv[1:] if argv is None else argv)]),
                           **({"init": parent} if parent else {})})
    print(f"trained {args.steps} steps in {time.time() - t0:.0f} s; checkpoint {args.out}", file=sys.stderr)
    if history and "mAP" in history[-1]:
        print(json.dumps(history[-1]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
