"""Hungarian matching of predicted instances to GT, per decoder layer (OD-22 in docs/official-differences.md).

Cost C[k, g] = w_cls * focal_cost[k, label_g] + w_pts * min_o sum_{p, xy} |pred_k - order_o(g)| in normalised
coordinates, the GT sub-indexed to the layer's density. The argmin order is returned with the assignment.
The point cost is one `cdist` per sample over all orders of all GT instances at once (no per-order loop); the
Hungarian step runs on the small (N, G) matrix with scipy.
"""

from __future__ import annotations

import torch
from torch import nn

from scalablemap._extras import MissingDependency
from scalablemap.model.coords import normalize
from scalablemap.model.targets import layer_targets

try:
    from scipy.optimize import linear_sum_assignment
except ModuleNotFoundError as e:
    raise MissingDependency("scipy", "Hungarian matching (training)", "model") from e

_BIG = 1e8  # cost of an invalid (padded) order; finite so scipy never sees inf


def focal_class_cost(logits: torch.Tensor, labels: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0):
    """Focal matching cost (official/MapTR): (pos - neg)[k, label_g]. logits (K, C), labels (G,) -> (K, G)."""
    eps = 1e-12
    p = logits.sigmoid()
    neg = -(1 - alpha) * p.pow(gamma) * (1 - p + eps).log()
    pos = -alpha * (1 - p).pow(gamma) * (p + eps).log()
    return (pos - neg)[:, labels]


def order_point_cost(pred: torch.Tensor, orders: torch.Tensor, order_mask: torch.Tensor):
    """Ordered L1 cost, min over the orders.

    Args:
        pred: (K, P, 2) normalised predictions.
        orders: (G, S, P, 2) normalised GT orders; order_mask (G, S) bool.
    Returns: cost (K, G) = min_o sum |pred - order|, order_idx (K, G) long (the argmin).
    """
    K, P, _ = pred.shape
    G, S = order_mask.shape
    d = torch.cdist(pred.reshape(1, K, P * 2), orders.reshape(1, G * S, P * 2), p=1)[0]  # (K, G*S)
    d = d.view(K, G, S).masked_fill(~order_mask[None], _BIG)  # (K, G, S)
    cost, order_idx = d.min(dim=-1)  # (K, G)
    return cost, order_idx


class HungarianMatcher(nn.Module):
    """Matches one decoder layer's predictions to the GT at the same density.

    forward(outputs, targets) with outputs {"pred_logits" (B, N, C), "pred_points" (B, N, P, 2) in [0, 1]} and
    targets a list (B) of `build_targets` dicts (full density, metres). Returns per sample a tuple
    (pred_idx (M,), gt_idx (M,), order_idx (M,)) of long tensors on the CPU, M = min(N, G).
    """

    def __init__(self, cfg):
        super().__init__()
        self.x_range, self.y_range = cfg.x_range, cfg.y_range
        self.w_cls = cfg.cost_weights.cls
        self.w_pts = cfg.cost_weights.pts
        self.alpha, self.gamma = cfg.focal_alpha, cfg.focal_gamma

    @torch.no_grad()
    def forward(self, outputs: dict, targets: list[dict]):
        logits, points = outputs["pred_logits"], outputs["pred_points"]
        B, N, C = logits.shape
        P = points.shape[2]
        layer = [layer_targets(t, P) for t in targets]
        sizes = [len(t["labels"]) for t in layer]
        empty = torch.zeros(0, dtype=torch.long)
        if sum(sizes) == 0:
            return [(empty, empty, empty) for _ in range(B)]
        dev = logits.device
        logits_f = logits.detach().float()  # (B, N, C)
        points_f = points.detach().float()  # (B, N, P, 2)
        out = []
        for b, t in enumerate(layer):
            if sizes[b] == 0:
                out.append((empty, empty, empty))
                continue
            labels = t["labels"].to(dev)  # (G,)
            orders = normalize(t["orders"].to(dev, torch.float32), self.x_range, self.y_range)  # (G, S, P, 2)
            c_cls = focal_class_cost(logits_f[b], labels, self.alpha, self.gamma)  # (N, G)
            c_pts, order_idx = order_point_cost(points_f[b], orders, t["order_mask"].to(dev))  # (N, G)
            cost = self.w_cls * c_cls + self.w_pts * c_pts
            cost = torch.nan_to_num(cost, nan=_BIG, posinf=_BIG, neginf=-_BIG).cpu()
            rows, cols = linear_sum_assignment(cost.numpy())
            rows = torch.as_tensor(rows, dtype=torch.long)
            cols = torch.as_tensor(cols, dtype=torch.long)
            out.append((rows, cols, order_idx.cpu()[rows, cols]))
        return out


def build_matcher(cfg) -> HungarianMatcher:
    return HungarianMatcher(cfg)


__all__ = ["HungarianMatcher", "build_matcher", "focal_class_cost", "order_point_cost"]
