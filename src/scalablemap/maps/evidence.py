"""What the new frames observed at a place, for `map diff`: support = frames that saw an element of a category
there / frames that had the place in view (map frame, metres; observations as the frames' labels give them).

A change is only as good as its evidence: a map element can be missing because the model missed it, and a
built line can sit a metre off where the labels agree with the prior. So `map diff` asks the frames themselves
(the label folders the map was built from, or `--labels`) before it calls a place removed, moved or added.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

from scalablemap.maps.frames import Frame

NEAR_M = 1.0  # a frame observed a line piece when half its points lie this close to the frame's observations
CROSSING_NEAR_M = 1.5  # ... a crossing, when one of its crossing polygons comes this close to the centre


class Evidence:
    def __init__(self, frames: Sequence[Frame]):
        self.windows = [Polygon(f.window()) for f in frames]
        self.window_tree = shapely.STRtree(self.windows)
        self.geoms: dict[str, list] = {}
        self.owner: dict[str, list[int]] = {}
        for fi, f in enumerate(frames):
            for el in f.elements:
                pts = f.to_map(el.points)
                g = Polygon(pts) if el.category == "ped_crossing" and len(pts) >= 4 else LineString(pts)
                self.geoms.setdefault(el.category, []).append(shapely.make_valid(g))
                self.owner.setdefault(el.category, []).append(fi)
        self.trees = {c: shapely.STRtree(g) for c, g in self.geoms.items()}

    def in_view(self, point: np.ndarray) -> set[int]:
        return {int(k) for k in self.window_tree.query(Point(point), predicate="intersects")}

    def support(self, points: np.ndarray, category: str) -> tuple[int, int]:
        """(frames that observed `category` along `points`, frames that had their middle in view)."""
        pts = np.asarray(points, dtype=np.float64)
        view = self.in_view(pts[len(pts) // 2])
        tree = self.trees.get(category)
        if not view or tree is None:
            return 0, len(view)
        crossing = category == "ped_crossing"
        probe = Point(pts.mean(axis=0)) if crossing else LineString(pts)
        near = CROSSING_NEAR_M if crossing else NEAR_M
        best: dict[int, np.ndarray] = {}
        P = shapely.points(pts.mean(axis=0)[None] if crossing else pts)
        for k in tree.query(probe, predicate="dwithin", distance=near):
            fi = self.owner[category][int(k)]
            if fi in view:
                d = shapely.distance(P, self.geoms[category][int(k)])
                best[fi] = np.minimum(best[fi], d) if fi in best else d
        observed = sum(1 for d in best.values() if (d <= near).mean() >= 0.5)
        return observed, len(view)
