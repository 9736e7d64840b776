"""Post-processing: final-layer logits and points -> scored map elements in ego metres (OD-26, OD-27).

Two modes (`MODES`):
- "per_query" (the default: /v1/predict, OIP v2, both labelers): each decoder query once, with its best
  category and that category's sigmoid score; the queries sorted by it, then the score threshold and the cap.
- "topk" (the MapTR evaluation protocol, `scalablemap eval`'s default): the top k over the N x C flattened
  sigmoid scores, so one query may appear with two labels (OD-26). It hedges for mAP: the second label of an
  uncertain query scores as a separate, lower-ranked detection. A user, a labeler or the map builder would read
  it as two elements, which is why the service does not answer with it.
Every element carries `class_scores` ({category: sigmoid score}, every class of the config, its order), a
score threshold, de-normalisation to metres. Elements of the closed categories (pedestrian crossings) get an
explicitly closed ring (last point == first point); open polylines (dividers, boundaries) keep every point as
decoded, even when their ends lie close together (OD-37).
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


MODES = ("per_query", "topk")


class PostProcess(nn.Module):
    """PostProcess(cfg)(outputs, score_threshold=None, max_elements=None, decay=False, mode="per_query") -> per
    sample list of {"category", "score", "points" (P, 2) float64 metres, "closed", "query_id", "class_scores"},
    sorted by score descending.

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
        mode: str = "per_query",
    ) -> list[list[dict]]:
        """mode: "per_query" (each query once, its best category) or "topk" (over query x class, MapTR)."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        logits, points = outputs["pred_logits"], outputs["pred_points"]  # (B, N, C), (B, N, P, 2)
        B, N, C = logits.shape
        thr0 = self.score_threshold if score_threshold is None else float(score_threshold)
        cap = self.max_dets if max_elements is None else int(max_elements)
        probs = logits.detach().float().sigmoid().cpu()  # (B, N, C)
        if mode == "per_query":
            flat, cls = probs.max(dim=-1)  # the first class among equal bests
            flat_index = torch.arange(N).unsqueeze(0) * C + cls  # (B, N) -> index into the N x C scores
            k = min(cap, N)
        else:
            flat, flat_index, k = probs.flatten(1), torch.arange(N * C).expand(B, -1), min(cap, N * C)
        pts_m = denormalize(points.detach().float(), self.x_range, self.y_range).cpu().double().numpy()
        class_scores = probs.double().numpy()
        results = []
        for b in range(B):
            # stable descending sort: ties keep the lower query (and class) index (deterministic)
            scores, order = torch.sort(flat[b], descending=True, stable=True)
            scores, idx = scores[:k], flat_index[b][order[:k]]
            thr = decayed_threshold(scores, thr0) if decay else thr0
            results.append(
                [
                    self._element(s, i, C, pts_m[b], class_scores[b])
                    for s, i in zip(scores.tolist(), idx.tolist())
                    if s > thr
                ]
            )
        return results

    def _element(self, score: float, flat_index: int, C: int, pts_m, class_scores) -> dict:
        q, c = divmod(flat_index, C)
        p = pts_m[q].copy()  # (P, 2)
        category = self.classes[c]
        closed = category in self.closed_classes
        if closed:
            p[-1] = p[0]
        return {
            "category": category,
            "score": float(score),
            "points": p,
            "closed": bool(closed),
            "query_id": int(q),
            "class_scores": {name: float(v) for name, v in zip(self.classes, class_scores[q])},
        }


def build_postprocess(cfg) -> PostProcess:
    return PostProcess(cfg)


__all__ = ["MODES", "PostProcess", "build_postprocess", "decayed_threshold"]
