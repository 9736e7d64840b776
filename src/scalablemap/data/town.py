"""Synthetic towns: a persistent road network in one metric map frame, and its ground truth.

Map frame: x east, y north, metres, origin at the town's geographic origin (`--origin LAT,LON`; the map frame <->
WGS 84 conversion is `scalablemap.geo`'s azimuthal equidistant projection at the origin, WGS 84 ellipsoid). The
town covers `bounds` = [0, W] x [0, H]. It is a jittered grid of intersections joined by streets (gently curved
centrelines, 1-3 lanes per direction, some one-way, centre treatments double yellow / dashed yellow / solid white
/ raised island / unmarked), with stub streets that run out of the town at its edge. The road area is the union of
the street bands, closed by the corner radius (rounded kerbs at the corners). Pedestrian crossings lie at most
intersection arms and at some mid-blocks; dividers stop at the intersections and at the crossing slots.

Everything is drawn in two steps so that an edited town (town_edits.py) differs only where it was edited:
`draw_plan(seed, size)` draws the plan (network, layouts, which crossings exist, kerb offsets, parked cars and
buildings), `realise(plan)` turns a plan into geometry (`Town`). Intersection zones, crossing slots and divider
cuts depend only on the unedited layout, so element ids (`Element.element_id`) are stable between a prior town
and its edited version. Same seed -> same town, byte for byte.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon, box
from shapely.ops import unary_union

from scalablemap.data.synth import WHITE, YELLOW, Box3D, Marking, Road, Stripe
from scalablemap.shapes import polygon_rings

TOWN_SIZE = (800.0, 650.0)
DEFAULT_ORIGIN = (42.3365, -71.0577)  # Boston, near the nuScenes boston-seaport map
NODE_MARGIN = 75.0  # intersections keep this far from the town's edge (frame windows never leave the town)
GRID_SPACING = 165.0
STUB_LENGTH = 260.0  # stub streets run this far past the town's edge (for the cameras; the truth stops at it)
MIN_TOWN_SIZE = (200.0, 200.0)
MAX_TOWN_SIZE = (5000.0, 5000.0)


class TownError(ValueError):
    """A bad town parameter; `option` names it (e.g. `--town-size`)."""

    def __init__(self, option: str, message: str):
        self.option = option
        self.message = message
        super().__init__(f"{option}: {message}")


# ---------------------------------------------------------------- the plan


@dataclass
class Street:
    """One street between two intersections (`b` None: a stub leaving the town). `road.center` runs a -> b."""

    sid: int
    a: int
    b: int | None
    road: Road
    line: str  # "row-J" / "col-I": streets of one line share their layout
    kerb_extra: dict = field(default_factory=dict)  # side (+1 left, -1 right) -> metres the kerb moved out
    exit_a: int = 0  # first centreline index outside the intersection zone at a (and its crossing slot)
    exit_b: int = 0  # last one at b
    free: tuple[int, int] = (0, 0)  # centreline index range where dividers are painted
    mid: list = field(default_factory=list)  # mid-block crossings: (i0, i1) index ranges
    removed: set = field(default_factory=set)  # divider ids removed (edits)
    shifted: dict = field(default_factory=dict)  # divider id -> lateral shift in metres (edits)

    @property
    def oneway(self) -> bool:
        return self.road.median == "oneway"

    @property
    def length(self) -> float:
        return float(len(self.road.center) - 1)


@dataclass
class Slot:
    """The place of a crossing at an intersection arm: street, node, index range; `painted` when it exists."""

    street: int
    node: int
    i0: int
    i1: int
    painted: bool


@dataclass
class Plan:
    seed: int
    size: tuple[float, float]
    nodes: np.ndarray  # (K, 2) map metres
    grid: tuple[int, int]  # (nx, ny); node k = (i, j) with k = j * nx + i
    streets: list[Street]
    corner: float
    slots: list[Slot]
    boxes: list[Box3D]
    style: dict
    zones: dict = field(default_factory=dict)  # node -> Polygon (fixed by the unedited layout)
    added_crossings: list = field(default_factory=list)  # (street, i0, i1) painted in an edit (mid-block)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return (0.0, 0.0, float(self.size[0]), float(self.size[1]))


def parse_town_size(text: str) -> tuple[float, float]:
    try:
        w, h = (float(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise TownError("--town-size", f"expected WIDTHxHEIGHT in metres (e.g. 800x650), got {text!r}") from None
    if not (MIN_TOWN_SIZE[0] <= w <= MAX_TOWN_SIZE[0] and MIN_TOWN_SIZE[1] <= h <= MAX_TOWN_SIZE[1]):
        raise TownError("--town-size", f"{w:g}x{h:g} m is outside 200x200 .. 5000x5000 m")
    return w, h


def _grid_nodes(rng, size) -> tuple[np.ndarray, int, int]:
    W, H = size
    iw, ih = W - 2 * NODE_MARGIN, H - 2 * NODE_MARGIN
    nx, ny = max(2, int(round(iw / GRID_SPACING)) + 1), max(2, int(round(ih / GRID_SPACING)) + 1)
    xs, ys = np.linspace(NODE_MARGIN, W - NODE_MARGIN, nx), np.linspace(NODE_MARGIN, H - NODE_MARGIN, ny)
    jit = min(12.0, 0.08 * min(iw / (nx - 1), ih / (ny - 1)))
    nodes = []
    for j in range(ny):
        for i in range(nx):
            dx, dy = rng.uniform(-jit, jit, 2)
            # border nodes move inwards only, so they keep NODE_MARGIN from the edge
            dx = abs(dx) if i == 0 else (-abs(dx) if i == nx - 1 else dx)
            dy = abs(dy) if j == 0 else (-abs(dy) if j == ny - 1 else dy)
            nodes.append((xs[i] + dx, ys[j] + dy))
    return np.array(nodes, dtype=np.float64), nx, ny


def _line_layout(rng, oneway: bool) -> dict:
    """Lane widths and centre treatment shared by the streets of one line (row or column)."""
    lane_w = float(rng.uniform(3.0, 3.7))

    def width():
        return float(np.clip(lane_w + rng.normal(0, 0.08), 3.0, 3.8))

    if oneway:
        n = int(rng.choice([1, 2, 2, 3]))
        k = int(rng.integers(0, n))  # lanes left of the centreline (it is then a lane divider)
        return {"right_widths": [width() for _ in range(n - k)], "left_widths": [width() for _ in range(k)],
                "median": "oneway", "median_width": 0.0}  # fmt: skip
    n = int(rng.choice([1, 1, 2, 2, 3]))
    m = n if rng.random() < 0.75 else int(np.clip(n + rng.choice([-1, 1]), 1, 3))
    if n == 1 and m == 1:
        median = str(rng.choice(["dashed_yellow", "double_yellow", "solid_white"], p=[0.4, 0.3, 0.3]))
    else:
        median = str(rng.choice(["double_yellow", "dashed_yellow", "solid_white", "island"], p=[0.35, 0.15, 0.2, 0.3]))
    return {"right_widths": [width() for _ in range(n)], "left_widths": [width() for _ in range(m)],
            "median": median, "median_width": float(rng.uniform(1.5, 4.0))}  # fmt: skip


def _curved_centre(rng, p0, p1, curved: bool) -> np.ndarray:
    """A centreline from p0 to p1 sampled every metre: straight, or bowed / S-shaped (radius >~ 120 m)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    L = float(np.linalg.norm(d))
    n = np.array([-d[1], d[0]]) / L
    t = np.linspace(0.0, 1.0, max(8, int(L * 4)))
    bend = np.zeros_like(t)
    if curved:
        if rng.random() < 0.65:
            bend = float(rng.uniform(0.05, 0.11)) * L * rng.choice([-1, 1]) * np.sin(np.pi * t)
        else:
            bend = float(rng.uniform(0.02, 0.04)) * L * rng.choice([-1, 1]) * np.sin(2 * np.pi * t)
    pts = p0 + t[:, None] * d + bend[:, None] * n
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    m = max(2, int(round(s[-1])))
    si = np.linspace(0.0, s[-1], m + 1)  # ~1 m steps, end points exact
    return np.stack([np.interp(si, s, pts[:, 0]), np.interp(si, s, pts[:, 1])], axis=1)


def _markings(rng, road: Road, layout_rng_state: dict) -> None:
    """Fill road.markings: centre marking and lane dividers (dashes drawn per line, shared by its streets)."""
    dash, width, lane_solid = layout_rng_state["dash"], layout_rng_state["width"], layout_rng_state["lane_solid"]
    for side, widths in ((-1, road.right_widths), (1, road.left_widths)):
        d = road.half_median
        for w in widths[:-1]:
            d += w
            stripe = Stripe(0.0, width, WHITE, None if lane_solid else dash, float(rng.uniform(0, 10)))
            road.markings.append(Marking(side * d, "lane_divider", [stripe]))
    med = road.median
    if med == "double_yellow":
        gap, w = layout_rng_state["gap"], 0.12
        road.markings.insert(0, Marking(0.0, "road_divider", [Stripe(+(gap + w) / 2, w, YELLOW), Stripe(-(gap + w) / 2, w, YELLOW)]))  # fmt: skip
    elif med == "dashed_yellow":
        road.markings.insert(0, Marking(0.0, "road_divider", [Stripe(0.0, width, YELLOW, dash, 0.0)]))
    elif med == "solid_white":
        road.markings.insert(0, Marking(0.0, "road_divider", [Stripe(0.0, width, WHITE)]))
    elif med == "oneway" and road.left_widths and road.right_widths:
        road.markings.insert(0, Marking(0.0, "lane_divider", [Stripe(0.0, width, WHITE, dash, 0.0)]))


def _grid_edges(rng, nx: int, ny: int, oneway_lines: set) -> list[tuple[int, int, str]]:
    """Grid edges (a, b, line) with some removed (T junctions), keeping every node at >= 2 two-way grid edges
    and >= 3 streets (stubs included), and the two-way grid connected."""
    edges = [(j * nx + i, j * nx + i + 1, f"row-{j}") for j in range(ny) for i in range(nx - 1)]
    edges += [(j * nx + i, (j + 1) * nx + i, f"col-{i}") for i in range(nx) for j in range(ny - 1)]
    stubs = _stub_count(nx, ny)
    order = rng.permutation(len(edges))
    keep = list(edges)
    for k in order:
        e = edges[int(k)]
        if rng.random() > 0.18:
            continue
        trial = [x for x in keep if x != e]
        if _network_ok(trial, nx * ny, stubs, oneway_lines):
            keep = trial
    return keep


def _stub_count(nx: int, ny: int) -> np.ndarray:
    c = np.zeros(nx * ny, int)
    for j in range(ny):
        for i in range(nx):
            c[j * nx + i] = (i == 0) + (i == nx - 1) + (j == 0) + (j == ny - 1)
    return c


def _network_ok(edges, n_nodes, stubs, oneway_lines) -> bool:
    deg = stubs.copy()
    two = np.zeros(n_nodes, int)
    adj = {k: [] for k in range(n_nodes)}
    for a, b, line in edges:
        deg[a] += 1
        deg[b] += 1
        if line not in oneway_lines:
            two[a] += 1
            two[b] += 1
            adj[a].append(b)
            adj[b].append(a)
    if (deg < 3).any() or (two < 2).any():
        return False
    seen, todo = {0}, [0]
    while todo:
        for m in adj[todo.pop()]:
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return len(seen) == n_nodes


def _stub_ends(nodes, nx, ny, size) -> list[tuple[int, np.ndarray, str]]:
    """(node, far end, line) of the stubs: straight out of the town from every border node."""
    W, H = size
    out = []
    for j in range(ny):
        for i in range(nx):
            k = j * nx + i
            p = nodes[k]
            if i == 0:
                out.append((k, np.array([-STUB_LENGTH, p[1]]), f"row-{j}"))
            if i == nx - 1:
                out.append((k, np.array([W + STUB_LENGTH, p[1]]), f"row-{j}"))
            if j == 0:
                out.append((k, np.array([p[0], -STUB_LENGTH]), f"col-{i}"))
            if j == ny - 1:
                out.append((k, np.array([p[0], H + STUB_LENGTH]), f"col-{i}"))
    return out


def draw_plan(seed: int, size=TOWN_SIZE) -> Plan:
    """Draw the plan of town `seed` (a pure function of seed and size)."""
    rng = np.random.default_rng([int(seed), 1])
    size = (float(size[0]), float(size[1]))
    nodes, nx, ny = _grid_nodes(rng, size)
    lines = [f"row-{j}" for j in range(ny)] + [f"col-{i}" for i in range(nx)]
    # one-way lines only in the inside of the grid (their nodes keep two two-way streets)
    inner = [ln for ln in lines if (ln.startswith("row") and 0 < int(ln[4:]) < ny - 1)]
    inner += [ln for ln in lines if (ln.startswith("col") and 0 < int(ln[4:]) < nx - 1)]
    oneway = {ln for ln in inner if rng.random() < 0.3}
    if len(oneway) > 1:
        oneway = {sorted(oneway)[0]}
    layouts, marks = {}, {}
    for ln in lines:
        layouts[ln] = _line_layout(rng, ln in oneway)
        marks[ln] = {"dash": (float(rng.uniform(2.5, 3.5)), float(rng.uniform(5.0, 8.0))),
                     "width": float(rng.uniform(0.12, 0.18)), "lane_solid": bool(rng.random() < 0.25),
                     "gap": float(rng.uniform(0.1, 0.18))}  # fmt: skip
    edges = _grid_edges(rng, nx, ny, oneway)
    ends = [(a, nodes[b], ln, b) for a, b, ln in edges] + [
        (k, p, ln, None) for k, p, ln in _stub_ends(nodes, nx, ny, size)
    ]
    streets = []
    for a, p1, ln, b in ends:
        lay = copy.deepcopy(layouts[ln])
        if (
            lay["median"] != "oneway"
            and len(lay["right_widths"]) == 1 == len(lay["left_widths"])
            and rng.random() < 0.3
        ):
            lay["median"] = "none"  # an unmarked residential street
        center = _curved_centre(rng, nodes[a], p1, curved=b is not None and rng.random() < 0.6)
        road = Road(center, traffic_right=True, **lay)
        _markings(rng, road, marks[ln])
        streets.append(Street(len(streets), a, b, road, ln))
    style = {"sidewalk_width": float(rng.uniform(2.0, 4.5)), "surround": "sidewalk", "curb": True,
             "crossing_style": str(rng.choice(["zebra", "zebra", "zebra", "ladder"]))}  # fmt: skip
    plan = Plan(int(seed), size, nodes, (nx, ny), streets, float(rng.uniform(6.0, 10.0)), [], [], style)
    _fix_zones_and_slots(plan, rng)
    for st in streets:  # some lane dividers are worn off (an edited town may repaint them)
        for mi, m in enumerate(st.road.markings):
            for k, _, _ in divider_pieces(st):
                if st.b is not None and m.kind == "lane_divider" and rng.random() < 0.08:
                    st.removed.add(f"divider-e{st.sid:03d}-m{mi}-p{k}")
    plan.boxes = _place_boxes(plan, rng)
    return plan


# ---------------------------------------------------------------- zones, slots, boxes (fixed by the unedited plan)


def incident(plan: Plan, node: int) -> list[tuple[Street, int]]:
    """(street, end) of the streets meeting at `node`: end 0 = the street starts there, -1 = it ends there."""
    out = [(s, 0) for s in plan.streets if s.a == node]
    return out + [(s, -1) for s in plan.streets if s.b == node]


def _cross_sections(road: Road, right: float, left: float) -> np.ndarray:
    a = road.center + right * road.normals
    b = road.center + left * road.normals
    return shapely.linestrings(np.stack([a, b], axis=1))


def _crossing_poly(road: Road, i0: int, i1: int):
    D = max(road.left_edge, -road.right_edge) + 3.0
    c, n = road.center, road.normals
    cut = Polygon([c[i0] + D * n[i0], c[i1] + D * n[i1], c[i1] - D * n[i1], c[i0] - D * n[i0]])
    poly = cut.intersection(road.footprint())
    if poly.geom_type != "Polygon" or poly.area <= 1.0:
        return None
    return poly


def tangent(road: Road, i: int) -> tuple[float, float]:
    i = int(np.clip(i, 1, len(road.center) - 2))
    t = road.center[i + 1] - road.center[i - 1]
    t = t / np.linalg.norm(t)
    return (float(t[0]), float(t[1]))


def _fix_zones_and_slots(plan: Plan, rng) -> None:
    for k in range(len(plan.nodes)):
        arms = incident(plan, k)
        feet = [s.road.footprint() for s, _ in arms]
        parts = [feet[i].intersection(feet[j]) for i in range(len(arms)) for j in range(i + 1, len(arms))]
        plan.zones[k] = unary_union([p.buffer(plan.corner + 1.0, quad_segs=4) for p in parts if not p.is_empty])
    for s in plan.streets:
        n = len(s.road.center)
        segs = _cross_sections(s.road, s.road.right_edge, s.road.left_edge)
        ins_a = shapely.intersects(segs, plan.zones[s.a])
        s.exit_a = int(np.argmin(ins_a)) if ins_a.any() else 0
        if s.b is not None:
            ins_b = shapely.intersects(segs, plan.zones[s.b])
            s.exit_b = int(n - 1 - np.argmin(ins_b[::-1])) if ins_b.any() else n - 1
        else:
            s.exit_b = n - 1
        lo, hi = s.exit_a, s.exit_b
        for end in (0, -1) if s.b is not None else (0,):
            gap, width = int(round(rng.uniform(0.5, 2.0))), int(round(rng.uniform(3.0, 5.0)))
            if end == 0:
                i0, i1 = s.exit_a + gap, s.exit_a + gap + width
                lo = i1 + 1
            else:
                i0, i1 = s.exit_b - gap - width, s.exit_b - gap
                hi = i0 - 1
            plan.slots.append(Slot(s.sid, s.a if end == 0 else s.b, i0, i1, bool(rng.random() < 0.8)))
        s.free = (lo, hi)
        if s.b is not None and hi - lo > 110 and rng.random() < 0.35:
            ic = (lo + hi) // 2 + int(rng.integers(-25, 26))
            s.mid.append((ic, ic + int(rng.integers(3, 6))))


def _place_boxes(plan: Plan, rng) -> list[Box3D]:
    """Buildings along every street (set back beyond the sidewalk) and cars parked at some kerbs."""
    boxes = []
    W, H = plan.size
    reach = box(-150.0, -150.0, W + 150.0, H + 150.0)
    for s in plan.streets:
        road, c = s.road, s.road.center
        for side in (-1, 1):
            edge = road.left_edge if side > 0 else road.right_edge
            lanes = len(road.left_widths if side > 0 else road.right_widths)
            i = s.exit_a + 6 + int(rng.integers(0, 10))
            while i < s.exit_b - 6:
                length, depth = float(rng.uniform(8, 30)), float(rng.uniform(8, 20))
                j = min(len(c) - 2, i + int(length / 2))
                d = edge + side * (plan.style["sidewalk_width"] + float(rng.uniform(4.0, 12.0)) + depth / 2)
                p = c[j] + d * road.normals[j]
                t = tangent(road, j)
                g = int(rng.integers(90, 220))
                col = (g + int(rng.integers(-20, 21)), g, g - int(rng.integers(0, 30)))
                col = tuple(int(np.clip(v, 0, 255)) for v in col)
                if reach.contains(Point(p)):
                    boxes.append(Box3D(float(p[0]), float(p[1]), math.atan2(t[1], t[0]), length, depth,
                                       float(rng.uniform(4, 22)), col))  # fmt: skip
                i += int(length + rng.uniform(2, 15))
            if s.b is None or road.median == "oneway" or lanes < 2 or rng.random() < 0.5:
                continue
            i = s.free[0] + int(rng.integers(2, 20))
            while i < s.free[1] - 4:
                p = c[i] + (edge - side * 1.1) * road.normals[i]
                t = tangent(road, i)
                col = tuple(int(v) for v in rng.integers(20, 235, 3))
                yaw = math.atan2(t[1], t[0]) + (math.pi if side > 0 else 0.0) + float(rng.normal(0, 0.03))
                boxes.append(Box3D(float(p[0]), float(p[1]), yaw, float(rng.uniform(3.8, 5.0)),
                                   float(rng.uniform(1.7, 1.95)), float(rng.uniform(1.4, 1.8)), col))  # fmt: skip
                i += int(rng.uniform(7, 40))
    return boxes


# ---------------------------------------------------------------- geometry


@dataclass
class Element:
    """One truth element of the town (map metres): a divider piece, a crossing or a boundary polyline."""

    element_id: str
    category: str  # "divider" | "ped_crossing" | "boundary"
    geom: object  # LineString (divider, boundary) or Polygon (crossing)
    closed: bool
    style: str | None = None  # dividers: "solid" | "dashed" | "double"


@dataclass
class Town:
    plan: Plan
    world_area: object  # the road area, stubs beyond the town included (what the cameras see)
    islands: list
    crossings: list  # (Polygon, tangent) of every painted crossing (whole, for the cameras)
    paint: list  # (Polygon, "white"|"yellow") dashes and lines, cut in the map frame
    zebras: list  # Polygons of crossing paint
    boxes: list[Box3D]
    elements: list[Element]  # the truth, clipped to the town's bounds
    truth_area: object  # world_area clipped to the bounds (the boundary truth; per-frame GT uses it)

    @property
    def bounds(self):
        return self.plan.bounds

    @property
    def area_km2(self) -> float:
        return self.plan.size[0] * self.plan.size[1] / 1e6

    def by_category(self, category: str) -> list[Element]:
        return [e for e in self.elements if e.category == category]


def kerb_offsets(s: Street) -> tuple[np.ndarray, np.ndarray]:
    """(right, left) kerb offsets per centreline point, with the street's edited kerb moves (tapered over 15 m)."""
    n = len(s.road.center)
    i = np.arange(n, dtype=np.float64)
    lo, hi = s.free[0] + 8, s.free[1] - 8
    taper = np.clip((i - lo) / 15.0, 0, 1) * np.clip((hi - i) / 15.0, 0, 1)
    right = s.road.right_edge - s.kerb_extra.get(-1, 0.0) * taper
    left = s.road.left_edge + s.kerb_extra.get(1, 0.0) * taper
    return right, left


def _band(s: Street) -> Polygon:
    right, left = kerb_offsets(s)
    c, n = s.road.center, s.road.normals
    return Polygon(np.concatenate([c + left[:, None] * n, (c + right[:, None] * n)[::-1]])).buffer(0)


def _islands(s: Street) -> list:
    if s.road.median != "island" or s.free[1] - s.free[0] < 20:
        return []
    hm = s.road.half_median
    ranges, i0 = [], s.free[0] + 2
    for a, b in sorted(s.mid):
        ranges.append((i0, a - 2))
        i0 = b + 2
    ranges.append((i0, s.free[1] - 2))
    out = []
    for a, b in ranges:
        if b - a < 8:
            continue
        c, n = s.road.center[a : b + 1], s.road.normals[a : b + 1]
        band = Polygon(np.concatenate([c + hm * n, (c - hm * n)[::-1]]))
        r = max(hm - 0.1, 0.05)
        out.append(band.buffer(-r, quad_segs=4).buffer(r, quad_segs=6))
    return [g for g in out if not g.is_empty]


def divider_pieces(s: Street) -> list[tuple[int, int, int]]:
    """(piece, i0, i1): the index ranges of the street's divider pieces (the free range cut at mid-blocks)."""
    cuts = sorted(s.mid)
    out, lo = [], s.free[0]
    for a, b in cuts:
        out.append((lo, a - 2))
        lo = b + 2
    out.append((lo, s.free[1]))
    return [(k, a, b) for k, (a, b) in enumerate(out) if b - a >= 2]


def _offset_points(road: Road, d: float, i0: int, i1: int) -> np.ndarray:
    return road.center[i0 : i1 + 1] + d * road.normals[i0 : i1 + 1]


def _style(m: Marking) -> str:
    if len(m.stripes) > 1:
        return "double"
    return "dashed" if m.stripes[0].dash is not None else "solid"


def _dash_polys(pts: np.ndarray, stripe: Stripe, s0: float) -> list:
    """Paint polygons of one stripe along `pts` (1 m steps from centreline index s0): the dash pattern is anchored
    to the street, so every frame sees the same dashes."""
    line = LineString(pts)
    half = stripe.width / 2
    if stripe.dash is None:
        return [line.buffer(half, cap_style="flat")]
    from shapely.ops import substring

    paint, gap = stripe.dash
    period = paint + gap
    L = line.length
    k0 = math.floor((s0 - stripe.phase) / period)
    out = []
    s = stripe.phase + k0 * period - s0
    while s < L:
        a, b = max(s, 0.0), min(s + paint, L)
        if b - a > 0.2:
            out.append(substring(line, a, b).buffer(half, cap_style="flat"))
        s += period
    return out


def _street_dividers(s: Street, clip) -> tuple[list[Element], list]:
    elements, paint = [], []
    for mi, m in enumerate(s.road.markings):
        for k, i0, i1 in divider_pieces(s):
            eid = f"divider-e{s.sid:03d}-m{mi}-p{k}"
            if eid in s.removed:
                continue
            d = m.offset + s.shifted.get(eid, 0.0)
            line = LineString(_offset_points(s.road, d, i0, i1))
            truth = line.intersection(clip)
            if not truth.is_empty and truth.geom_type == "LineString" and truth.length > 1.0:
                elements.append(Element(eid, "divider", truth, False, _style(m)))
            for st in m.stripes:
                label = YELLOW if st.color == YELLOW else WHITE
                pts = _offset_points(s.road, d + st.offset, i0, i1)
                paint.extend((p, label) for p in _dash_polys(pts, st, float(i0)))
    return elements, paint


def _all_crossings(plan: Plan) -> list[tuple[str, Polygon, tuple]]:
    out = []
    for sl in plan.slots:
        if sl.painted:
            s = plan.streets[sl.street]
            poly = _crossing_poly(s.road, sl.i0, sl.i1)
            if poly is not None:
                out.append((f"crossing-n{sl.node:03d}-e{s.sid:03d}", poly, tangent(s.road, (sl.i0 + sl.i1) // 2)))
    for s in plan.streets:
        for k, (i0, i1) in enumerate(s.mid):
            poly = _crossing_poly(s.road, i0, i1)
            if poly is not None:
                out.append((f"crossing-e{s.sid:03d}-m{k}", poly, tangent(s.road, (i0 + i1) // 2)))
    return out


def realise(plan: Plan) -> Town:
    """The town's geometry from its plan: road area, islands, crossings, paint, boxes and the truth elements."""
    clip = box(*plan.bounds)
    bands = [_band(s) for s in plan.streets]
    discs = []
    for k, p in enumerate(plan.nodes):
        r = min(min(s.road.left_edge, -s.road.right_edge) for s, _ in incident(plan, k))
        discs.append(Point(p).buffer(r, quad_segs=8))
    c = plan.corner
    area = unary_union(bands + discs).buffer(c, quad_segs=6).buffer(-c, quad_segs=6)
    islands = [g for s in plan.streets for g in _islands(s)]
    if islands:
        area = area.difference(unary_union(islands))
    crossings = _all_crossings(plan)
    elements, paint = [], []
    for s in plan.streets:
        e, p = _street_dividers(s, clip)
        elements += e
        paint += p
    for eid, poly, _ in crossings:
        truth = poly.intersection(clip)
        if truth.geom_type == "Polygon" and truth.area > 1.0:
            elements.append(Element(eid, "ped_crossing", shapely.geometry.polygon.orient(truth, 1.0), True))
    truth_area = area.intersection(clip)
    elements += boundary_elements(plan, truth_area, islands)
    bar, gap = 0.5, 0.6
    from scalablemap.data.synth_render import _zebra

    zebras = [_zebra(p, t, plan.style["crossing_style"], bar, gap) for _, p, t in crossings]
    kept = area.buffer(plan.style["sidewalk_width"] + 0.3, quad_segs=2)
    shapely.prepare(kept)
    hit = shapely.intersects(kept, shapely.polygons([b.footprint() for b in plan.boxes]))
    boxes = [b for b, h in zip(plan.boxes, hit) if b.height < 4.0 or not h]
    return Town(plan, area, islands, [(p, t) for _, p, t in crossings], paint, zebras, boxes, elements, truth_area)


def _cell_centres(plan: Plan) -> list[tuple[tuple[int, int], Point]]:
    nx, ny = plan.grid
    out = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            ks = [j * nx + i, j * nx + i + 1, (j + 1) * nx + i, (j + 1) * nx + i + 1]
            out.append(((i, j), Point(plan.nodes[ks].mean(axis=0))))
    return out


def boundary_elements(plan: Plan, truth_area, islands: list) -> list[Element]:
    """The road-area outline as boundary elements: closed rings (block kerbs `boundary-block-I-J`, islands
    `boundary-island-K`) and open polylines where the town's edge cuts the outline (`boundary-edge-K`, numbered
    by bearing from the town's centre). Exteriors clockwise, holes counter-clockwise (the GT winding)."""
    from shapely.ops import linemerge

    inner = box(*plan.bounds).buffer(-0.2, join_style="mitre")
    cells = _cell_centres(plan)
    closed, pieces, used = [], [], set()
    for ring in polygon_rings(truth_area):
        line = LineString(ring)
        if inner.contains(line):
            eid = _ring_id(Polygon(ring), islands, cells, used)
            closed.append(Element(eid, "boundary", line, True))
            continue
        part = linemerge(line.intersection(inner)) if not line.intersection(inner).is_empty else None
        for g in getattr(part, "geoms", [part] if part is not None else []):
            if g.geom_type == "LineString" and g.length > 2.0:
                pieces.append(g)
    cx, cy = plan.size[0] / 2, plan.size[1] / 2

    def bearing(g):
        m = g.interpolate(0.5, normalized=True)
        return math.atan2(m.y - cy, m.x - cx)

    pieces.sort(key=bearing)
    opened = [Element(f"boundary-edge-{k:02d}", "boundary", g, False) for k, g in enumerate(pieces)]
    return sorted(closed, key=lambda e: e.element_id) + opened


def _ring_id(poly: Polygon, islands: list, cells, used: set) -> str:
    rp = poly.representative_point()
    eid = None
    for k, isl in enumerate(islands):
        if isl.contains(rp):
            eid = f"boundary-island-{k:03d}"
            break
    if eid is None:
        inside = [ij for ij, c in cells if poly.contains(c)]
        eid = f"boundary-block-{min(inside)[0]}-{min(inside)[1]}" if inside else f"boundary-ring-{len(used):03d}"
    while eid in used:
        eid += "b"
    used.add(eid)
    return eid


def build_town(seed: int, size=TOWN_SIZE) -> Town:
    """The unedited town `seed` (plan and geometry)."""
    return realise(draw_plan(seed, size))


__all__ = [
    "DEFAULT_ORIGIN",
    "TOWN_SIZE",
    "Element",
    "Plan",
    "Slot",
    "Street",
    "Town",
    "TownError",
    "build_town",
    "divider_pieces",
    "draw_plan",
    "incident",
    "kerb_offsets",
    "parse_town_size",
    "realise",
    "tangent",
]
