"""Post-processing: final-layer logits and points -> scored map elements in ego metres (OD-26, OD-27).

Top-k over the N x C flattened sigmoid scores (one query may appear with two labels, OD-26, kept; the
`query_id` lets a caller de-duplicate), a score threshold, de-normalisation to metres. Elements of the closed
categories (pedestrian crossings) get an explicitly closed ring (last point == first point); open polylines
(dividers, boundaries) keep every point as decoded, even when their ends lie close together (OD-37).
"""

from __future__ import annotations

import torch
from torch import nn

from scalablemap.model.coords import denormalize


def decayed_threshold(scores: torch.Tensor, threshold: float) -> float:
    """Official threshold decay (OD-27, parity evaluation only): multiply by 0.9 until some score passes;
    below 0.01 keep everything (returns -inf)."""
    thr = threshold
    while thr >= 0.01:
        if bool((scores > thr).any()):
            return thr
        thr *= 0.9
    return float("-inf")


class PostProcess(nn.Module):
    """PostProcess(cfg)(outputs, score_threshold=None, max_elements=None, decay=False) -> per sample list of
    {"category", "score", "points" (P, 2) float64 metres, "closed", "query_id"}, sorted by score descending.

    closed: True exactly for the classes in `closed_classes` (ped crossings), whose last point is set to the
    first; every other element is an open polyline with its points as decoded.
    """

    def __init__(self, cfg, closed_classes: tuple[str, ...] = ("ped_crossing",)):
        super().__init__()
        self.classes = tuple(cfg.classes)
        self.x_range, self.y_range = cfg.x_range, cfg.y_range
        self.score_threshold = cfg.score_threshold
        self.max_dets = cfg.max_dets
        self.closed_classes = set(closed_classes)

    @torch.no_grad()
    def forward(
        self,
        outputs: dict,
        score_threshold: float | None = None,
        max_elements: int | None = None,
        decay: bool = False,
        dedupe: bool = False,
    ) -> list[list[dict]]:
        """dedupe=True keeps only the best label of each query (the top-k still runs over N x C first)."""
        logits, points = outputs["pred_logits"], outputs["pred_points"]  # (B, N, C), (B, N, P, 2)
        B, N, C = logits.shape
        thr0 = self.score_threshold if score_threshold is None else float(score_threshold)
        k = min(self.max_dets if max_elements is None else int(max_elements), N * C)
        scores_all = logits.detach().float().sigmoid().flatten(1).cpu()  # (B, N*C)
        pts_m = denormalize(points.detach().float(), self.x_range, self.y_range).cpu().double().numpy()
        results = []
        for b in range(B):
            # stable descending sort: ties keep the lower flat index (deterministic)
            scores, order = torch.sort(scores_all[b], descending=True, stable=True)
            scores, order = scores[:k], order[:k]
            thr = decayed_threshold(scores, thr0) if decay else thr0
            elems, seen = [], set()
            for s, idx in zip(scores.tolist(), order.tolist()):
                if not s > thr:
                    continue
                q, c = divmod(idx, C)
                if dedupe and q in seen:
                    continue
                seen.add(q)
                p = pts_m[b, q].copy()  # (P, 2)
                category = self.classes[c]
                closed = category in self.closed_classes
                if closed:
                    p[-1] = p[0]
                elems.append(
                    {"category": category, "score": float(s), "points": p, "closed": bool(closed), "query_id": int(q)}
                )
            results.append(elems)
        return results


def build_postprocess(cfg) -> PostProcess:
    return PostProcess(cfg)


__all__ = ["PostProcess", "build_postprocess", "decayed_threshold"]
