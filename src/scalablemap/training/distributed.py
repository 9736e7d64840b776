"""Data-parallel training under torchrun: process group, rank-aware sharding, cross-process BatchNorm and
loss normalisation.

Launch (one process per device; torchrun sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT):

    torchrun --nproc-per-node 2 -m scalablemap.cli train --preset nano ...        # CPU, gloo
    torchrun --nproc-per-node 8 -m scalablemap.cli train --preset paper-r50-long \\
        --device cuda --backbone-weights resnet50.pth ...                         # 8 GPUs, NCCL, bf16 autocast

Backend: nccl when the device is CUDA, gloo otherwise. Equivalence rule: a run on W processes with per-process
batch B follows the same trajectory as one process with batch W x B over the same samples, because
- every optimisation step's global batch is the same slice of the epoch permutation (drawn from (seed, epoch));
  rank r takes the r-th block of B samples of it,
- augmentation is a function of (seed, epoch, sample index),
- BatchNorm layers that train use statistics over the global batch (`GlobalBatchNorm2d`),
- the set-loss normaliser (the number of matched elements) is summed over the processes and divided by W
  (DistributedDataParallel averages the gradients over W),
- gradient clipping sees the averaged, i.e. global, gradient.
Dropout draws differ per process (off in `nano`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class DistContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            torch.distributed.barrier()

    def mean(self, t: torch.Tensor) -> torch.Tensor:
        """The average of `t` over the processes (no autograd)."""
        if not self.enabled:
            return t
        t = t.detach().clone()
        torch.distributed.all_reduce(t)
        return t / self.world_size

    def close(self) -> None:
        if self.enabled and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def backend_for(device: torch.device) -> str:
    return "nccl" if device.type == "cuda" else "gloo"


def init_from_env(device_name: str) -> tuple[DistContext, torch.device]:
    """Join the process group when started by torchrun (WORLD_SIZE > 1); returns (context, this process's
    device: cuda:LOCAL_RANK for a CUDA run)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    device = torch.device(device_name)
    if world <= 1:
        return DistContext(), device
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    backend = backend_for(device)
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend=backend)
    return DistContext(rank, world, local_rank, backend), device


def shard_indices(n: int, batch: int, world: int, rank: int, seed: int, epoch: int, start_step: int) -> list[int]:
    """This process's sample order for one epoch from optimisation step `start_step` on.

    The epoch permutation is drawn from (seed, epoch) and cut to whole global batches (batch x world); step s of
    the epoch uses permutation entries [s * G, (s + 1) * G) and rank r its block [r * batch, (r + 1) * batch).
    With world 1 this is the single-process order."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    steps = n // (batch * world)
    perm = torch.randperm(n, generator=g)[: steps * batch * world]
    return perm.view(steps, world, batch)[start_step:, rank].flatten().tolist()


class _SumOverProcesses(torch.autograd.Function):
    """All-reduce (sum) with autograd: the gradient of a sum over processes is the sum of the gradients."""

    @staticmethod
    def forward(ctx, t: torch.Tensor) -> torch.Tensor:
        t = t.clone(memory_format=torch.contiguous_format)
        torch.distributed.all_reduce(t)
        return t

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        grad = grad.clone(memory_format=torch.contiguous_format)
        torch.distributed.all_reduce(grad)
        return grad


def all_reduce(t: torch.Tensor) -> torch.Tensor:
    return _SumOverProcesses.apply(t)


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose training-mode statistics cover the global batch of all processes (any backend: the
    sums go through an autograd-aware all-reduce, so gloo on CPU works as NCCL does). Two passes (mean, then the
    centred second moment) for precision. Eval mode and single-process use are plain BatchNorm2d."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or not (torch.distributed.is_available() and torch.distributed.is_initialized()):
            return super().forward(x)
        dtype = x.dtype
        xf = x.float()
        c = xf.shape[1]
        count = torch.tensor([xf.numel() / c], dtype=torch.float32, device=xf.device)
        s = all_reduce(torch.cat([xf.sum((0, 2, 3)), count]))
        total = s[-1]
        mean = s[:c] / total
        centred = xf - mean.view(1, c, 1, 1)
        var = all_reduce((centred * centred).sum((0, 2, 3))) / total
        with torch.no_grad():
            self.num_batches_tracked.add_(1)
            m = (1.0 / float(self.num_batches_tracked)) if self.momentum is None else self.momentum
            unbiased = var * (total / (total - 1).clamp(min=1))
            self.running_mean.mul_(1 - m).add_(mean.detach() * m)
            self.running_var.mul_(1 - m).add_(unbiased.detach() * m)
        y = centred * torch.rsqrt(var + self.eps).view(1, c, 1, 1)
        if self.affine:
            y = y * self.weight.view(1, c, 1, 1) + self.bias.view(1, c, 1, 1)
        return y.to(dtype)


def convert_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every plain BatchNorm2d in `module` (in place) by a GlobalBatchNorm2d with the same state,
    requires_grad and mode. Frozen BatchNorms (kept in eval mode) behave exactly as before."""
    for name, child in module.named_children():
        if type(child) is nn.BatchNorm2d:
            new = GlobalBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine, True)
            new.to(child.weight.device if child.affine else child.running_mean.device)
            new.load_state_dict(child.state_dict())
            if child.affine:
                new.weight.requires_grad_(child.weight.requires_grad)
                new.bias.requires_grad_(child.bias.requires_grad)
            new.train(child.training)
            setattr(module, name, new)
        else:
            convert_batchnorm(child)
    return module


def global_count(ctx: DistContext):
    """The set-loss normaliser for SetCriterion: max(sum of matched elements over the processes, 1) / W."""

    def reduce(k: int, device) -> torch.Tensor | int:
        if not ctx.enabled:
            return max(k, 1)
        t = torch.tensor([float(k)], device=device)
        torch.distributed.all_reduce(t)
        return t.clamp(min=1.0)[0] / ctx.world_size

    return reduce
