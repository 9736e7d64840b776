"""Polylines from a thresholded evidence mask: thinning, tracing, smoothing, per-tile pieces, stitching.

Everything is in the map frame (x east, y north, metres). A tile's mask is computed over the tile plus a halo of
`HALO` cells from its neighbours, so the centre lines near a tile border are the same whichever tile traces them;
each tile keeps the parts of its lines inside its own square, and `stitch` joins the pieces of all tiles at
their shared end points. The local and the Ray build run these same functions, so they give the same map.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString, box

from scalablemap.maps.grid import CELL, TILE

HALO = 64  # cells (16 m): more than half the longest crossing, and far more than thinning reaches
SMOOTH = 9  # cells in the moving average along a traced line
MIN_PIECE = 0.5  # metres: shorter tile pieces are dropped
_NB = [(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)]  # P2..P9 clockwise from north


def _neighbours(img: np.ndarray) -> list[np.ndarray]:
    p = np.pad(img, 1)
    h, w = img.shape
    return [p[1 + di : 1 + di + h, 1 + dj : 1 + dj + w] for di, dj in _NB]


def thin(mask: np.ndarray) -> np.ndarray:
    """Zhang-Suen thinning of a boolean mask to one-cell-wide centre lines."""
    img = mask.astype(np.uint8).copy()
    while True:
        changed = False
        for step in (0, 1):
            n = _neighbours(img)
            b = sum(n)
            a = sum(((n[k] == 0) & (n[(k + 1) % 8] == 1)).astype(np.uint8) for k in range(8))
            p2, p4, p6, p8 = n[0], n[2], n[4], n[6]
            if step == 0:
                c = (p2 * p4 * p6 == 0) & (p4 * p6 * p8 == 0)
            else:
                c = (p2 * p4 * p8 == 0) & (p2 * p6 * p8 == 0)
            kill = (img == 1) & (b >= 2) & (b <= 6) & (a == 1) & c
            if kill.any():
                img[kill] = 0
                changed = True
        if not changed:
            return img.astype(bool)


def _m_neighbours(on: set, p: tuple[int, int]) -> list[tuple[int, int]]:
    """m-adjacency: 4-neighbours, and diagonal ones only where no shared 4-neighbour is on."""
    i, j = p
    out = [q for q in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)) if q in on]
    for di, dj in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
        q = (i + di, j + dj)
        if q in on and (i + di, j) not in on and (i, j + dj) not in on:
            out.append(q)
    return out


def _walk(nbrs, nodes, start, first, used: set) -> list:
    chain, prev, cur = [start], start, first
    used.add(frozenset((start, first)))
    while True:
        chain.append(cur)
        if cur in nodes or cur == start:
            return chain
        nxt = [q for q in nbrs[cur] if q != prev and frozenset((cur, q)) not in used]
        if not nxt:
            return chain
        used.add(frozenset((cur, nxt[0])))
        prev, cur = cur, nxt[0]


def trace(skeleton: np.ndarray) -> list[np.ndarray]:
    """The chains of a one-cell-wide skeleton as (K, 2) arrays of cell indices, split at junctions and ends;
    a closed loop repeats its first cell at the end."""
    on = set(zip(*(a.tolist() for a in np.nonzero(skeleton))))
    nbrs = {p: _m_neighbours(on, p) for p in on}
    nodes = {p for p, q in nbrs.items() if len(q) != 2}
    used: set = set()
    chains = []
    for start in sorted(nodes):
        for first in nbrs[start]:
            if frozenset((start, first)) not in used:
                chains.append(_walk(nbrs, nodes, start, first, used))
    done = {p for ch in chains for p in ch}
    for start in sorted(on - nodes - done):  # loops without a junction or an end
        if start in done or not nbrs[start]:
            continue
        chain = _walk(nbrs, set(), start, nbrs[start][0], used)
        done.update(chain)
        chains.append(chain)
    return [np.asarray(c, dtype=np.float64) for c in chains if len(c) >= 2]


def smooth(points: np.ndarray, k: int = SMOOTH) -> np.ndarray:
    """Moving average over `k` points (ends held; a closed chain wraps)."""
    n = len(points)
    if n < 3 or k < 2:
        return points
    closed = np.array_equal(points[0], points[-1])
    h = min(k // 2, (n - 1) // 2)
    if closed:
        core = points[:-1]
        ext = np.concatenate([core[-h:], core, core[:h]])
        kern = np.ones(2 * h + 1) / (2 * h + 1)
        out = np.stack([np.convolve(ext[:, d], kern, mode="valid") for d in range(2)], axis=1)
        return np.concatenate([out, out[:1]])
    out = points.copy()
    for i in range(1, n - 1):
        r = min(h, i, n - 1 - i)
        out[i] = points[i - r : i + r + 1].mean(axis=0)
    return out


def tile_pieces(mask: np.ndarray, i0: int, j0: int, core: tuple[int, int]) -> list[np.ndarray]:
    """Centre lines of a halo'd block (`mask` covers cells [i0, ...) x [j0, ...)), in map metres, clipped to the
    core tile `core` = (ti, tj)."""
    chains = trace(thin(mask))
    ti, tj = core
    square = box(ti * TILE * CELL, tj * TILE * CELL, (ti + 1) * TILE * CELL, (tj + 1) * TILE * CELL)
    out = []
    for ch in chains:
        pts = smooth((ch + [i0, j0] + 0.5) * CELL)
        if len(pts) < 2:
            continue
        line = LineString(pts)
        if not line.intersects(square):
            continue
        part = line.intersection(square)
        for g in getattr(part, "geoms", [part]):
            if g.geom_type == "LineString" and g.length >= MIN_PIECE:
                out.append(np.asarray(g.coords, dtype=np.float64))
    return out


def _direction(line: np.ndarray, at_start: bool, reach: float = 3.0) -> np.ndarray:
    """Unit direction pointing OUT of the line at one end (over about `reach` metres)."""
    pts = line if at_start else line[::-1]
    d = np.cumsum(np.r_[0, np.linalg.norm(np.diff(pts, axis=0), axis=1)])
    k = int(np.searchsorted(d, reach))
    v = pts[0] - pts[min(max(k, 1), len(pts) - 1)]
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def stitch(pieces: list[np.ndarray], tol: float = 0.3, max_turn_deg: float = 50.0) -> list[np.ndarray]:
    """Join pieces whose end points meet (see `stitch_groups`); the joined lines only."""
    return [line for line, _ in stitch_groups(pieces, tol, max_turn_deg)]


def _best_joint(lines, tol: float, cos_max: float):
    ends = [(i, s) for i in range(len(lines)) for s in (True, False)]
    pts = np.array([lines[i][0] if s else lines[i][-1] for i, s in ends]).reshape(-1, 2)
    tree = shapely.STRtree(shapely.points(pts))
    pairs = tree.query(shapely.points(pts), predicate="dwithin", distance=tol)
    best = None
    for a, b in zip(*pairs):
        (ia, sa), (ib, sb) = ends[a], ends[b]
        if a >= b or ia == ib:
            continue
        cos = float(np.dot(_direction(lines[ia], sa), _direction(lines[ib], sb)))
        if cos <= cos_max and (best is None or (cos, ia, ib) < best[:3]):
            best = (cos, ia, ib, sa, sb)
    return best


def stitch_groups(
    pieces: list[np.ndarray], tol: float = 0.3, max_turn_deg: float = 50.0
) -> list[tuple[np.ndarray, list[int]]]:
    """Join pieces whose end points meet (within `tol` metres) and continue each other (turn below
    `max_turn_deg`), best-aligned joint first; a chain that meets itself becomes a closed ring (first point
    repeated). Returns (line, indices of its pieces)."""
    lines = [p.copy() for p in pieces if len(p) >= 2]
    members = [[k] for k, p in enumerate(pieces) if len(p) >= 2]
    cos_max = np.cos(np.radians(180.0 - max_turn_deg))
    while len(lines) > 1:
        best = _best_joint(lines, tol, cos_max)
        if best is None:
            break
        _, ia, ib, sa, sb = best
        la = lines[ia][::-1] if sa else lines[ia]  # la ends at the joint
        lb = lines[ib] if sb else lines[ib][::-1]  # lb starts at the joint
        joined = np.concatenate([la, lb[1:]]) if np.allclose(la[-1], lb[0]) else np.concatenate([la, lb])
        group = members[ia] + members[ib]
        keep = [k for k in range(len(lines)) if k not in (ia, ib)]
        lines = [lines[k] for k in keep] + [joined]
        members = [members[k] for k in keep] + [group]
    return [(_close_if_loop(ln, tol), sorted(m)) for ln, m in zip(lines, members)]


def _close_if_loop(line: np.ndarray, tol: float) -> np.ndarray:
    if len(line) >= 4 and np.linalg.norm(line[0] - line[-1]) <= tol and LineString(line).length > 4 * tol:
        out = line.copy()
        out[-1] = out[0]
        return out
    return line
