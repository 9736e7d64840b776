"""Learning-rate schedule: linear warm-up from `warmup_ratio * lr`, then cosine decay to `min_lr_ratio * lr`."""

from __future__ import annotations

import math


def lr_factor(step: int, total_steps: int, warmup_iters: int, warmup_ratio: float, min_lr_ratio: float) -> float:
    """Multiplier of the base learning rate at optimisation step `step` (0-based)."""
    total_steps = max(int(total_steps), 1)
    if warmup_iters > 0 and step < warmup_iters:
        k = step / warmup_iters
        warm = warmup_ratio + (1.0 - warmup_ratio) * k
    else:
        warm = 1.0
    progress = min(max(step, 0) / total_steps, 1.0)
    cosine = min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
    return warm * cosine
