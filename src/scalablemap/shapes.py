"""Clipping to the range and polygon rings (numpy + shapely, torch-free): the one owner of each rule.

Ego frame (x forward, y left, z up, metres). The range is the axis box x_range x y_range, edges included. Used by
the ground-truth extraction (`scalablemap.data.gt`), the training targets (`scalablemap.model.targets`) and the
evaluation (`scalablemap.evaluation.chamfer`); what differs between them on purpose is a parameter:

- `clip_lines(line, x_range, y_range, margin=0.0, merge=True, min_length=0.0)`: the parts of a polyline inside
  the box (grown by `margin`, shrunk when negative). GEOS splits a line where it meets the box edge from the inside
  and at its own crossings; with `merge` the parts that meet end to end (a node of exactly two parts) are joined
  again (the ground truth's rings, the targets, the evaluation), without it every part is its own instance (the
  dividers, the MapTR rule). Parts no longer than `min_length` are dropped (targets: 1 mm slivers).
- `clip_polygon(ring, x_range, y_range)`: a closed ring clipped as a polygon; an invalid ring (self-crossing) is
  repaired with `shapely.make_valid` (every lobe kept) first; a valid ring entirely inside comes back as is.
- `polygon_rings(geoms)`: every ring of the polygons, exteriors clockwise and holes counter-clockwise (the
  nuScenes/MapTR winding, `scalablemap.geometry.orient_ring`).
- `inside_range(points, x_range, y_range)`: the test callers use to keep an element that is entirely inside as
  given (its coordinates untouched; clipping may split a line at its own crossings).
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString, MultiLineString, Polygon, box

from scalablemap.geometry import orient_ring

# The ground truth's margin (metres): crossings are clipped to the range grown by it, road boundaries to the range
# shrunk by it (`scalablemap.data.gt`); `map eval` cuts a built map's windows by the same rule.
GT_MARGIN_M = 0.2


def range_box(x_range, y_range, margin: float = 0.0) -> Polygon:
    """The range as a shapely box, grown by `margin` metres on every side (shrunk when negative)."""
    return box(x_range[0] - margin, y_range[0] - margin, x_range[1] + margin, y_range[1] + margin)


def inside_range(points, x_range, y_range) -> bool:
    """True when every point of (N, 2) lies in the range, edges included."""
    p = np.asarray(points, dtype=np.float64)
    return bool(
        p[:, 0].min() >= x_range[0]
        and p[:, 0].max() <= x_range[1]
        and p[:, 1].min() >= y_range[0]
        and p[:, 1].max() <= y_range[1]
    )


def _flatten(geom) -> list:
    """The non-collection parts of a geometry (or of an iterable of geometries), empty ones dropped."""
    if geom is None:
        return []
    if not hasattr(geom, "geom_type"):
        return [g for item in geom for g in _flatten(item)]
    if geom.is_empty:
        return []
    if hasattr(geom, "geoms"):
        return [g for part in geom.geoms for g in _flatten(part)]
    return [geom]


def line_parts(geom, merge: bool = True, min_length: float = 0.0) -> list[np.ndarray]:
    """The line parts of a clipping result as (V, 2) float64 arrays (points from touches dropped), optionally
    line-merged, each longer than `min_length`."""
    lines = [g for g in _flatten(geom) if g.geom_type in ("LineString", "LinearRing")]
    if merge and len(lines) > 1:
        merged = shapely.line_merge(MultiLineString([g.coords for g in lines]))
        lines = [g for g in _flatten(merged) if g.geom_type == "LineString"]
    return [np.asarray(g.coords, dtype=np.float64)[:, :2] for g in lines if g.length > min_length]


def clip_lines(
    line, x_range, y_range, margin: float = 0.0, merge: bool = True, min_length: float = 0.0
) -> list[np.ndarray]:
    """The parts of a polyline ((N, 2) points or a shapely (Multi)LineString) inside the range box (grown by
    `margin`), as (V, 2) arrays in line order (see the module docstring for `merge` and `min_length`)."""
    geom = line if hasattr(line, "geom_type") else LineString(np.asarray(line, dtype=np.float64))
    return line_parts(geom.intersection(range_box(x_range, y_range, margin)), merge, min_length)


def clip_polygon(ring, x_range, y_range) -> list[Polygon]:
    """A closed ring ((N >= 4, 2), last point = first) clipped to the range as a polygon -> its polygon parts.

    Invalid rings are repaired with `shapely.make_valid` (a self-crossing "bow tie" keeps both lobes). A valid
    ring entirely inside is returned as its polygon without a GEOS overlay (coordinates untouched).
    """
    pts = np.asarray(ring, dtype=np.float64)
    poly = Polygon(pts)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
    if poly.geom_type == "Polygon" and inside_range(pts, x_range, y_range):
        clipped = poly
    else:
        clipped = poly.intersection(range_box(x_range, y_range))
    return [g for g in getattr(clipped, "geoms", [clipped]) if g.geom_type == "Polygon" and not g.is_empty]


def polygon_rings(geoms, min_length: float = 0.0) -> list[np.ndarray]:
    """Every ring of the polygons in `geoms` (a geometry or an iterable of them) as a closed (K, 2) float64 array:
    per polygon its exterior (clockwise), then its holes (counter-clockwise); rings no longer than `min_length`
    are dropped."""
    rings = []
    for poly in _flatten(geoms):
        if poly.geom_type != "Polygon":
            continue
        for ring, clockwise in [(poly.exterior, True)] + [(hole, False) for hole in poly.interiors]:
            if ring.length > min_length:
                rings.append(orient_ring(np.asarray(ring.coords, dtype=np.float64)[:, :2], clockwise))
    return rings


__all__ = ["GT_MARGIN_M", "clip_lines", "clip_polygon", "inside_range", "line_parts", "polygon_rings", "range_box"]
