"""`scalablemap train`: train a preset on a manifest dataset (see scalablemap.training.loop)."""

from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", required=True, help="preset name (nano, paper-r50-long, paper-r50-regular)")
    p.add_argument("--data", required=True, help="dataset folder with manifest.jsonl")
    p.add_argument("--out", required=True, help="output folder (checkpoints, metrics.jsonl, loss_curve.png)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--steps", type=int, help="optimisation steps")
    g.add_argument("--epochs", type=float, help="epochs over the dataset")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--resume", action="store_true", help="continue from OUT/train_state.safetensors")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=0, help="data-loader worker processes")
    p.add_argument("--ckpt-every", type=int, default=200, help="checkpoint period in steps")
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--lr", type=float, help="override the preset's base learning rate")
    p.add_argument("--warmup", type=int, help="override the warm-up iterations")
    p.add_argument("--init", help="warm-start weights from this checkpoint")
    p.add_argument("--no-augment", action="store_true", help="disable photometric augmentation")
    p.add_argument(
        "--save-dtype",
        choices=["float32", "float16"],
        default="float32",
        help="dtype of the final checkpoint's weights",
    )
    p.add_argument(
        "--precision",
        choices=["auto", "fp32", "bf16"],
        default="auto",
        help="forward-pass precision: auto = bf16 autocast on CUDA, fp32 on CPU; bf16 on CPU uses AMX / "
        "AVX-512-BF16 where present (faster, not bit-identical to fp32)",
    )
    p.add_argument(
        "--ema",
        type=float,
        metavar="DECAY",
        help="also keep an exponential moving average of the weights with this decay (e.g. 0.999); "
        "written as model_ema_last / model_ema_final.safetensors",
    )
    p.add_argument("--no-progress", action="store_true")


def main(args) -> int:
    import dataclasses

    import torch

    from scalablemap.model.config import get_preset
    from scalablemap.training.loop import TrainOptions, train

    if args.device == "cpu":
        torch.use_deterministic_algorithms(True, warn_only=True)
    cfg = get_preset(args.preset)
    optim = cfg.optim
    if args.lr is not None:
        optim = dataclasses.replace(optim, lr=args.lr)
    if args.warmup is not None:
        optim = dataclasses.replace(optim, warmup_iters=args.warmup)
    cfg = cfg.replace(optim=optim)
    opts = TrainOptions(
        data=args.data,
        out=args.out,
        steps=args.steps,
        epochs=args.epochs,
        batch_size=args.batch_size,
        resume=args.resume,
        device=args.device,
        seed=args.seed,
        workers=args.workers,
        ckpt_every=args.ckpt_every,
        log_every=args.log_every,
        init=args.init,
        augment=not args.no_augment,
        progress=not args.no_progress,
        save_dtype=args.save_dtype,
        precision=args.precision,
        ema_decay=args.ema,
    )
    result = train(cfg, opts)
    print(json.dumps(result))
    return 0
