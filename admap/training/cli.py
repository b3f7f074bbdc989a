"""``python -m admap.training`` / ``admap train``: train ADMap on synthetic frames, or evaluate a checkpoint.

    python -m admap.training --config demo_fusion --data synthetic --steps 4000 --lr 1e-3 --augment \
        --out demo.pth [--seed 0] [--vddl-mode paper|official|off] [--eval-every 1000] [--init CKPT]
    python -m admap.training --eval CKPT [--eval-frames 40]

Data: a fixed pool of synthetic training frames (``--train-frames``, seed ``--data-seed``),
prepared once and cached (``--cache-dir``, :mod:`admap.training.samples`), and held-out frames
of another seed (``--eval-seed``) for the periodic chamfer-AP evaluation. The loop and its
schedule: :mod:`admap.training.loop`. ``--init CKPT`` continues from a checkpoint (a new
schedule); the new checkpoint keeps the parent's training record under ``train.init``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from admap.config.resolve import resolve_config
from admap.training.evaluation import evaluate_model, summary
from admap.training.loop import TrainConfig, train
from admap.training.losses import VDDL_MODES
from admap.training.samples import DEFAULT_CACHE, load_samples


def parser(prog: str = "python -m admap.training") -> argparse.ArgumentParser:
    """The command line of training and checkpoint evaluation."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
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
    return ap


def main(argv=None, prog: str = "python -m admap.training") -> int:
    ap = parser(prog)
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
        from admap.eval.io import iter_table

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
