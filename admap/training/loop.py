"""The training loop: full training structure, official losses and optimiser.

Every MPN branch and decoder layer is supervised (:class:`admap.training.losses.MapCriterion`);
AdamW (image backbone lr x0.1), linear warm-up from lr/3 then cosine decay to lr * 1e-3 (the
official mmcv schedule, per iteration), gradient-norm clipping, batch size 1 (the lidar branch
takes one sample). Frames come prepared (:mod:`admap.training.samples`); ``augment`` adds
photometric jitter per camera and lidar point dropout / intensity jitter there.
"""
from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from admap.training.evaluation import evaluate_model, summary
from admap.training.losses import MapCriterion
from admap.training.samples import Sample, augment_inputs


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
