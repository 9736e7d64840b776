"""The map builder: many frames' elements -> one map per area (map frame: x east, y north, metres).

1. Frames come in with their elements in the ego frame and their recorded poses (`scalablemap.maps.frames`).
2. Drives are aligned to each other (`scalablemap.maps.align`), which absorbs most of the pose error.
3. Lines (dividers, boundaries): every frame adds its view and its observations to tiled evidence grids
   (`scalablemap.maps.grid`). A cell belongs to a line where the evidence per view, `ev / view_w` (score x range
   weight over the range-weighted number of frames that had it in view), reaches `min_evidence` and at least
   `min_observations` frames saw a line there. Centre lines are traced tile by tile and stitched across tile
   borders (`scalablemap.maps.extract`): long polylines along the road, duplicates merged by construction.
4. Crossings: observed polygons are clustered by overlap across frames and fused into one rectangle each.
5. Every map element gets `support` (observed / in view: the mean over the element of the frames that observed
   it there over the frames that had it in view), `score` (the fused evidence per view, in [0, 1]),
   `observations` (how many frames saw it), `first_seen` / `last_seen` (their timestamps); elements whose
   support is below `min_support` are dropped (seen too rarely for how often their place was in view).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from scalablemap.maps import extract
from scalablemap.maps.frames import Frame
from scalablemap.maps.grid import (
    CELL,
    LINE_CATEGORIES,
    TILE,
    TileGrid,
    accumulate,
    new_grid,
    range_weight,
    sample_line,
)


@dataclass(frozen=True)
class BuildOptions:
    min_evidence: float = 0.3  # evidence per view for a line cell
    min_observations: int = 2  # frames that saw a line through a cell
    min_support: float = 0.2  # element-level observed / in view
    min_length: float = 2.0  # metres: shorter lines are dropped
    crossing_iou: float = 0.15  # overlap that joins two crossing observations
    associate_distance: float = 1.0  # metres: an observation belongs to an element within this distance
    align: bool = True

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass
class BuiltElement:
    category: str
    points: np.ndarray  # map metres
    closed: bool
    score: float = 0.0
    support: float = 0.0
    frames: set = field(default_factory=set)  # indices of the frames that observed it
    in_view: float = 0.0  # frames that had it in view (mean along a line)


# --- lines ------------------------------------------------------------------------------------------------------
def _close(mask: np.ndarray) -> np.ndarray:
    """Binary closing by one cell (fills pin holes that would become skeleton loops)."""
    p = np.pad(mask, 1)
    h, w = mask.shape
    dil = np.zeros_like(mask)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            dil |= p[1 + di : 1 + di + h, 1 + dj : 1 + dj + w]
    p = np.pad(dil, 1, constant_values=True)
    ero = np.ones_like(mask)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            ero &= p[1 + di : 1 + di + h, 1 + dj : 1 + dj + w]
    return ero


def line_mask(grid: TileGrid, category: str, i0: int, j0: int, n: int, opt: BuildOptions) -> np.ndarray:
    ev = grid.block(f"ev:{category}", i0, j0, n, n)
    obs = grid.block(f"obs:{category}", i0, j0, n, n)
    vw = grid.block("view_w", i0, j0, n, n)
    ratio = ev / np.maximum(vw, 1e-6)
    return _close((ratio >= opt.min_evidence) & (obs >= opt.min_observations))


def tile_lines(grid: TileGrid, category: str, key: tuple[int, int], opt: BuildOptions) -> list[np.ndarray]:
    """The pieces of `category` centre lines inside one tile (the unit of work of the local and Ray builds)."""
    ti, tj = key
    h = extract.HALO
    i0, j0 = ti * TILE - h, tj * TILE - h
    mask = line_mask(grid, category, i0, j0, TILE + 2 * h, opt)
    if not mask.any():
        return []
    return extract.tile_pieces(mask, i0, j0, key)


def lines_from_pieces(pieces: list[np.ndarray], opt: BuildOptions) -> list[np.ndarray]:
    lines = [_simplify(ln) for ln in extract.stitch(pieces)]
    return [ln for ln in lines if LineString(ln).length >= opt.min_length]


def _simplify(line: np.ndarray, tol: float = 0.03) -> np.ndarray:
    closed = np.array_equal(line[0], line[-1])
    out = np.asarray(shapely.simplify(LineString(line), tol).coords, dtype=np.float64)
    if closed and not np.array_equal(out[0], out[-1]):
        out = np.concatenate([out, out[:1]])
    return out


def _cells(points: np.ndarray) -> np.ndarray:
    return np.floor(np.asarray(points) / CELL).astype(np.int64)


def grid_values(grid: TileGrid, layer: str, cells: np.ndarray) -> np.ndarray:
    out = np.zeros(len(cells), np.float32)
    ti, tj = np.floor_divide(cells[:, 0], TILE), np.floor_divide(cells[:, 1], TILE)
    for k in {(int(a), int(b)) for a, b in zip(ti, tj)}:
        t = grid.tiles.get(k)
        if t is None:
            continue
        sel = (ti == k[0]) & (tj == k[1])
        out[sel] = t[layer][cells[sel, 0] - k[0] * TILE, cells[sel, 1] - k[1] * TILE]
    return out


def line_element(grid: TileGrid, category: str, line: np.ndarray) -> BuiltElement:
    c = _cells(sample_line(line, 0.5))
    view = np.maximum(grid_values(grid, "view", c), 1.0)
    vw = np.maximum(grid_values(grid, "view_w", c), 1e-6)
    obs = grid_values(grid, f"obs:{category}", c)
    ev = grid_values(grid, f"ev:{category}", c)
    closed = len(line) >= 4 and np.array_equal(line[0], line[-1])
    score = float(np.clip(ev / vw, 0.0, 1.0).mean())
    support = float(np.clip(obs / view, 0.0, 1.0).mean())
    return BuiltElement(category, line, closed, score, support, set(), float(view.mean()))


# --- crossings --------------------------------------------------------------------------------------------------
def _rect_params(poly: Polygon) -> tuple[np.ndarray, float, float, float] | None:
    r = poly.minimum_rotated_rectangle
    if r.geom_type != "Polygon":
        return None
    p = np.asarray(r.exterior.coords)[:4]
    e1, e2 = p[1] - p[0], p[2] - p[1]
    l1, l2 = np.linalg.norm(e1), np.linalg.norm(e2)
    if min(l1, l2) < 1e-3:
        return None
    axis = e1 if l1 >= l2 else e2
    return p.mean(axis=0), float(np.arctan2(axis[1], axis[0])), max(l1, l2), min(l1, l2)


def _fuse_rects(params: list, weights: np.ndarray) -> np.ndarray:
    w = weights / weights.sum()
    centre = sum(wi * p[0] for wi, p in zip(w, params))
    ang2 = sum(wi * np.exp(2j * p[1]) for wi, p in zip(w, params))
    a = float(np.angle(ang2) / 2)
    length = float(sum(wi * p[2] for wi, p in zip(w, params)))
    width = float(sum(wi * p[3] for wi, p in zip(w, params)))
    u = np.array([np.cos(a), np.sin(a)]) * length / 2
    v = np.array([-np.sin(a), np.cos(a)]) * width / 2
    ring = np.array([centre - u - v, centre + u - v, centre + u + v, centre - u + v, centre - u - v])
    return ring


def _crossing_observations(frames: Sequence[Frame]) -> list[tuple[int, Polygon, float]]:
    out = []
    for fi, f in enumerate(frames):
        for el in f.elements:
            if el.category != "ped_crossing" or len(el.points) < 4:
                continue
            poly = shapely.make_valid(Polygon(f.to_map(el.points)))
            if poly.area < 0.5:
                continue
            w = el.score * float(range_weight(np.array([np.mean(el.points[:, 0])]))[0])
            out.append((fi, poly, w))
    return out


def _clusters(polys: list[Polygon], iou: float) -> list[list[int]]:
    parent = list(range(len(polys)))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    tree = shapely.STRtree(polys)
    for a, b in zip(*tree.query(polys, predicate="intersects")):
        if a < b:
            inter = polys[a].intersection(polys[b]).area
            if inter / max(polys[a].union(polys[b]).area, 1e-9) >= iou:
                parent[find(a)] = find(b)
    groups: dict[int, list[int]] = {}
    for i in range(len(polys)):
        groups.setdefault(find(i), []).append(i)
    return sorted(groups.values(), key=lambda g: g[0])


def crossings(frames: Sequence[Frame], opt: BuildOptions) -> list[BuiltElement]:
    obs = _crossing_observations(frames)
    out = []
    for group in _clusters([o[1] for o in obs], opt.crossing_iou):
        params = [_rect_params(obs[i][1]) for i in group]
        keep = [(i, p) for i, p in zip(group, params) if p is not None]
        if not keep:
            continue
        w = np.array([obs[i][2] for i, _ in keep]) + 1e-6
        ring = _fuse_rects([p for _, p in keep], w)
        centre = ring[:4].mean(axis=0)
        in_view = [fi for fi, f in enumerate(frames) if _in_window(f, centre)]
        seen = {obs[i][0] for i, _ in keep}
        views_w = sum(float(range_weight(frames[fi].to_ego(centre[None])[:, 0])[0]) for fi in in_view)
        best = {}
        for i, _ in keep:
            best[obs[i][0]] = max(best.get(obs[i][0], 0.0), obs[i][2])
        score = float(np.clip(sum(best.values()) / max(views_w, 1e-6), 0.0, 1.0))
        support = min(len(seen) / max(len(in_view), 1), 1.0)
        out.append(BuiltElement("ped_crossing", ring, True, score, support, set(seen), float(len(in_view))))
    return out


def _in_window(frame: Frame, point: np.ndarray, margin: float = 1.0) -> bool:
    from scalablemap.maps.frames import WINDOW_X, WINDOW_Y

    x, y = frame.to_ego(np.asarray(point)[None])[0]
    return WINDOW_X[0] + margin <= x <= WINDOW_X[1] - margin and WINDOW_Y[0] + margin <= y <= WINDOW_Y[1] - margin


# --- association and the whole build ------------------------------------------------------------------------------
def _pieces(line: np.ndarray, length: float = 10.0) -> list[np.ndarray]:
    """A polyline cut into runs of about `length` metres (fast distance queries on long lines)."""
    d = np.r_[0, np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))]
    cuts = np.searchsorted(d, np.arange(length, d[-1], length))
    bounds = [0, *cuts.tolist(), len(line) - 1]
    return [line[a : b + 1] for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def associate(elements: list[BuiltElement], frames: Sequence[Frame], opt: BuildOptions) -> None:
    """Record in each line element the frames with an observation along it (half its points within
    `associate_distance`)."""
    for cat in ("divider", "boundary"):
        els = [e for e in elements if e.category == cat]
        if not els:
            continue
        owner, geoms = [], []
        for k, e in enumerate(els):
            for piece in _pieces(e.points):
                owner.append(k)
                geoms.append(LineString(piece))
        owner = np.asarray(owner)
        tree = shapely.STRtree(geoms)
        for fi, f in enumerate(frames):
            for ob in f.elements:
                if ob.category != cat:
                    continue
                pts = shapely.points(f.to_map(sample_line(ob.points, 1.0)))
                idx, hit = tree.query(pts, predicate="dwithin", distance=opt.associate_distance)
                pairs = np.unique(np.stack([owner[hit], idx], axis=1), axis=0)
                ks, counts = np.unique(pairs[:, 0], return_counts=True)
                for k in ks[counts >= 0.5 * len(pts)]:
                    els[int(k)].frames.add(fi)


def build_elements(frames: Sequence[Frame], opt: BuildOptions, grid: TileGrid | None = None) -> list[BuiltElement]:
    """Frames (already aligned) -> the map's elements, best-supported first within each category."""
    if grid is None:
        grid = new_grid()
        for f in frames:
            accumulate(grid, f)
    out: list[BuiltElement] = []
    for cat in LINE_CATEGORIES:
        pieces = [p for key in sorted(grid.tiles) for p in tile_lines(grid, cat, key, opt)]
        out.extend(line_element(grid, cat, ln) for ln in lines_from_pieces(pieces, opt))
    out.extend(crossings(frames, opt))
    associate(out, frames, opt)
    kept = [e for e in out if e.support >= opt.min_support and e.frames]
    return sorted(kept, key=element_order)


def element_order(e: BuiltElement) -> tuple:
    order = {"divider": 0, "ped_crossing": 1, "boundary": 2}
    p = np.round(e.points.min(axis=0), 2)
    return (order[e.category], float(p[0]), float(p[1]), len(e.points))
