"""MapTR / ScalableMap ground-truth rules, applied to geometry already in the ego frame (shapely, torch-free).

Ego frame: x forward, y left, z up, metres, origin at the rear axle on the ground. The patch is the axis box
x_range x y_range. Rules (OD-15 in docs/official-differences.md, in our frame):
- divider: lines clipped to the patch; every part of a multi-line is an instance; direction as given.
- ped_crossing: union of the clipped polygons; exteriors clockwise, holes counter-clockwise; rings intersected
  with the patch enlarged by 0.2 m (so they stay closed, first point repeated); linemerge; split.
- boundary: union of the road area clipped to the patch; same winding; rings intersected with the patch shrunk
  by 0.2 m (the straight cuts along the patch edge vanish, so road edges are open polylines); linemerge; split.
Both the synthetic generator and the nuScenes converter call `extract_vectors`.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import shapely
from shapely.ops import unary_union

from scalablemap.geometry import cell_centres
from scalablemap.shapes import GT_MARGIN_M, clip_lines, polygon_rings, range_box

MARGIN = GT_MARGIN_M  # the one value lives in scalablemap.shapes


def _rings_to_vectors(rings, x_range, y_range, margin: float, category: str) -> list[dict]:
    out = []
    for ring in rings:
        for line in clip_lines(ring, x_range, y_range, margin=margin):
            pts = [(float(x), float(y)) for x, y in line]
            closed = len(pts) >= 4 and np.allclose(pts[0], pts[-1])
            if closed:
                pts[-1] = pts[0]
            out.append({"category": category, "points": pts, "closed": bool(closed)})
    return out


def extract_vectors(
    dividers: Iterable,
    crossings: Iterable,
    road_polygons: Iterable,
    x_range=(-60.0, 60.0),
    y_range=(-15.0, 15.0),
) -> list[dict]:
    """Ego-frame geometry -> GT vectors [{"category", "points", "closed"}], ordered dividers, crossings, boundaries.

    Args:
        dividers: LineStrings / MultiLineStrings (road dividers first, then lane dividers).
        crossings: Polygons of pedestrian crossings.
        road_polygons: Polygons whose union is the road area (road segments and lanes).
    """
    patch = range_box(x_range, y_range)
    out: list[dict] = []
    for line in dividers:
        if line is None or line.is_empty:
            continue
        for part in clip_lines(line, x_range, y_range, merge=False):  # every part its own instance
            out.append({"category": "divider", "points": [(float(x), float(y)) for x, y in part], "closed": False})
    polys = [p.intersection(patch) for p in crossings if p is not None and not p.is_empty]
    polys = [p for p in polys if not p.is_empty and p.is_valid]
    if polys:
        out.extend(_rings_to_vectors(polygon_rings(unary_union(polys)), x_range, y_range, MARGIN, "ped_crossing"))
    roads = [p.intersection(patch) for p in road_polygons if p is not None and not p.is_empty]
    roads = [p for p in roads if not p.is_empty and p.is_valid]
    if roads:
        out.extend(_rings_to_vectors(polygon_rings(unary_union(roads)), x_range, y_range, -MARGIN, "boundary"))
    return out


def rasterize_polygons_png(polygons: Iterable, x_range, y_range, resolution: float = 0.15) -> np.ndarray:
    """Fill ego-frame polygons into a drivable PNG array (uint8 0/255, row 0 at x = x1, column 0 at y = y1).

    A pixel is drivable iff its centre lies strictly inside the union of the polygons (holes excluded); the
    image covers exactly x_range x y_range at `resolution` metres per pixel.
    """
    rows = int(round((x_range[1] - x_range[0]) / resolution))
    cols = int(round((y_range[1] - y_range[0]) / resolution))
    geoms = [p for p in polygons if p is not None and not p.is_empty]
    if not geoms:
        return np.zeros((rows, cols), np.uint8)
    area = unary_union(geoms)
    shapely.prepare(area)
    xs = cell_centres(rows, x_range[0], x_range[1], descending=True)  # row 0 at the front
    ys = cell_centres(cols, y_range[0], y_range[1], descending=True)  # column 0 at the left
    X, Y = np.meshgrid(xs, ys, indexing="ij")  # (rows, cols)
    inside = shapely.contains_xy(area, X.ravel(), Y.ravel()).reshape(rows, cols)
    return np.where(inside, 255, 0).astype(np.uint8)


__all__ = ["MARGIN", "extract_vectors", "rasterize_polygons_png"]
