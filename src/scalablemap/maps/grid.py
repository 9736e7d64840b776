"""Tiled evidence grids in the map frame: memory grows with the area seen, not with the number of frames.

Cell (i, j) covers x in [i * CELL, (i + 1) * CELL), y in [j * CELL, (j + 1) * CELL) of the map frame (x east,
y north, metres). Cells are grouped in square tiles of TILE cells; a tile is allocated when something first
touches it. Layers (float32 per cell):
- `view`: how many frames had the cell inside their window ("in view"; each frame's label file records it);
- `view_w`: the same, each frame weighted by `range_weight` of the cell's distance ahead / behind the ego;
- `obs:<category>`: how many frames observed an element of that category through the cell;
- `ev:<category>`: the frames' evidence, score x range weight (the largest of the frame's elements there).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from scalablemap.geometry import CLASSES, LINE_CLASSES

CELL = 0.25  # metres
TILE = 256  # cells per tile side (64 m)
SPLAT_RADIUS = 0.5  # metres: an observed line marks the cells within this distance
SAMPLE_STEP = 0.1  # metres between the points at which an observed line is sampled
LINE_CATEGORIES = LINE_CLASSES  # the classes grown into centre lines
GRID_CATEGORIES = CLASSES  # every class marks the cells it covers (crossings their area)
QUANTUM = 1.0 / 1024  # weights are multiples of this: float32 sums are then exact in any order (< 16384 frames
# per cell), so a build split by tile (Ray) adds up to the same grid as the local one


def range_weight(x_ego: np.ndarray) -> np.ndarray:
    """How much an observation `x_ego` metres ahead (or behind) counts: 1 up to 15 m, falling linearly to 0.3 at
    60 m (the model's far predictions are the least accurate)."""
    ax = np.abs(np.asarray(x_ego, dtype=np.float64))
    return np.clip(1.0 - 0.7 * (ax - 15.0) / 45.0, 0.3, 1.0)


def quantize(w: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(w, dtype=np.float64) / QUANTUM) * QUANTUM


def _disc_offsets(radius: float) -> np.ndarray:
    r = int(math.ceil(radius / CELL))
    di, dj = np.mgrid[-r : r + 1, -r : r + 1]
    keep = (di * CELL) ** 2 + (dj * CELL) ** 2 <= radius**2 + 1e-9
    return np.stack([di[keep], dj[keep]], axis=1)


_DISC = _disc_offsets(SPLAT_RADIUS)


def sample_line(points: np.ndarray, step: float = SAMPLE_STEP) -> np.ndarray:
    """Points every `step` metres (or closer) along a polyline, its vertices included."""
    p = np.asarray(points, dtype=np.float64)
    seg = np.diff(p, axis=0)
    n = np.maximum(np.ceil(np.linalg.norm(seg, axis=1) / step).astype(np.int64), 1)
    idx = np.repeat(np.arange(len(seg)), n)
    frac = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    out = p[idx] + seg[idx] * (frac / n[idx])[:, None]
    return np.concatenate([out, p[-1:]], axis=0)


class TileGrid:
    """Sparse float32 layers over the map frame, allocated tile by tile."""

    def __init__(self, layers: Iterable[str]):
        self.layers = tuple(layers)
        self.tiles: dict[tuple[int, int], dict[str, np.ndarray]] = {}

    def _tile(self, key: tuple[int, int]) -> dict[str, np.ndarray]:
        t = self.tiles.get(key)
        if t is None:
            t = {name: np.zeros((TILE, TILE), np.float32) for name in self.layers}
            self.tiles[key] = t
        return t

    def add(self, layer: str, cells: np.ndarray, values) -> None:
        """Add `values` (scalar or per cell) at integer `cells` (K, 2) = (i, j)."""
        if len(cells) == 0:
            return
        vals = np.broadcast_to(np.asarray(values, dtype=np.float32), (len(cells),))
        ti, tj = np.floor_divide(cells[:, 0], TILE), np.floor_divide(cells[:, 1], TILE)
        keys = ti * 1_000_003 + tj
        order = np.argsort(keys, kind="stable")
        keys, starts = np.unique(keys[order], return_index=True)
        bounds = list(starts[1:]) + [len(order)]
        for a, b in zip(starts, bounds):
            idx = order[a:b]
            key = (int(ti[idx[0]]), int(tj[idx[0]]))
            arr = self._tile(key)[layer]
            np.add.at(arr, (cells[idx, 0] - key[0] * TILE, cells[idx, 1] - key[1] * TILE), vals[idx])

    def block(self, layer: str, i0: int, j0: int, h: int, w: int) -> np.ndarray:
        """The (h, w) array of `layer` for cells [i0, i0 + h) x [j0, j0 + w) (zeros where no tile exists)."""
        out = np.zeros((h, w), np.float32)
        for ti in range(i0 // TILE, (i0 + h - 1) // TILE + 1):
            for tj in range(j0 // TILE, (j0 + w - 1) // TILE + 1):
                t = self.tiles.get((ti, tj))
                if t is None:
                    continue
                a0, a1 = max(i0, ti * TILE), min(i0 + h, (ti + 1) * TILE)
                b0, b1 = max(j0, tj * TILE), min(j0 + w, (tj + 1) * TILE)
                out[a0 - i0 : a1 - i0, b0 - j0 : b1 - j0] = t[layer][
                    a0 - ti * TILE : a1 - ti * TILE, b0 - tj * TILE : b1 - tj * TILE
                ]
        return out

    def nbytes(self) -> int:
        return sum(a.nbytes for t in self.tiles.values() for a in t.values())


def new_grid() -> TileGrid:
    names = ["view", "view_w"] + [f"{k}:{c}" for c in GRID_CATEGORIES for k in ("obs", "ev")]
    return TileGrid(names)


def window_cells(frame) -> tuple[np.ndarray, np.ndarray]:
    """The cells whose centres lie in the frame's window, and their ego x (for the range weight)."""
    ring = frame.window()
    lo = np.floor(ring.min(axis=0) / CELL).astype(int)
    hi = np.ceil(ring.max(axis=0) / CELL).astype(int)
    ii, jj = np.mgrid[lo[0] : hi[0] + 1, lo[1] : hi[1] + 1]
    cells = np.stack([ii.ravel(), jj.ravel()], axis=1)
    ego = frame.to_ego((cells + 0.5) * CELL)
    (x0, x1), (y0, y1) = frame.window_x, frame.window_y
    inside = (ego[:, 0] >= x0) & (ego[:, 0] <= x1) & (ego[:, 1] >= y0) & (ego[:, 1] <= y1)
    return cells[inside], ego[inside, 0]


def frame_line_cells(frame, category: str) -> tuple[np.ndarray, np.ndarray]:
    """The cells the frame's elements of `category` mark, each with the frame's largest evidence there."""
    cells, weights = [], []
    for el in frame.elements:
        if el.category != category:
            continue
        pts = sample_line(el.points)
        w = el.score * range_weight(pts[:, 0])
        c = np.floor(frame.to_map(pts) / CELL).astype(np.int64)
        cells.append((c[:, None, :] + _DISC[None, :, :]).reshape(-1, 2))
        weights.append(np.repeat(w, len(_DISC)))
    if not cells:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    return _largest_per_cell(np.concatenate(cells), np.concatenate(weights))


def _largest_per_cell(c: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each cell once, with its largest weight."""
    keys = (c[:, 0] << 32) + (c[:, 1] & 0xFFFFFFFF)
    order = np.lexsort((-w, keys))  # by cell, largest evidence first
    keys = keys[order]
    first = order[np.r_[True, keys[1:] != keys[:-1]]]
    return c[first], w[first]


def frame_area_cells(frame, category: str = "ped_crossing") -> tuple[np.ndarray, np.ndarray]:
    """The cells whose centres lie inside the frame's closed elements of `category`, with its largest evidence."""
    import shapely
    from shapely.geometry import Polygon

    cells, weights = [], []
    for el in frame.elements:
        if el.category != category or len(el.points) < 4:
            continue
        ring = frame.to_map(el.points)
        poly = shapely.make_valid(Polygon(ring))
        lo = np.floor(ring.min(axis=0) / CELL).astype(np.int64)
        hi = np.floor(ring.max(axis=0) / CELL).astype(np.int64)
        ii, jj = np.mgrid[lo[0] : hi[0] + 1, lo[1] : hi[1] + 1]
        c = np.stack([ii.ravel(), jj.ravel()], axis=1)
        inside = shapely.contains_xy(poly, (c[:, 0] + 0.5) * CELL, (c[:, 1] + 0.5) * CELL)
        if inside.any():
            cells.append(c[inside])
            w = el.score * float(range_weight(np.array([el.points[:, 0].mean()]))[0])
            weights.append(np.full(int(inside.sum()), w))
    if not cells:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    return _largest_per_cell(np.concatenate(cells), np.concatenate(weights))


def frame_cells(frame, category: str) -> tuple[np.ndarray, np.ndarray]:
    return frame_area_cells(frame, category) if category == "ped_crossing" else frame_line_cells(frame, category)


def accumulate(grid: TileGrid, frame) -> None:
    """Add one frame's view and observations to the grid."""
    cells, x_ego = window_cells(frame)
    grid.add("view", cells, 1.0)
    grid.add("view_w", cells, quantize(range_weight(x_ego)))
    for cat in GRID_CATEGORIES:
        c, w = frame_cells(frame, cat)
        grid.add(f"obs:{cat}", c, 1.0)
        grid.add(f"ev:{cat}", c, quantize(w))
