"""BEV coordinates: metres in the ego frame <-> the network's normalised (u, v) in [0, 1].

Ego frame of nuScenes: x forward, y left, z up, metres, origin at the rear axle on the ground. The network
predicts points as u = (x - x0) / (x1 - x0), v = (y - y0) / (y1 - y0) over the preset's perception range.

Torch only: the serving path (post-processing) and the training path (targets, losses, matching) share these,
so inference never imports training-target code or its geometry dependencies.
"""

from __future__ import annotations

import torch


def normalize(points: torch.Tensor, x_range, y_range) -> torch.Tensor:
    """Metres (..., 2) -> normalised (u, v): u = (x - x0)/(x1 - x0), v = (y - y0)/(y1 - y0)."""
    lo = points.new_tensor([x_range[0], y_range[0]])
    span = points.new_tensor([x_range[1] - x_range[0], y_range[1] - y_range[0]])
    return (points - lo) / span


def denormalize(points: torch.Tensor, x_range, y_range) -> torch.Tensor:
    """Normalised (u, v) (..., 2) -> metres in the ego frame; the inverse of `normalize`."""
    lo = points.new_tensor([x_range[0], y_range[0]])
    span = points.new_tensor([x_range[1] - x_range[0], y_range[1] - y_range[0]])
    return points * span + lo


__all__ = ["denormalize", "normalize"]
