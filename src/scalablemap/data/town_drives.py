"""Drives through a synthetic town (town.py): routes, true poses every 0.5 s, and the recorded poses' noise.

Map frame: x east, y north, metres. A pose is (x, y, yaw): the ego (nuScenes ego frame: x forward, y left, z up,
origin at the rear axle on the ground) at (x, y) on the ground, yaw = heading of its x axis, counter-clockwise
from east. The ego drives on the innermost lane centre of its direction (right-hand traffic) of two-way streets,
at 8-14 m/s, and turns through intersections on a smooth curve between the lane centres.

Overlap: the drives share one corridor (a walk through the town from its centre that prefers streets it has not
used yet). Drive 2k runs along it and drive 2k+1 against it, both from arc length 10 + k * shift, so every street
of the corridor is seen in both directions; every third drive from drive 3 on branches off on its own walk.
Everything is a pure function of (town, seed, drive index): `plan_drives` renders nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from shapely.geometry import Polygon

FRAME_INTERVAL_US = 500_000  # 2 Hz, like nuScenes key frames
SPEED_RANGE = (8.0, 14.0)  # m/s
T0_US = 1_700_000_000_000_000  # the first drive's first frame (2023-11-14T22:13:20Z)
DRIVE_SPACING_US = 900_000_000  # drives start 15 minutes apart (more for drives longer than 14 minutes)
START_S = 10.0


@dataclass
class Drive:
    drive_id: str
    index: int
    xy: np.ndarray  # (F, 2) true positions, map metres
    yaw: np.ndarray  # (F,) true headings, radians
    timestamps: list[int]  # microseconds
    speed: float  # mean, m/s
    route: list[tuple[int, int]]  # (street id, +1 along its centreline / -1 against)
    direction: str  # "forward" | "backward" | "branch"


def _adjacency(town) -> dict[int, list[tuple[int, int, int]]]:
    """node -> [(street, dir, other node)] over the two-way streets inside the town."""
    adj: dict[int, list] = {k: [] for k in range(len(town.plan.nodes))}
    for s in town.plan.streets:
        if s.b is None or s.oneway:
            continue
        adj[s.a].append((s.sid, 1, s.b))
        adj[s.b].append((s.sid, -1, s.a))
    return adj


def _walk(town, rng, start: int, length: float, used: dict) -> list[tuple[int, int]]:
    """A walk of at least `length` metres from node `start`, no U-turns, preferring the least used streets."""
    adj = _adjacency(town)
    route, node, came, total = [], start, None, 0.0
    while total < length:
        options = [o for o in adj[node] if o[0] != came] or adj[node]
        least = min(used.get(o[0], 0) for o in options)
        options = [o for o in options if used.get(o[0], 0) == least]
        sid, d, nxt = options[int(rng.integers(0, len(options)))]
        used[sid] = used.get(sid, 0) + 1
        route.append((sid, d))
        total += town.plan.streets[sid].length
        node, came = nxt, sid
    return route


def lane_offset(road, direction: int) -> float:
    """The lateral offset of the innermost lane centre that runs in `direction` (+1 along the centreline)."""
    lanes = [d for d, dirn in road.lane_centers() if dirn == direction]
    if not lanes:
        raise ValueError("no lane in that direction")
    return max(lanes) if direction > 0 else min(lanes)


def route_path(town, route, step: float | None = 0.25) -> np.ndarray:
    """The ego's path (N, 2) along a route, every `step` metres from its start (None: as built): lane centres,
    joined by Hermite curves at the nodes."""
    pieces = []
    for sid, d in route:
        s = town.plan.streets[sid]
        off = lane_offset(s.road, d)
        i0, i1 = s.exit_a, s.exit_b
        pts = s.road.center[i0 : i1 + 1] + off * s.road.normals[i0 : i1 + 1]
        pieces.append(pts if d > 0 else pts[::-1])
    out = [pieces[0]]
    for a, b in zip(pieces[:-1], pieces[1:]):
        out.append(_hermite(a[-1], a[-1] - a[-2], b[0], b[1] - b[0]))
        out.append(b)
    path = np.concatenate(out)
    return path if step is None else _resample(path, step)


def _hermite(p0, t0, p1, t1, n: int = 40) -> np.ndarray:
    L = float(np.linalg.norm(p1 - p0))
    t0 = t0 / np.linalg.norm(t0) * L
    t1 = t1 / np.linalg.norm(t1) * L
    u = np.linspace(0, 1, n)[1:-1, None]
    h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * p0 + h10 * t0 + h01 * p1 + h11 * t1


def _resample(path: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    path = path[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    si = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(si, s, path[:, 0]), np.interp(si, s, path[:, 1])], axis=1)


def _speed_profile(rng, frames: int) -> tuple[np.ndarray, float]:
    """Arc length (F,) travelled at each frame from 0: a mean speed in 8.5-13.5 m/s, +-0.5 m/s slow variation."""
    v0 = float(rng.uniform(8.5, 13.5))
    t = np.arange(frames) * FRAME_INTERVAL_US / 1e6
    v = np.clip(v0 + 0.5 * np.sin(2 * np.pi * t / float(rng.uniform(15, 40)) + rng.uniform(0, 6.3)), *SPEED_RANGE)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    return s, v0


def _poses_on(path: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    L = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    s = np.clip(s, 0.0, L[-1])
    x, y = np.interp(s, L, path[:, 0]), np.interp(s, L, path[:, 1])
    xa, ya = np.interp(s - 1.0, L, path[:, 0]), np.interp(s - 1.0, L, path[:, 1])
    xb, yb = np.interp(s + 1.0, L, path[:, 0]), np.interp(s + 1.0, L, path[:, 1])
    return np.stack([x, y], axis=1), np.arctan2(yb - ya, xb - xa)


def plan_drives(town, drives: int, frames: int, seed: int) -> list[Drive]:
    """The true poses of `drives` drives of `frames` frames each through `town` (deterministic from seed)."""
    rngs = [np.random.default_rng([int(seed), 3, d]) for d in range(drives)]
    profiles = [_speed_profile(r, frames) for r in rngs]
    shift = 0.35 * (frames - 1) * FRAME_INTERVAL_US / 1e6 * SPEED_RANGE[0]
    need = max(START_S + (d // 2) * shift + profiles[d][0][-1] for d in range(drives)) + 40.0
    centre = np.array(town.plan.size) / 2
    start = int(np.argmin(np.linalg.norm(town.plan.nodes - centre, axis=1)))
    corridor = _walk(town, np.random.default_rng([int(seed), 4]), start, need, {})
    fwd = route_path(town, corridor)
    back_route = [(sid, -d) for sid, d in reversed(corridor)]
    # the backward lane measured from the corridor's start, so a drive does not depend on the corridor's length
    back = _resample(route_path(town, back_route, None)[::-1], 0.25)
    minute = 60_000_000
    spacing = max(DRIVE_SPACING_US, -(-(frames * FRAME_INTERVAL_US + minute) // minute) * minute)
    out = []
    for d in range(drives):
        s_rel, v0 = profiles[d]
        s0 = START_S + (d // 2) * shift
        flip = 0.0
        if d >= 3 and d % 3 == 0:
            k = (d // 3) % len(corridor)
            seen = {sid: 1 for sid, _ in corridor[:k]}
            route = _walk(town, rngs[d], _route_nodes(town, corridor)[k], s_rel[-1] + START_S + 40.0, seen)
            path, s, kind = route_path(town, route), START_S + s_rel, "branch"
        elif d % 2 == 0:
            route, path, s, kind = corridor, fwd, s0 + s_rel, "forward"
        else:
            route, path, kind, flip = back_route, back, "backward", math.pi
            s = s0 + s_rel[-1] - s_rel
        xy, yaw = _poses_on(path, s)
        yaw = np.angle(np.exp(1j * (yaw + flip)))
        t0 = T0_US + d * spacing
        ts = [t0 + k * FRAME_INTERVAL_US for k in range(frames)]
        out.append(Drive(f"drive-{d:02d}", d, xy, yaw, ts, v0, list(route), kind))
    return out


def _route_nodes(town, route) -> list[int]:
    nodes = []
    for sid, d in route:
        s = town.plan.streets[sid]
        nodes.append(s.a if d > 0 else s.b)
    return nodes


def pose_noise(drive: Drive, metres: float, degrees: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(dxy (F, 2) metres, dyaw (F,) radians): the recorded pose's error, per drive.

    Per axis (east, north, yaw): a constant c ~ N(0, sigma / sqrt(2)) plus three sinusoids with periods drawn in
    20-80 s, random phases and amplitudes b ~ N(0, sigma / sqrt(3)), so the expected mean square over a drive is
    sigma^2 (sigma = `metres` for the offsets, `degrees` for the yaw): a slowly wandering GNSS/odometry error.
    """
    rng = np.random.default_rng([int(seed), 5, drive.index])
    t = (np.asarray(drive.timestamps, dtype=np.float64) - drive.timestamps[0]) / 1e6
    out = []
    for sigma in (metres, metres, math.radians(degrees)):
        c = rng.normal(0.0, sigma / math.sqrt(2))
        periods, phases = rng.uniform(20.0, 80.0, 3), rng.uniform(0, 2 * math.pi, 3)
        amps = rng.normal(0.0, sigma / math.sqrt(3), 3)
        out.append(c + sum(a * np.sin(2 * math.pi * t / p + f) for a, p, f in zip(amps, periods, phases)))
    return np.stack(out[:2], axis=1), out[2]


def window(x: float, y: float, yaw: float, x_range, y_range) -> Polygon:
    """A frame's GT window (the ego-frame box x_range x y_range) as a polygon in the map frame."""
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [(x_range[0], y_range[0]), (x_range[1], y_range[0]), (x_range[1], y_range[1]), (x_range[0], y_range[1])]
    return Polygon([(x + c * u - s * v, y + s * u + c * v) for u, v in corners])


__all__ = [
    "FRAME_INTERVAL_US",
    "SPEED_RANGE",
    "Drive",
    "lane_offset",
    "plan_drives",
    "pose_noise",
    "route_path",
    "window",
]
