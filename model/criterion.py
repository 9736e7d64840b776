"""Set criterion: per-layer Hungarian matching and the ScalableMap losses (OD-22 to OD-25).

Per decoder layer l (auxiliary layers first, the final layer last), with K matched pairs and
num_pos = max(K, 1) (all samples together):
    l{l}.cls    w_cls   * sigmoid focal loss over all B x N x C logits (background = all zeros) / num_pos
    l{l}.pts    w_pts   * sum |p_hat - target| in normalised coordinates / num_pos; target = the matched order with
                          the dynamic added-vertex target (`dynamic_targets`)
    l{l}.dir    w_dir   * sum over edges of (1 - cos(e_hat, e)), metres / num_pos
    l{l}.angle  w_angle * sum over edge pairs |cos(e_hat_i, e_hat_i+1) - cos(e_i, e_i+1)|, normalised / num_pos
and once `drivable` = w_drivable * mean sigmoid focal loss on (B, 2, H, W) against one-hot {0, 1}.
The edge terms compare against the matched GT order itself (not the slid target): both give the same edge
directions, and the GT never has the zero-length edges that coinciding projections can create.
GT edges shorter than 1e-6 m carry no direction and are masked out of both edge terms.
The returned dict holds the weighted, detached terms; total = their sum (with gradient).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from scalablemap.model.coords import denormalize, normalize
from scalablemap.model.matcher import HungarianMatcher
from scalablemap.model.targets import layer_targets

_COS_EPS = 1e-6
_MIN_EDGE = 1e-6  # metres; GT edges shorter than this carry no direction and are left out of the edge terms


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0):
    """Element-wise sigmoid focal loss (RetinaNet), same shape as logits."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    a_t = alpha * targets + (1 - alpha) * (1 - targets)
    return a_t * ce * (1 - p_t).pow(gamma)


def dynamic_targets(
    target: torch.Tensor, flags: torch.Tensor, pred: torch.Tensor, apply: torch.Tensor, legacy_inside_test: bool = False
) -> torch.Tensor:
    """The "slide along the edge" target of added vertices (OD-23), vectorised over K matched pairs.

    Flagged (original) vertices are pinned. The added vertices between two consecutive flagged vertices C_j, C_j+1
    form segment j; each is projected onto e_j = C_j+1 - C_j, t = ((p - C_j).e_j)/(|e_j|^2 + 1e-5). If every point of
    the segment is inside, the targets are C_j + sort(t) e_j (the loss measures the distance to the edge), otherwise
    the uniform C_j + (1..a)/(a+1) e_j.
    Fixes OD-23: "inside" is 0 < t < 1. `legacy_inside_test=True` reproduces the official test in lidar-equivalent
    ego axes (C_j.x < p.x < C_j+1.x and C_j.y > p.y > C_j+1.y), for ablation only.
    Segment membership is read off the flags (the official recomputes it with `allocate`; both agree whenever the
    allocation matches the GT's own, and reading the flags keeps the pinned vertices consistent).

    Args:
        target: (K, P, 2) metres, the matched GT order at the layer's density.
        flags: (K, P) bool; the first and last entries must be True.
        pred: (K, P, 2) metres, the prediction (detached here).
        apply: (K,) bool, rows that use the dynamic target (others return `target`).
    Returns: (K, P, 2) metres.
    """
    K, P, _ = target.shape
    if K == 0:
        return target
    pred = pred.detach()
    pos = torch.arange(P, device=target.device).expand(K, P)  # (K, P)
    prev = torch.where(flags, pos, torch.zeros_like(pos)).cummax(dim=1).values  # (K, P) last flagged index <= i
    big = torch.full_like(pos, P - 1)
    nxt = torch.where(flags, pos, big).flip(1).cummin(dim=1).values.flip(1)  # (K, P) first flagged index >= i
    c0 = target.gather(1, prev[..., None].expand(K, P, 2))  # (K, P, 2)
    c1 = target.gather(1, nxt[..., None].expand(K, P, 2))  # (K, P, 2)
    e = c1 - c0
    t_raw = ((pred - c0) * e).sum(-1) / ((e * e).sum(-1) + 1e-5)  # (K, P)
    added = ~flags
    if legacy_inside_test:
        inside = (c0[..., 0] < pred[..., 0]) & (pred[..., 0] < c1[..., 0])
        inside &= (c0[..., 1] > pred[..., 1]) & (pred[..., 1] > c1[..., 1])
    else:
        inside = (t_raw > 0) & (t_raw < 1)
    bad = (added & ~inside).long()
    seg_bad = torch.zeros_like(bad).scatter_add_(1, prev, bad)  # (K, P) per segment start
    free = seg_bad.gather(1, prev) == 0  # (K, P) the point's segment is free
    t = t_raw.clamp(0, 1)
    # sort t within each segment: segments are contiguous, so sort the keys 4 * prev + t once per row
    key = torch.where(added, 4.0 * prev + t, 4.0 * pos - 0.5)
    t_sorted = key.sort(dim=1).values - 4.0 * prev  # (K, P)
    span = (nxt - prev).clamp(min=1).float()
    t_uniform = (pos - prev).float() / span
    t_final = torch.where(free, t_sorted, t_uniform)
    slid = c0 + t_final[..., None] * e
    out = torch.where(added[..., None], slid, target)
    return torch.where(apply[:, None, None], out, target)


def _cos(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1)).clamp(min=_COS_EPS)


class SetCriterion(nn.Module):
    """criterion(outputs, targets, drivable=None) -> (total, {name: weighted detached term})."""

    def __init__(self, cfg, matcher: HungarianMatcher | None = None):
        super().__init__()
        self.cfg = cfg
        self.matcher = HungarianMatcher(cfg) if matcher is None else matcher
        self.x_range, self.y_range = cfg.x_range, cfg.y_range
        self.w = cfg.loss_weights
        self.alpha, self.gamma = cfg.focal_alpha, cfg.focal_gamma
        self.legacy_inside_test = cfg.legacy_inside_test
        # count_fn(K, device) -> the normaliser of the per-element sums; data-parallel training sets it to the
        # global count / world size (scalablemap.training.distributed.global_count), so W processes give the
        # single-process loss
        self.count_fn = None

    def layer_losses(self, logits: torch.Tensor, points: torch.Tensor, targets: list[dict]) -> dict:
        """Losses of one layer. logits (B, N, C), points (B, N, P, 2) normalised."""
        B, N, C = logits.shape
        P = points.shape[2]
        dev = logits.device
        indices = self.matcher({"pred_logits": logits, "pred_points": points}, targets)
        layer = [layer_targets(t, P) for t in targets]

        b_idx = torch.cat([torch.full_like(src, b) for b, (src, _, _) in enumerate(indices)]).to(dev)
        q_idx = torch.cat([src for src, _, _ in indices]).to(dev)
        K = len(q_idx)
        num_pos = max(K, 1) if self.count_fn is None else self.count_fn(K, dev)

        # classification
        cls_t = torch.zeros_like(logits)
        if K:
            labels = torch.cat([t["labels"][g] for t, (_, g, _) in zip(layer, indices)]).to(dev)
            cls_t[b_idx, q_idx, labels] = 1.0
        loss_cls = sigmoid_focal_loss(logits, cls_t, self.alpha, self.gamma).sum() / num_pos

        if K == 0:
            zero = points.sum() * 0.0
            return {"cls": loss_cls, "pts": zero, "dir": zero, "angle": zero}

        # matched GT order at this density, metres
        tgt = torch.cat([t["orders"][g, o] for t, (_, g, o) in zip(layer, indices)]).to(dev, torch.float32)
        flg = torch.cat([t["order_flags"][g, o] for t, (_, g, o) in zip(layer, indices)]).to(dev)  # (K, P)
        nfull = torch.cat([t["num_flags"][g, o] for t, (_, g, o) in zip(layer, indices)]).to(dev)  # (K,)
        pred = points[b_idx, q_idx].float()  # (K, P, 2) normalised
        pred_m = denormalize(pred, self.x_range, self.y_range)  # (K, P, 2) metres

        # vertex L1 with the dynamic added-vertex target (only when all original vertices are present)
        nsub = flg.sum(-1)
        apply = (nsub == nfull) & (nfull < P)
        dyn = dynamic_targets(tgt, flg, pred_m, apply, self.legacy_inside_test)
        loss_pts = (pred - normalize(dyn, self.x_range, self.y_range)).abs().sum() / num_pos

        # edge direction (metres) against the GT order's edges
        e_hat = pred_m[:, 1:] - pred_m[:, :-1]  # (K, P-1, 2)
        e_gt = tgt[:, 1:] - tgt[:, :-1]
        valid_e = e_gt.norm(dim=-1) > _MIN_EDGE  # (K, P-1)
        loss_dir = ((1 - _cos(e_hat, e_gt)) * valid_e).sum() / num_pos

        # edge-angle consistency (normalised coordinates, kept: OD-24)
        if P >= 3:
            en_hat = pred[:, 1:] - pred[:, :-1]
            tgt_n = normalize(tgt, self.x_range, self.y_range)
            en_gt = tgt_n[:, 1:] - tgt_n[:, :-1]
            valid_a = valid_e[:, 1:] & valid_e[:, :-1]  # (K, P-2)
            diff = _cos(en_hat[:, 1:], en_hat[:, :-1]) - _cos(en_gt[:, 1:], en_gt[:, :-1])
            loss_angle = (diff.abs() * valid_a).sum() / num_pos
        else:
            loss_angle = pred.sum() * 0.0
        return {"cls": loss_cls, "pts": loss_pts, "dir": loss_dir, "angle": loss_angle}

    def drivable_loss(self, drivable_logits: torch.Tensor, drivable: torch.Tensor) -> torch.Tensor:
        """drivable_logits (B, 2, H, W), drivable (B, H, W) long {0, 1} -> mean focal loss."""
        onehot = F.one_hot(drivable.long().clamp(0, 1), 2).permute(0, 3, 1, 2).to(drivable_logits.dtype)  # (B,2,H,W)
        return sigmoid_focal_loss(drivable_logits.float(), onehot.float(), self.alpha, self.gamma).mean()

    def forward(self, outputs: dict, targets: list[dict], drivable: torch.Tensor | None = None):
        layers = list(outputs.get("aux_outputs") or []) + [outputs]
        weights = {"cls": self.w.cls, "pts": self.w.pts, "dir": self.w.dir, "angle": self.w.angle}
        terms: dict[str, torch.Tensor] = {}
        for i, out in enumerate(layers):
            for name, value in self.layer_losses(out["pred_logits"], out["pred_points"], targets).items():
                terms[f"l{i}.{name}"] = torch.nan_to_num(weights[name] * value)
        dl = outputs.get("drivable_logits")
        if dl is not None and drivable is not None:
            terms["drivable"] = torch.nan_to_num(self.w.drivable * self.drivable_loss(dl, drivable.to(dl.device)))
        total = sum(terms.values())
        return total, {k: v.detach() for k, v in terms.items()}


def build_criterion(cfg) -> SetCriterion:
    return SetCriterion(cfg)


__all__ = ["SetCriterion", "build_criterion", "dynamic_targets", "sigmoid_focal_loss"]
