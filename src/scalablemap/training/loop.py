"""The training loop: AdamW with a backbone learning-rate multiplier, warm-up + cosine decay, gradient clipping,
bf16 autocast (on CUDA by default, on CPU with --precision bf16), photometric jitter and GridMask
(`scalablemap.training.augment`), optional ImageNet backbone weights (then `frozen_stages` / `freeze_bn` apply),
an optional exponential moving average of the weights, data parallelism under torchrun
(`scalablemap.training.distributed`), periodic safetensors checkpoints with exact resume, a JSONL metrics log
and a loss-curve PNG. Every checkpoint carries a model card (the data, this run and the runs of its --init
checkpoint: `scalablemap.training.card`).

Determinism: on CPU, a run with a given seed is reproducible, and a run resumed from a checkpoint reaches the same
weights as an uninterrupted one. The data order of epoch e is a permutation drawn from (seed, e); augmentation is
a function of (seed, epoch, sample index) and so differs from epoch to epoch; the dropout RNG is saved in the
training state. Under torchrun only rank 0 writes checkpoints, the training state, metrics and the loss curve.

Output folder layout:
    model_last.safetensors (+ .json)    the latest weights, loadable by `scalablemap serve --checkpoint`
    model_final.safetensors (+ .json)   written when the run completes
    model_ema_last / model_ema_final    the exponential moving average of the weights (with --ema DECAY)
    train_state.safetensors             optimiser state, step, RNG (for --resume)
    metrics.jsonl                       one line per logged step
    loss_curve.png
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from scalablemap.model.config import ModelConfig
from scalablemap.model.precision import as_float32
from scalablemap.training.schedule import lr_factor

STATE_FILE = "train_state.safetensors"
LAST_MODEL = "model_last.safetensors"
FINAL_MODEL = "model_final.safetensors"
EMA_LAST_MODEL = "model_ema_last.safetensors"
EMA_FINAL_MODEL = "model_ema_final.safetensors"


class WeightEMA:
    """Exponential moving average of a model's floating-point state (parameters and BatchNorm statistics):
    ema <- decay * ema + (1 - decay) * current after every optimiser step; integer buffers are copied. The
    average starts at the weights the run starts from (the --init weights for a warm start)."""

    def __init__(self, model: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        import copy

        self.decay = float(decay)
        self.module = copy.deepcopy(model).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        current = model.state_dict()
        for k, v in self.module.state_dict().items():
            if v.is_floating_point():
                v.lerp_(current[k].detach(), 1.0 - self.decay)
            else:
                v.copy_(current[k])

    def state_dict(self) -> dict:
        return {k: v.detach().cpu().contiguous() for k, v in self.module.state_dict().items()}

    def load_state_dict(self, tensors: dict) -> None:
        self.module.load_state_dict(tensors)


@dataclass
class TrainOptions:
    data: str | list[str]  # one dataset folder, or several trained as one (MixedDataset)
    out: str
    steps: int | None = None
    epochs: float | None = None  # neither steps nor epochs: cfg.optim.epochs
    batch_size: int | None = None  # per process; None = cfg.optim.batch_size / number of processes
    resume: bool = False
    device: str = "cpu"
    seed: int = 0
    workers: int = 0
    ckpt_every: int = 200
    log_every: int = 10
    init: str | None = None  # warm-start weights from a checkpoint (not a resume)
    augment: bool = True
    progress: bool = True
    save_dtype: str = "float32"
    precision: str = "auto"  # auto (bf16 autocast on CUDA, fp32 on CPU), fp32, bf16, fp64 (equivalence checks)
    ema_decay: float | None = None  # keep an exponential moving average of the weights (e.g. 0.999)
    backbone_weights: str | None = None  # ImageNet weights file (.pth / .safetensors): torchvision ResNet naming,
    # or efficientnet_pytorch naming for EfficientNet-Lite0 (`train --backbone-weights imagenet` resolves the file)


PRECISIONS = ("auto", "fp32", "bf16", "fp64")


def data_folders(data: str | list[str]) -> list[str]:
    """TrainOptions.data as a list of folders."""
    return [data] if isinstance(data, (str, Path)) else [str(d) for d in data]


def use_bf16_autocast(precision: str, device: torch.device) -> bool:
    """Whether the forward pass runs under bf16 autocast. "auto" keeps CPU runs in fp32 (bit-reproducible across
    machines); "bf16" on CPU uses the AMX / AVX-512-BF16 kernels where the processor has them (about 1.3x faster
    per step on this project's Xeon); the losses are always computed in fp32."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        return device.type == "cuda"
    return precision == "bf16"


def compute_dtype(precision: str) -> torch.dtype:
    """The weights' and inputs' dtype: float64 for "fp64" (slow; for checking that two runs follow the same
    trajectory, where float32 rounding would flip near-tied Hungarian matches of a fresh model), else float32."""
    return torch.float64 if precision == "fp64" else torch.float32


class _Collate:
    """Collates dataset items and builds the HSMR targets (runs inside the loader workers)."""

    def __init__(self, cfg: ModelConfig):
        self.cfg = cfg

    def __call__(self, items):
        from scalablemap.model.targets import build_targets

        images = torch.stack([it["images"] for it in items])
        ego2img = torch.stack([it["ego2img"] for it in items])
        targets = [build_targets(it["vectors"] or [], self.cfg) for it in items]
        if all(it.get("drivable") is not None for it in items):
            drivable = torch.stack([torch.as_tensor(it["drivable"]).long() for it in items])
        else:
            drivable = None
        return images, ego2img, targets, drivable, [it["sample_id"] for it in items]


def param_groups(model: torch.nn.Module, cfg: ModelConfig):
    """Two AdamW groups: backbone (lr x backbone_lr_mult) and the rest. Frozen parameters are left out."""
    backbone, rest = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (backbone if name.startswith("backbone.") else rest).append(p)
    o = cfg.optim
    groups = []
    if backbone:
        groups.append(
            {
                "params": backbone,
                "lr": o.lr * o.backbone_lr_mult,
                "base_lr": o.lr * o.backbone_lr_mult,
                "name": "backbone",
            }
        )
    groups.append({"params": rest, "lr": o.lr, "base_lr": o.lr, "name": "rest"})
    return groups


def _move_targets(targets, device):
    return [{k: (v.to(device) if torch.is_tensor(v) else v) for k, v in t.items()} for t in targets]


# ------------------------------------------------------------------ training state (de)serialisation


def save_train_state(
    path: Path, model, optimizer, step: int, epoch_seed: int, extra: dict, ema: dict | None = None
) -> None:
    tensors = {f"ema.{k}": v for k, v in (ema or {}).items()}
    opt_sd = optimizer.state_dict()
    for pid, st in opt_sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"opt.{pid}.{k}"] = v.detach().cpu().contiguous()
    tensors["rng.torch"] = torch.get_rng_state().contiguous()
    groups = [{k: v for k, v in g.items() if k != "params"} | {"params": g["params"]} for g in opt_sd["param_groups"]]
    meta = {
        "step": str(step),
        "epoch_seed": str(epoch_seed),
        "param_groups": json.dumps(groups),
        "extra": json.dumps(extra),
        "format": "scalablemap-train-state-v1",
    }
    tmp = path.with_suffix(".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.replace(tmp, path)


def load_train_state(path: Path, optimizer) -> tuple[int, dict, dict | None]:
    """Restore the optimiser and RNG state; returns (step, extra, weight-EMA tensors or None if the run kept none)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    if meta.get("format") != "scalablemap-train-state-v1":
        raise ValueError(f"{path}: not a scalablemap training state file")
    tensors = load_file(str(path))
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        if key.startswith("opt."):
            _, pid, k = key.split(".", 2)
            state.setdefault(int(pid), {})[k] = v
    groups = json.loads(meta["param_groups"])
    optimizer.load_state_dict({"state": state, "param_groups": groups})
    torch.set_rng_state(tensors["rng.torch"])
    ema = {k[len("ema.") :]: v for k, v in tensors.items() if k.startswith("ema.")}
    return int(meta["step"]), json.loads(meta.get("extra", "{}")), ema or None


# ------------------------------------------------------------------ loss curve


def plot_loss_curve(metrics_path: Path, out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, losses, lrs = [], [], []
    with open(metrics_path) as f:
        for line in f:
            rec = json.loads(line)
            if "loss" in rec:
                steps.append(rec["step"])
                losses.append(rec["loss"])
                lrs.append(rec["lr"])
    if not steps:
        return
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    ax.plot(steps, losses, lw=0.8, color="tab:blue", alpha=0.35, label="logged steps")
    if len(losses) >= 5:  # moving average over ~1/20 of the run (at least 5 logged points)
        k = max(5, len(losses) // 20)
        avg = [
            sum(losses[max(0, i - k + 1) : i + 1]) / len(losses[max(0, i - k + 1) : i + 1]) for i in range(len(losses))
        ]
        ax.plot(steps, avg, lw=1.8, color="tab:blue", label=f"moving average ({k} points)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("total loss", color="tab:blue")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(steps, lrs, lw=1.0, color="tab:orange")
    ax2.set_ylabel("learning rate", color="tab:orange")
    ax.set_title("ScalableMap training loss")
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)


# ------------------------------------------------------------------ main loop


def _state_meta(path: Path) -> dict:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return f.metadata() or {}


def _init_backbone(model, cfg: ModelConfig, opts: TrainOptions, out: Path, init_meta: dict | None) -> str | None:
    """Load --backbone-weights and freeze as the config says; returns the weights' tag (None = from scratch).

    Freezing applies when ImageNet weights are in the backbone: loaded now, carried by the --init checkpoint, or
    by the run being resumed. A from-scratch run trains every parameter and every BatchNorm (OD-35)."""
    from scalablemap.model.backbone import load_backbone_weights, read_backbone_weights
    from scalablemap.model.checkpoint import file_sha256

    tag = None
    state_path = out / STATE_FILE
    if opts.resume and state_path.exists():
        extra = json.loads(_state_meta(state_path).get("extra", "{}"))
        tag = extra.get("backbone_weights")
        if opts.backbone_weights and tag is None:
            raise ValueError(
                f"--backbone-weights: the run in {out} started without backbone weights; resume it without them"
            )
    elif opts.backbone_weights:
        sd = read_backbone_weights(opts.backbone_weights)
        load_backbone_weights(model.backbone, sd, source=str(opts.backbone_weights))
        tag = f"{Path(opts.backbone_weights).name}:{file_sha256(opts.backbone_weights)[:16]}"
    elif init_meta and init_meta.get("backbone_weights"):
        tag = init_meta["backbone_weights"]
    if tag is not None:
        model.backbone.set_freeze(cfg.frozen_stages, cfg.freeze_bn)
    return tag


def train(cfg: ModelConfig, opts: TrainOptions) -> dict:
    from scalablemap.training.distributed import init_from_env

    ctx, device = init_from_env(opts.device)
    try:
        return _train(cfg, opts, ctx, device)
    finally:
        ctx.close()


@dataclass
class _Run:
    """What the stages of one training run share: the set-up (model, data, optimiser, batch plan) and the state
    that the steps move on (step, EMA, the logging window)."""

    cfg: ModelConfig
    opts: TrainOptions
    ctx: object  # scalablemap.training.distributed's process context
    device: torch.device
    out: Path
    net: torch.nn.Module  # the module that is saved
    model: torch.nn.Module  # `net`, or its DistributedDataParallel wrapper
    criterion: object
    dtype: torch.dtype
    dataset: object
    batch_size: int
    steps_per_epoch: int
    total_steps: int
    optimizer: torch.optim.Optimizer
    backbone_tag: str | None
    step: int = 0
    ema: WeightEMA | None = None
    last_loss: float = float("nan")
    t_window: float = 0.0
    n_window: int = 0
    metrics_f: object = None
    pbar: object = None
    card_base: object = None  # scalablemap.training.card.CardBase
    t_start: float = 0.0
    wall_before: float = 0.0  # seconds the run had trained before a --resume

    @property
    def ckpt_meta(self) -> dict:
        return {"backbone_weights": self.backbone_tag} if self.backbone_tag else {}

    @property
    def wall_time_s(self) -> float:
        return self.wall_before + (time.perf_counter() - self.t_start)

    def card(self, ema: float | None = None) -> dict:
        """The model card of the weights now (`ema`: the decay, for the weight average's checkpoints)."""
        from scalablemap.training.card import run_card

        return run_card(self.card_base, self.step, self.wall_time_s, ema)


def _batch_plan(cfg: ModelConfig, opts: TrainOptions, n: int, world: int) -> tuple[int, int, int]:
    """(batch per process, steps per epoch, total steps) for `n` samples on `world` processes."""
    if n == 0:
        raise ValueError(f"{opts.data}: the dataset has no samples")
    if opts.batch_size is None:
        if cfg.optim.batch_size % world:
            raise ValueError(f"optim.batch_size {cfg.optim.batch_size} is not divisible by the {world} processes")
        bs = min(max(cfg.optim.batch_size // world, 1), max(n // world, 1))
    else:
        if opts.batch_size < 1:
            raise ValueError(f"--batch-size must be >= 1, got {opts.batch_size}")
        bs = min(opts.batch_size, max(n // world, 1))
    if bs * world > n:
        raise ValueError(f"{opts.data}: {n} samples cannot fill one global batch of {bs} x {world} processes")
    steps_per_epoch = max(n // (bs * world), 1)
    if opts.steps is not None:
        return bs, steps_per_epoch, int(opts.steps)
    epochs = cfg.optim.epochs if opts.epochs is None else opts.epochs
    return bs, steps_per_epoch, int(math.ceil(epochs * steps_per_epoch))


def _set_up(cfg: ModelConfig, opts: TrainOptions, ctx, device: torch.device) -> _Run:
    """The output folder, the model (--init, --backbone-weights, precision, BatchNorm across ranks), the data and
    its batch plan, and the optimiser; the seeded order of these is part of a run's determinism."""
    from scalablemap.model.checkpoint import load_checkpoint
    from scalablemap.model.network import build_model
    from scalablemap.training.augment import MixedDataset
    from scalablemap.training.distributed import convert_batchnorm, global_count

    out = Path(opts.out)
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
    ctx.barrier()
    torch.manual_seed(opts.seed)

    model, criterion, _ = build_model(cfg)
    init_meta = None
    if opts.init:
        init_model, _, init_meta = load_checkpoint(opts.init, cfg=cfg)
        model.load_state_dict(init_model.state_dict())
    backbone_tag = _init_backbone(model, cfg, opts, out, init_meta)
    dtype = compute_dtype(opts.precision)
    model.to(device=device, dtype=dtype)
    if ctx.enabled:  # before the optimiser is built: the replacement BatchNorms bring their own parameters
        convert_batchnorm(model)
        criterion.count_fn = global_count(ctx)
    criterion.to(device) if isinstance(criterion, torch.nn.Module) else None

    dataset = MixedDataset(data_folders(opts.data), cfg, augment=opts.augment, seed=opts.seed)
    bs, steps_per_epoch, total_steps = _batch_plan(cfg, opts, len(dataset), ctx.world_size)
    optimizer = torch.optim.AdamW(param_groups(model, cfg), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    return _Run(
        cfg, opts, ctx, device, out, model, model, criterion, dtype, dataset, bs, steps_per_epoch, total_steps,
        optimizer, backbone_tag,
    )  # fmt: skip


def _resume(run: _Run) -> None:
    """--resume: the last weights, the optimiser, the step and the EMA of the run in the output folder; then the
    EMA and the data-parallel wrapper for the steps."""
    from scalablemap.model.checkpoint import load_checkpoint

    opts, out, ctx = run.opts, run.out, run.ctx
    state_path, saved_ema = out / STATE_FILE, None
    if opts.resume and state_path.exists():
        resumed = load_checkpoint(out / LAST_MODEL, cfg=run.cfg)[0]
        run.net.load_state_dict(resumed.state_dict())
        run.step, extra, saved_ema = load_train_state(state_path, run.optimizer)
        run.wall_before = float(extra.get("wall_time_s") or 0.0)
        if ctx.is_main:
            print(f"resumed from {out / LAST_MODEL} at step {run.step}", file=sys.stderr)
    elif opts.resume and ctx.is_main:
        print(f"--resume: no training state in {out}, starting from scratch", file=sys.stderr)
    run.ema = WeightEMA(run.net, opts.ema_decay) if opts.ema_decay is not None else None
    if run.ema is not None and run.step > 0:
        if saved_ema is None:
            raise ValueError(f"{state_path}: --ema was given but the run being resumed kept no weight EMA")
        run.ema.load_state_dict(saved_ema)
    if ctx.enabled:
        device = run.device
        run.model = torch.nn.parallel.DistributedDataParallel(
            run.net, device_ids=[device.index] if device.type == "cuda" else None
        )


def _epoch_loader(run: _Run, collate) -> tuple[int, torch.utils.data.DataLoader]:
    """(epoch, the loader of this process's share of the epoch from the current step on)."""
    from scalablemap.training.distributed import shard_indices

    opts, ctx = run.opts, run.ctx
    epoch, within = divmod(run.step, run.steps_per_epoch)
    run.dataset.set_epoch(epoch)
    indices = shard_indices(len(run.dataset), run.batch_size, ctx.world_size, ctx.rank, opts.seed, epoch, within)
    loader = torch.utils.data.DataLoader(
        torch.utils.data.Subset(run.dataset, indices),
        batch_size=run.batch_size,
        shuffle=False,
        drop_last=True,
        num_workers=opts.workers,
        collate_fn=collate,
        generator=torch.Generator().manual_seed(opts.seed + epoch),
        persistent_workers=False,
    )
    return epoch, loader


def _step(run: _Run, batch, use_amp: bool):
    """One optimiser step on `batch` -> (loss, named loss terms, gradient norm)."""
    o, device, dtype = run.cfg.optim, run.device, run.dtype
    images, ego2img, targets, drivable, _ids = batch
    factor = lr_factor(run.step, run.total_steps, o.warmup_iters, o.warmup_ratio, o.min_lr_ratio)
    for grp in run.optimizer.param_groups:
        grp["lr"] = grp["base_lr"] * factor
    images = images.to(device, dtype, non_blocking=True)
    ego2img = ego2img.to(device, dtype)
    targets = _move_targets(targets, device)
    drivable = drivable.to(device) if drivable is not None else None
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_amp):
        outputs = run.model(images, ego2img)
    if dtype == torch.float32:
        outputs = as_float32(outputs)
    loss, terms = run.criterion(outputs, targets, drivable)
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(run.net.parameters(), o.grad_clip)
    run.optimizer.step()
    if run.ema is not None:
        run.ema.update(run.net)
    run.step += 1
    run.n_window += images.shape[0] * run.ctx.world_size
    return loss, terms, grad_norm


def _log(run: _Run, epoch: int, loss, terms: dict, grad_norm) -> None:
    """A metrics line (losses averaged over the processes) and the progress bar's figures."""
    W = run.ctx.world_size
    names = sorted(terms)
    vals = run.ctx.mean(torch.stack([loss.detach().float()] + [terms[k].float() for k in names]))
    run.last_loss = float(vals[0])
    dt = time.perf_counter() - run.t_window
    sps = run.n_window / dt if dt > 0 else 0.0
    run.t_window, run.n_window = time.perf_counter(), 0
    rec = {
        "step": run.step,
        "epoch": epoch,
        "loss": run.last_loss,
        "lr": run.optimizer.param_groups[-1]["lr"],
        "grad_norm": float(grad_norm),
        "samples_per_s": float(f"{sps:.4g}"),
        "terms": {k: round(float(v), 6) for k, v in zip(names, vals[1:])},
    }
    if W > 1:
        rec["processes"] = W
    if run.metrics_f is not None:
        run.metrics_f.write(json.dumps(rec) + "\n")
        run.metrics_f.flush()
    if run.pbar is not None:
        run.pbar.set_postfix(loss=f"{run.last_loss:.3f}", lr=f"{rec['lr']:.2e}", sps=f"{sps:.2f}")


def _checkpoint(run: _Run) -> None:
    """The last weights (and EMA), the training state for --resume and the loss curve (rank 0)."""
    from scalablemap.model.checkpoint import save_checkpoint

    out, step, ema, meta = run.out, run.step, run.ema, run.ckpt_meta
    save_checkpoint(out / LAST_MODEL, run.net, run.cfg, meta={"step": str(step), **meta}, card=run.card())
    if ema is not None:
        ema_meta = {"step": str(step), "ema": str(ema.decay), **meta}
        save_checkpoint(out / EMA_LAST_MODEL, ema.module, run.cfg, meta=ema_meta, card=run.card(ema.decay))
    save_train_state(
        out / STATE_FILE,
        run.net,
        run.optimizer,
        step,
        run.opts.seed,
        {
            "total_steps": run.total_steps,
            "backbone_weights": run.backbone_tag,
            "processes": run.ctx.world_size,
            "wall_time_s": run.wall_time_s,
        },
        ema=ema.state_dict() if ema is not None else None,
    )
    plot_loss_curve(out / "metrics.jsonl", out / "loss_curve.png")


def _loop(run: _Run) -> None:
    """Steps until `total_steps`, epoch by epoch, logging every `log_every` and checkpointing every `ckpt_every`."""
    opts, ctx = run.opts, run.ctx
    collate = _Collate(run.cfg)
    use_amp = use_bf16_autocast(opts.precision, run.device)
    if opts.progress and ctx.is_main:
        from tqdm import tqdm

        run.pbar = tqdm(total=run.total_steps, initial=run.step, desc="train", dynamic_ncols=True, file=sys.stderr)
    run.t_window, run.n_window = time.perf_counter(), 0
    run.model.train()
    while run.step < run.total_steps:
        epoch, loader = _epoch_loader(run, collate)
        for batch in loader:
            loss, terms, grad_norm = _step(run, batch, use_amp)
            step, total = run.step, run.total_steps
            if step % opts.log_every == 0 or step == total or step == 1:
                _log(run, epoch, loss, terms, grad_norm)
            if run.pbar is not None:
                run.pbar.update(1)
            if (step % opts.ckpt_every == 0 or step == total) and ctx.is_main:
                _checkpoint(run)
            if step >= total:
                break
    if run.pbar is not None:
        run.pbar.close()


def _finish(run: _Run) -> dict:
    """The final weights (and EMA) in the --save-dtype, the loss curve, and the run's summary."""
    from scalablemap.model.checkpoint import save_checkpoint

    opts, out, ema = run.opts, run.out, run.ema
    if run.ctx.is_main:
        save_dtype = torch.float16 if opts.save_dtype == "float16" else torch.float32
        meta = {"step": str(run.step), "seed": str(opts.seed), **run.ckpt_meta}
        save_checkpoint(out / FINAL_MODEL, run.net, run.cfg, meta=meta, dtype=save_dtype, card=run.card())
        if ema is not None:
            ema_meta = {**meta, "ema": str(ema.decay)}
            ema_card = run.card(ema.decay)
            save_checkpoint(out / EMA_FINAL_MODEL, ema.module, run.cfg, meta=ema_meta, dtype=save_dtype, card=ema_card)
        plot_loss_curve(out / "metrics.jsonl", out / "loss_curve.png")
    run.ctx.barrier()
    return {
        "steps": run.step,
        "final_loss": run.last_loss,
        "out": str(out),
        "processes": run.ctx.world_size,
        "batch_per_process": run.batch_size,
    }


def _train(cfg: ModelConfig, opts: TrainOptions, ctx, device: torch.device) -> dict:
    """Set-up, resume, the steps (with their logs and checkpoints), the final weights."""
    from scalablemap.training.card import card_base

    run = _set_up(cfg, opts, ctx, device)
    amp = use_bf16_autocast(opts.precision, run.device)
    run.card_base = card_base(cfg, opts, run.dataset.sizes, run.batch_size, ctx.world_size, amp)
    _resume(run)
    run.t_start = time.perf_counter()
    if ctx.is_main:
        (run.out / "config.json").write_text(cfg.to_json())
        run.metrics_f = open(run.out / "metrics.jsonl", "a" if run.step > 0 else "w")
    try:
        _loop(run)
    finally:
        if run.metrics_f is not None:
            run.metrics_f.close()
    return _finish(run)
