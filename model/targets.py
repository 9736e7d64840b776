"""Training targets: clip GT vectors to the range, HSMR them, build the permutation-equivalent orders.

`build_targets(vectors, cfg)` returns, for G instances, F = cfg.num_points and S = 2 (F - 1) orders:
    labels      (G,)        long    class index in cfg.classes
    points      (G, F, 2)   float32 metres (ego frame), HSMR (or uniform when cfg.use_hsmr is False)
    flags       (G, F)      bool    True = original (RDP-kept) vertex, False = added vertex
    closed      (G,)        bool
    orders      (G, S, F, 2) float32 metres; padded orders hold hsmr.ORDER_PAD
    order_mask  (G, S)      bool    valid orders
    order_flags (G, S, F)   bool    flags of each order
Per-layer supervision sub-indexes the F points (`layer_indices`, `layer_targets`).
"""

from __future__ import annotations

import numpy as np
import torch

from scalablemap import shapes
from scalablemap.model import hsmr
from scalablemap.model.coords import denormalize, normalize

_MIN_LENGTH = 1e-3  # metres; shorter clipped parts are dropped


# ------------------------------------------------------------------ clipping


def _element_fields(v):
    """(category or label, points, closed) of a dict or a schema.VectorElement."""
    if isinstance(v, dict):
        cat = v.get("category", v.get("label"))
        return cat, v["points"], bool(v.get("closed", False))
    return v.category, v.points, bool(getattr(v, "closed", False))


def clip_element(points, closed: bool, polygon: bool, x_range, y_range) -> list[tuple[np.ndarray, bool]]:
    """Clip one element to the range box. Returns a list of (points (N, 2), closed).

    - polygon (ped crossings, closed): the polygon is intersected with the box (`scalablemap.shapes.clip_polygon`:
      a self-crossing ring is repaired first, every lobe kept); every resulting ring (exteriors clockwise, holes
      counter-clockwise, the nuScenes/MapTR winding) is one closed instance;
    - otherwise (dividers, boundaries, incl. closed boundary rings) the polyline is clipped as a line; every part
      is its own instance (a ring that stays fully inside stays closed).
    """
    p = hsmr.dedupe_consecutive(points)
    if len(p) < 2:
        return []
    if polygon and hsmr.is_closed(p) and len(p) >= 4:
        rings = shapes.polygon_rings(shapes.clip_polygon(p, x_range, y_range), min_length=_MIN_LENGTH)
        return [(ring, True) for ring in rings]  # exteriors clockwise, holes counter-clockwise
    if shapes.inside_range(p, x_range, y_range):
        return [(p, hsmr.is_closed(p) and len(p) >= 4)] if hsmr.polyline_length(p) > _MIN_LENGTH else []
    parts = shapes.clip_lines(p, x_range, y_range, min_length=_MIN_LENGTH)
    return [(q, hsmr.is_closed(q)) for q in parts]


def clip_vectors(vectors, x_range, y_range, classes) -> list[tuple[int, np.ndarray, bool]]:
    """Clip a list of GT vectors. Returns (label, points (N, 2) metres, closed) per instance."""
    out = []
    for v in vectors:
        cat, pts, closed = _element_fields(v)
        if isinstance(cat, str):
            if cat not in classes:
                raise ValueError(f"unknown category {cat!r}; expected one of {list(classes)}")
            label = classes.index(cat)
        else:
            label = int(cat)
        polygon = classes[label] == "ped_crossing"
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        if closed and not hsmr.is_closed(pts):
            pts = np.concatenate([pts, pts[:1]], axis=0)
        for q, c in clip_element(pts, closed, polygon, x_range, y_range):
            out.append((label, q, c))
    return out


# ------------------------------------------------------------------ targets


def build_targets(vectors, cfg) -> dict:
    """GT vectors (dicts or VectorElement, ego metres) -> target tensors (see the module docstring)."""
    F = cfg.num_points
    S = hsmr.num_orders_for(F)
    labels, points, flags, closed, orders, order_flags, order_mask = [], [], [], [], [], [], []
    for label, pts, is_closed in clip_vectors(vectors, cfg.x_range, cfg.y_range, cfg.classes):
        if cfg.use_hsmr:
            q, f, c = hsmr.hsmr_points(pts, F, cfg.rdp_eps)
        else:
            q, f, c = hsmr.uniform_points(pts, F)
        c = c or is_closed
        q[:, 0] = np.clip(q[:, 0], *cfg.x_range)
        q[:, 1] = np.clip(q[:, 1], *cfg.y_range)
        o, of, om = hsmr.permutation_orders(q, f, c, S)
        labels.append(label)
        points.append(q)
        flags.append(f)
        closed.append(c)
        orders.append(o)
        order_flags.append(of)
        order_mask.append(om)
    G = len(labels)
    if G == 0:
        return {
            "labels": torch.zeros(0, dtype=torch.long),
            "points": torch.zeros(0, F, 2),
            "flags": torch.zeros(0, F, dtype=torch.bool),
            "closed": torch.zeros(0, dtype=torch.bool),
            "orders": torch.zeros(0, S, F, 2),
            "order_mask": torch.zeros(0, S, dtype=torch.bool),
            "order_flags": torch.zeros(0, S, F, dtype=torch.bool),
        }
    return {
        "labels": torch.tensor(labels, dtype=torch.long),
        "points": torch.from_numpy(np.stack(points)).float(),
        "flags": torch.from_numpy(np.stack(flags)),
        "closed": torch.tensor(closed, dtype=torch.bool),
        "orders": torch.from_numpy(np.stack(orders)).float(),
        "order_mask": torch.from_numpy(np.stack(order_mask)),
        "order_flags": torch.from_numpy(np.stack(order_flags)),
    }


def layer_indices(num_layer_points: int, num_points: int) -> torch.Tensor:
    """Indices of the F GT points that supervise a layer with P points (OD-21): stride (F - 1)/(P - 1).

    P = 3 of 17 -> 0, 8, 16; 5 -> 0, 4, 8, 12, 16; 9 -> 0, 2, ..., 16. Non-integer strides round.
    """
    P, F = num_layer_points, num_points
    if P < 2 or P > F:
        raise ValueError(f"layer point count {P} must be in [2, {F}]")
    if (F - 1) % (P - 1) == 0:
        return torch.arange(0, F, (F - 1) // (P - 1))
    return torch.round(torch.linspace(0, F - 1, P)).long()


def layer_targets(targets: dict, num_layer_points: int) -> dict:
    """Sub-index one sample's targets to a layer density P. Adds `num_flags` (G, S): flagged count at full F."""
    F = targets["points"].shape[1]
    idx = layer_indices(num_layer_points, F).to(targets["points"].device)
    return {
        "labels": targets["labels"],
        "closed": targets["closed"],
        "orders": targets["orders"][:, :, idx],  # (G, S, P, 2)
        "order_mask": targets["order_mask"],  # (G, S)
        "order_flags": targets["order_flags"][:, :, idx],  # (G, S, P)
        "num_flags": targets["order_flags"].sum(-1),  # (G, S)
    }


__all__ = [
    "build_targets",
    "clip_element",
    "clip_vectors",
    "denormalize",
    "layer_indices",
    "layer_targets",
    "normalize",
]
