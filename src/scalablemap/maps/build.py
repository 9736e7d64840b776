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

from scalablemap.geometry import orient_ring
from scalablemap.maps import extract
from scalablemap.maps.frames import Frame
from scalablemap.maps.grid import (
    CELL,
    GRID_CATEGORIES,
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
    min_support: float = 0.25  # element-level observed / in view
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


MIN_VIEW_W = 0.5  # a cell must have been in view (range-weighted) at least this much to hold a line


@dataclass
class Block:
    """One tile's layers with a halo of `extract.HALO` cells: cells [i0, i0 + n) x [j0, j0 + n)."""

    key: tuple[int, int]
    i0: int
    j0: int
    n: int
    layers: dict[str, np.ndarray]


def grid_block(grid: TileGrid, key: tuple[int, int], category: str) -> Block:
    h = extract.HALO
    i0, j0, n = key[0] * TILE - h, key[1] * TILE - h, TILE + 2 * h
    names = ("view", "view_w", f"obs:{category}", f"ev:{category}")
    return Block(key, i0, j0, n, {k: grid.block(k, i0, j0, n, n) for k in names})


@dataclass
class Piece:
    """A centre line inside one tile and its evidence along it: stats = [samples, sum of fused score, sum of
    support, sum of in-view counts] over points every 0.5 m (added up when pieces are stitched)."""

    category: str
    points: np.ndarray
    stats: np.ndarray


def block_pieces(block: Block, category: str, opt: BuildOptions) -> list[Piece]:
    """The pieces of `category` centre lines inside the block's tile (the unit of work of both builds)."""
    L = block.layers
    ev, obs, vw, view = L[f"ev:{category}"], L[f"obs:{category}"], L["view_w"], L["view"]
    ratio = ev / np.maximum(vw, 1e-6)
    mask = _close((ratio >= opt.min_evidence) & (obs >= opt.min_observations) & (vw >= MIN_VIEW_W))
    if not mask.any():
        return []
    out = []
    for pts in extract.tile_pieces(mask, block.i0, block.j0, block.key):
        c = np.floor(sample_line(pts, 0.5) / CELL).astype(np.int64) - [block.i0, block.j0]
        c = np.clip(c, 0, block.n - 1)
        r, v = ratio[c[:, 0], c[:, 1]], np.maximum(view[c[:, 0], c[:, 1]], 1.0)
        sup = obs[c[:, 0], c[:, 1]] / v
        stats = np.array([len(c), np.clip(r, 0, 1).sum(), np.clip(sup, 0, 1).sum(), v.sum()], dtype=np.float64)
        out.append(Piece(category, pts, stats))
    return out


def lines_from_pieces(pieces: list[Piece], opt: BuildOptions) -> list[BuiltElement]:
    """Stitched, simplified lines with their properties (pieces in tile order, as both builds give them)."""
    out = []
    for line, members in extract.stitch_groups([p.points for p in pieces]):
        line = _simplify(line)
        if LineString(line).length < opt.min_length:
            continue
        st = sum(pieces[k].stats for k in members)
        closed = len(line) >= 4 and np.array_equal(line[0], line[-1])
        n = max(st[0], 1.0)
        out.append(BuiltElement(pieces[members[0]].category, line, closed, st[1] / n, st[2] / n, set(), st[3] / n))
    return out


def _simplify(line: np.ndarray, tol: float = 0.03) -> np.ndarray:
    closed = np.array_equal(line[0], line[-1])
    out = np.asarray(shapely.simplify(LineString(line), tol).coords, dtype=np.float64)
    if closed and not np.array_equal(out[0], out[-1]):
        out = np.concatenate([out, out[:1]])
    return out


# --- crossings --------------------------------------------------------------------------------------------------
MAX_CROSSING = (40.0, 10.0)  # metres: a fused crossing longer or wider than this is not one
MIN_CROSSING_AREA = 2.0  # square metres
CROSSING_SHAPE_M = 3.0  # metres: observations this close to a crossing's centre give it its shape


def components(mask: np.ndarray) -> list[np.ndarray]:
    """4-connected components of a boolean mask as (K, 2) arrays of cell indices (scan order)."""
    seen = np.zeros_like(mask, dtype=bool)
    h, w = mask.shape
    out = []
    for i, j in zip(*np.nonzero(mask)):
        if seen[i, j]:
            continue
        stack, comp = [(int(i), int(j))], []
        seen[i, j] = True
        while stack:
            a, b = stack.pop()
            comp.append((a, b))
            for c, d in ((a - 1, b), (a + 1, b), (a, b - 1), (a, b + 1)):
                if 0 <= c < h and 0 <= d < w and mask[c, d] and not seen[c, d]:
                    seen[c, d] = True
                    stack.append((c, d))
        out.append(np.asarray(sorted(comp)))
    return out


def _rectangle(points: np.ndarray) -> np.ndarray | None:
    """The minimum rotated rectangle around cell centres (grown by half a cell), as a closed ring."""
    hull = shapely.MultiPoint(points).convex_hull.buffer(CELL / 2, join_style="mitre")
    r = hull.minimum_rotated_rectangle
    if r.geom_type != "Polygon":
        return None
    ring = np.asarray(r.exterior.coords, dtype=np.float64)
    e = np.linalg.norm(np.diff(ring[:3], axis=0), axis=1)
    if max(e) > MAX_CROSSING[0] or min(e) > MAX_CROSSING[1]:
        return None
    return orient_ring(ring, clockwise=False)


def block_crossings(block: Block, opt: BuildOptions) -> list[Piece]:
    """Fused crossings of the block whose centre lies in its tile: where the evidence per view of crossing
    cover reaches `min_evidence`, one rectangle per connected region."""
    L = block.layers
    ev, obs, vw, view = L["ev:ped_crossing"], L["obs:ped_crossing"], L["view_w"], L["view"]
    ratio = ev / np.maximum(vw, 1e-6)
    mask = (ratio >= opt.min_evidence) & (obs >= opt.min_observations) & (vw >= MIN_VIEW_W)
    h = extract.HALO
    out = []
    for comp in components(mask):
        ci, cj = comp.mean(axis=0)
        if not (h <= ci < h + TILE and h <= cj < h + TILE) or len(comp) * CELL**2 < MIN_CROSSING_AREA:
            continue
        ring = _rectangle((comp + [block.i0, block.j0] + 0.5) * CELL)
        if ring is None:
            continue
        r, v = ratio[comp[:, 0], comp[:, 1]], np.maximum(view[comp[:, 0], comp[:, 1]], 1.0)
        sup = obs[comp[:, 0], comp[:, 1]] / v
        stats = np.array([len(comp), np.clip(r, 0, 1).sum(), np.clip(sup, 0, 1).sum(), v.sum()], dtype=np.float64)
        out.append(Piece("ped_crossing", ring, stats))
    return out


def crossing_elements(pieces: list[Piece]) -> list[BuiltElement]:
    out = []
    for p in pieces:
        n = max(p.stats[0], 1.0)
        out.append(BuiltElement("ped_crossing", p.points, True, p.stats[1] / n, p.stats[2] / n, set(), p.stats[3] / n))
    return out


def _crossing_observations(frames: Sequence[Frame]) -> list[tuple[int, Polygon, float]]:
    """(frame index, polygon in the map frame, score x range weight) of every observed crossing."""
    out = []
    for fi, f in enumerate(frames):
        for el in f.elements:
            if el.category == "ped_crossing" and len(el.points) >= 4:
                poly = shapely.make_valid(Polygon(f.to_map(el.points)))
                if poly.area >= 0.5:
                    w = el.score * float(range_weight(np.array([el.points[:, 0].mean()]))[0])
                    out.append((fi, poly, w))
    return out


def _rect_params(poly) -> tuple[np.ndarray, float, float, float] | None:
    """(centre, angle of the long side, length, width) of a polygon's minimum rotated rectangle."""
    r = poly.minimum_rotated_rectangle
    if r.geom_type != "Polygon":
        return None
    p = np.asarray(r.exterior.coords)[:4]
    e1, e2 = p[1] - p[0], p[2] - p[1]
    l1, l2 = float(np.linalg.norm(e1)), float(np.linalg.norm(e2))
    if min(l1, l2) < 1e-3 or max(l1, l2) > MAX_CROSSING[0] or min(l1, l2) > MAX_CROSSING[1]:
        return None
    axis = e1 if l1 >= l2 else e2
    return p.mean(axis=0), float(np.arctan2(axis[1], axis[0])), max(l1, l2), min(l1, l2)


def _fused_rectangle(params: list, weights: np.ndarray) -> np.ndarray:
    """The weighted mean rectangle (angles averaged on the doubled circle: a rectangle has no direction)."""
    w = weights / weights.sum()
    centre = sum(wi * p[0] for wi, p in zip(w, params))
    a = float(np.angle(sum(wi * np.exp(2j * p[1]) for wi, p in zip(w, params))) / 2)
    length = float(sum(wi * p[2] for wi, p in zip(w, params)))
    width = float(sum(wi * p[3] for wi, p in zip(w, params)))
    u = np.array([np.cos(a), np.sin(a)]) * length / 2
    v = np.array([-np.sin(a), np.cos(a)]) * width / 2
    ring = np.array([centre - u - v, centre + u - v, centre + u + v, centre - u + v, centre - u - v])
    return orient_ring(ring, clockwise=False)


def associate_crossings(elements: list[BuiltElement], frames: Sequence[Frame], opt: BuildOptions) -> None:
    """A frame observed a crossing when one of its crossing polygons holds the crossing's centre or overlaps it
    by `crossing_iou`; the crossing's shape becomes the weighted mean rectangle of those observations whose
    centre lies within `CROSSING_SHAPE_M` of its own (its place comes from the evidence grid)."""
    els = [e for e in elements if e.category == "ped_crossing"]
    obs = _crossing_observations(frames)
    if not els or not obs:
        return
    polys = [Polygon(e.points) for e in els]
    members: list[list[int]] = [[] for _ in els]
    tree = shapely.STRtree(polys)
    for m, (fi, poly, _) in enumerate(obs):
        for k in tree.query(poly, predicate="intersects"):
            inter = polys[k].intersection(poly).area
            if poly.contains(polys[k].centroid) or inter / max(polys[k].union(poly).area, 1e-9) >= opt.crossing_iou:
                els[int(k)].frames.add(fi)
                members[int(k)].append(m)
    for e, poly, ms in zip(els, polys, members):
        c = np.asarray(poly.centroid.coords[0])
        near = [(obs[m][2], p) for m in ms if (p := _rect_params(obs[m][1])) is not None]
        near = [(w, p) for w, p in near if np.linalg.norm(p[0] - c) <= CROSSING_SHAPE_M]
        if near:
            e.points = _fused_rectangle([p for _, p in near], np.array([w for w, _ in near]) + 1e-6)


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
    for cat in LINE_CATEGORIES:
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
    """Frames (already aligned) -> the map's elements (the local build: one grid in this process)."""
    if grid is None:
        grid = new_grid()
        for f in frames:
            accumulate(grid, f)
    pieces = [p for key in sorted(grid.tiles) for p in tile_work(grid, key, opt)]
    return build_elements_from_pieces(frames, pieces, opt)


def tile_work(grid: TileGrid, key: tuple[int, int], opt: BuildOptions) -> list[Piece]:
    """Every piece of one tile, from the local grid."""
    from scalablemap.maps.faults import fault_point

    fault_point("tiles")
    return tile_pieces_of_block({c: grid_block(grid, key, c) for c in GRID_CATEGORIES}, opt)


def tile_pieces_of_block(blocks: dict[str, Block], opt: BuildOptions) -> list[Piece]:
    """One tile's pieces (the unit of work of both builds): line pieces per category, then crossings."""
    out = [p for cat in LINE_CATEGORIES for p in block_pieces(blocks[cat], cat, opt)]
    return out + block_crossings(blocks["ped_crossing"], opt)


def build_elements_from_pieces(frames: Sequence[Frame], pieces: list[Piece], opt: BuildOptions) -> list[BuiltElement]:
    """Pieces in (tile, category, position) order -> stitched lines, crossings, associated, filtered."""
    out: list[BuiltElement] = []
    for cat in LINE_CATEGORIES:
        out.extend(lines_from_pieces([p for p in pieces if p.category == cat], opt))
    out.extend(crossing_elements([p for p in pieces if p.category == "ped_crossing"]))
    associate(out, frames, opt)
    associate_crossings(out, frames, opt)
    kept = [e for e in out if e.support >= opt.min_support and len(e.frames) >= opt.min_observations]
    return sorted(kept, key=element_order)


def element_order(e: BuiltElement) -> tuple:
    order = {"divider": 0, "ped_crossing": 1, "boundary": 2}
    p = np.round(e.points.min(axis=0), 2)
    return (order[e.category], float(p[0]), float(p[1]), len(e.points))
