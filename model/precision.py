"""Numeric precision helpers shared by training and inference (torch only, no serving code)."""

from __future__ import annotations

import torch


def as_float32(v):
    """Autocast outputs (nested dicts / lists of tensors) back to float32 for post-processing."""
    if torch.is_tensor(v):
        return v.float() if v.is_floating_point() else v
    if isinstance(v, list):
        return [as_float32(x) for x in v]
    if isinstance(v, dict):
        return {k: as_float32(x) for k, x in v.items()}
    return v


__all__ = ["as_float32"]
