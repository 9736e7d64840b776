"""Predicted map elements -> a FeatureCollection in the ego frame (our documented GeoJSON profile).

Profile (RFC 7946 syntax, NOT WGS 84): positions are [x, y] in the nuScenes ego frame, metres (x forward,
y left), rounded to `decimals` (3 = millimetres) so identical predictions serialise to identical bytes.
- open elements -> LineString, vertices in the model's order (the element's direction);
- closed elements -> Polygon with one ring, first position repeated last, wound counter-clockwise
  (RFC 7946 exterior rule; in the right-handed x-forward/y-left plane);
- properties: {category, score, query_id}; `id` = rank (0 = best score);
- foreign members: `frame` (EGO_FRAME), `model`, `sample_id`; with an ego pose also `global_frame` and
  `global_features` (the same features in the global frame, [x, y, z] metres).
The service appends a `timing` member last (queue, inference, total ms, ...) unless the request says
`timing=false`; everything before it is byte-identical for identical requests, and with `timing=false` the
whole body is. The same timings are in the `Server-Timing` and `X-Timing` headers.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import orjson

from scalablemap.geometry import EGO_FRAME, ego_to_global

GEOJSON_PROFILE = "scalablemap-ego/1"


def _signed_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]))


def _geometry(points: np.ndarray, closed: bool, decimals: int) -> dict:
    p = np.round(np.asarray(points, dtype=np.float64), decimals) + 0.0  # + 0.0 turns -0.0 into 0.0
    if closed:
        if not np.array_equal(p[0], p[-1]):
            p = np.concatenate([p, p[:1]], axis=0)
        if len(p) >= 4:
            if _signed_area(p[:, :2]) < 0:  # clockwise -> counter-clockwise
                p = p[::-1]
            return {"type": "Polygon", "coordinates": [p.tolist()]}
    return {"type": "LineString", "coordinates": p.tolist()}


def _features(elements: list[dict], decimals: int, transform=None) -> list[dict]:
    feats = []
    for rank, el in enumerate(elements):
        pts = np.asarray(el["points"], dtype=np.float64)
        if transform is not None:
            pts = transform(pts)
        feats.append(
            {
                "type": "Feature",
                "id": rank,
                "geometry": _geometry(pts, bool(el.get("closed", False)), decimals),
                "properties": {
                    "category": el["category"],
                    "score": round(float(el["score"]), 6),
                    "query_id": int(el["query_id"]),
                },
            }
        )
    return feats


def feature_collection(
    elements: list[dict],
    *,
    model_info: dict,
    sample_id: Optional[str] = None,
    ego_pose=None,
    decimals: int = 3,
) -> dict:
    """Build the response document.

    Args:
        elements: post-processed elements {"category", "score", "points" (P, 2) ego metres, "closed",
            "query_id"}, best first.
        model_info: {"preset", "checkpoint_sha256", ...} copied into the `model` member.
        ego_pose: optional `scalablemap.schema.Pose` (ego -> global); adds `global_features`.
    """
    doc = {
        "type": "FeatureCollection",
        "profile": GEOJSON_PROFILE,
        "frame": EGO_FRAME,
        "model": model_info,
        "sample_id": sample_id,
        "features": _features(elements, decimals),
    }
    if ego_pose is not None:
        t, q = ego_pose.translation, ego_pose.rotation
        doc["global_frame"] = {
            "name": "global",
            "description": "the client's global (map) frame, via the request's ego_pose (ego -> global); "
            "positions [x, y, z] metres; ego points lie on the ground (ego z = 0)",
            "units": "metres",
            "ego_pose": {"translation": list(t), "rotation": list(q)},
        }
        doc["global_features"] = _features(elements, decimals, lambda p: ego_to_global(p, t, q))
    return doc


def dumps(doc: dict) -> bytes:
    """Deterministic bytes (orjson, insertion-ordered keys)."""
    return orjson.dumps(doc)


__all__ = ["GEOJSON_PROFILE", "dumps", "feature_collection"]
