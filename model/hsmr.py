"""Hierarchical sparse map representation (HSMR) ground truth, numpy only.

Algorithms (docs/official-differences.md, OD-17 to OD-20), each a small pure function:
- `rdp_mask(points, eps)`: Ramer-Douglas-Peucker simplification (point-to-segment distance), returns the kept mask.
- `allocate_points(ratios, n)`: highest-averages apportionment of n added points over segments (official `allocate`).
- `hsmr_points(points, num_points, eps)`: the fixed-count HSMR points with "original vertex" flags.
- `uniform_points(points, num_points)`: arc-length sampling for the no-HSMR ablation.
- `permutation_orders(points, flags, closed)`: the permutation-equivalent orders, padded, with a validity mask.

All coordinates are metres (any 2-D frame). A closed element repeats its first point at the end.
"""

from __future__ import annotations

import numpy as np

from scalablemap import geometry

# Padding value of unused orders (official: -10000 m). Never matches: the matcher also masks it out.
ORDER_PAD = -10000.0


def dedupe_consecutive(points, tol: float = 1e-9) -> np.ndarray:
    """Drop consecutive duplicate vertices (keeps the first of each run). (N, 2) -> (M, 2), M >= 1."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(p) < 2:
        return p
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], step > tol])
    return p[keep]


def polyline_length(points) -> float:
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points p (K, 2) to the segment a-b (a degenerate segment = distance to a)."""
    ab = b - a
    denom = float(ab @ ab)
    if denom <= 0.0:
        return np.linalg.norm(p - a, axis=1)
    t = np.clip((p - a) @ ab / denom, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def rdp_mask(points, eps: float) -> np.ndarray:
    """Ramer-Douglas-Peucker: boolean mask (N,) of the vertices kept at tolerance eps (metres).

    Uses the distance to the chord *segment* (as the `simplification` crate the official code calls), so a closed
    ring (first == last, degenerate chord) splits at its farthest vertex from the start. Endpoints are always kept.
    """
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        d = _point_segment_distance(p[i + 1 : j], p[i], p[j])
        k = int(np.argmax(d))
        if d[k] > eps:
            m = i + 1 + k
            keep[m] = True
            stack.append((i, m))
            stack.append((m, j))
    return keep


def rdp(points, eps: float) -> np.ndarray:
    """The RDP-simplified polyline (M, 2)."""
    p = np.asarray(points, dtype=np.float64)
    return p[rdp_mask(p, eps)]


def allocate_points(ratios, n: int) -> np.ndarray:
    """Share n added points over segments with length ratios r (official `allocate`, kept as is).

    Start every segment at floor(n * r_i), then hand the remaining points out one at a time to the segment with the
    highest score; a segment scores r_i until it first receives one of these extra points, then r_i / (k_i + 1).
    Ties go to the lowest index. Returns k (S,) int with k.sum() == n.
    """
    r = np.asarray(ratios, dtype=np.float64).reshape(-1)
    if len(r) == 0:
        if n:
            raise ValueError("cannot allocate points over zero segments")
        return np.zeros(0, dtype=np.int64)
    k = np.floor(n * r + 1e-12).astype(np.int64)
    while k.sum() > n:  # only reachable when sum(r) > 1 by rounding
        k[int(np.argmax(k))] -= 1
    got = np.zeros(len(r), dtype=bool)
    for _ in range(int(n - k.sum())):
        score = np.where(got, r / (k + 1), r)
        i = int(np.argmax(score))
        k[i] += 1
        got[i] = True
    return k


def interpolate_polyline(points, stations) -> np.ndarray:
    """Points at arc-length stations (clamped to [0, L]) along a polyline, like shapely's `interpolate`."""
    return geometry.interpolate_polyline(points, stations)


def is_closed(points, tol: float = 1e-6) -> bool:
    p = np.asarray(points, dtype=np.float64)
    return len(p) > 2 and bool(np.all(np.abs(p[0] - p[-1]) <= tol))


def endpoint_flags(n: int) -> np.ndarray:
    f = np.zeros(n, dtype=bool)
    f[0] = f[-1] = True
    return f


def hsmr_points(points, num_points: int = 17, eps: float = 0.05, interpolate_on: str = "original"):
    """HSMR ground truth of one polyline (OD-17, OD-18).

    Args:
        points: (N, 2) metres; closed rings repeat the first point at the end.
        num_points: F, the fixed output count (any F >= 2).
        eps: RDP tolerance in metres.
        interpolate_on: "original" keeps OD-17 (simplified arc-length stations evaluated on the original line,
            ratios over the original length, as the official code); "simplified" evaluates them on the simplified
            line, so flagged points are exactly the RDP vertices.
    Returns:
        pts (F, 2) float64 metres, flags (F,) bool (True = original/simplified vertex, False = added), closed bool.
    """
    if num_points < 2:
        raise ValueError("num_points must be >= 2")
    if interpolate_on not in ("original", "simplified"):
        raise ValueError("interpolate_on must be 'original' or 'simplified'")
    F = num_points
    V = dedupe_consecutive(points)
    closed = is_closed(V)
    S = rdp(V, eps) if len(V) > 2 else V
    M = len(S)
    line = V if interpolate_on == "original" else S
    L = polyline_length(line)
    if M <= 2 or M > F:
        pts = interpolate_polyline(line, np.linspace(0.0, L, F))
        flags = np.ones(F, dtype=bool) if M > F else endpoint_flags(F)
        return pts, flags, closed
    if M == F:
        return S.copy(), np.ones(F, dtype=bool), closed
    d = np.linalg.norm(np.diff(S, axis=0), axis=1)  # (M-1,) simplified segment lengths
    k = allocate_points(d / (L + 1e-5), F - M)  # added points per segment
    starts = np.concatenate([[0.0], np.cumsum(d)[:-1]])  # cumulative simplified arc length
    stations, flags = [], []
    for i in range(M - 1):
        stations.append(starts[i] + np.arange(k[i] + 1) * d[i] / (k[i] + 1))
        flags.append(np.arange(k[i] + 1) == 0)
    stations = np.concatenate(stations + [[L]])
    flags = np.concatenate(flags + [[True]])
    pts = interpolate_polyline(line, stations)
    if closed:
        pts[-1] = pts[0]
    return pts, flags, closed


def uniform_points(points, num_points: int = 17):
    """No-HSMR ablation (MapTR style): F points evenly spaced by arc length, ALL flagged "original".

    Flagging every point makes the criterion use plain fixed-point L1 targets (no added-vertex sliding), which is
    the baseline the paper's HSMR ablation compares against. Flagging only the endpoints would instead let the
    dynamic target slide points along the chord between the endpoints, which is wrong for curved lines.
    Returns pts (F, 2), flags (F,) bool, closed bool.
    """
    V = dedupe_consecutive(points)
    pts = interpolate_polyline(V, np.linspace(0.0, polyline_length(V), num_points))
    closed = is_closed(V)
    if closed:
        pts[-1] = pts[0]
    return pts, np.ones(num_points, dtype=bool), closed


def num_orders_for(num_points: int) -> int:
    """Fixed number of orders per instance: 2 * (F - 1) (every start, both orientations, of a closed ring)."""
    return max(2, 2 * (num_points - 1))


def permutation_orders(points, flags, closed: bool, num_orders: int | None = None):
    """Permutation-equivalent orders of one instance (OD-19, OD-20).

    - open: 2 orders, forward and reversed (flags reversed together with the points);
    - closed (last == first): every cyclic start over the F - 1 unique points in BOTH orientations, 2 (F - 1)
      orders. This deliberately departs from the official single orientation (OD-19: 16 orders), so a
      counter-clockwise prediction of a clockwise ring also matches at zero cost. Order 0 is the input, order
      F - 1 is the reversed input (same start). The start and closing flags are forced to True (OD-20, kept).
    Padding orders hold ORDER_PAD and have mask False.

    Returns: orders (S, F, 2) float64, order_flags (S, F) bool, mask (S,) bool, with S = num_orders.
    """
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(flags, dtype=bool)
    F = len(p)
    S = num_orders_for(F) if num_orders is None else num_orders
    seqs, fls = [], []
    if closed and F >= 4:
        for ring_p, ring_f in ((p, f), (p[::-1], f[::-1])):
            U, fu = ring_p[:-1], ring_f[:-1]  # (F-1, 2) unique points
            for i in range(F - 1):
                r = np.roll(U, -i, axis=0)
                rf = np.roll(fu, -i)
                seqs.append(np.concatenate([r, r[:1]], axis=0))
                fl = np.concatenate([rf, rf[:1]])
                fl[0] = fl[-1] = True
                fls.append(fl)
    else:
        seqs = [p, p[::-1]]
        fls = [f, f[::-1]]
    if len(seqs) > S:
        raise ValueError(f"instance has {len(seqs)} orders but only {S} slots")
    orders = np.full((S, F, 2), ORDER_PAD, dtype=np.float64)
    order_flags = np.zeros((S, F), dtype=bool)
    mask = np.zeros(S, dtype=bool)
    orders[: len(seqs)] = np.stack(seqs)
    order_flags[: len(seqs)] = np.stack(fls)
    mask[: len(seqs)] = True
    return orders, order_flags, mask


__all__ = [
    "ORDER_PAD",
    "allocate_points",
    "dedupe_consecutive",
    "hsmr_points",
    "interpolate_polyline",
    "is_closed",
    "num_orders_for",
    "permutation_orders",
    "polyline_length",
    "rdp",
    "rdp_mask",
    "uniform_points",
]
