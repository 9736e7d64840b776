"""Procedural road scenes in the ego frame, their ground truth, and one-sample generation.

Everything here is in the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear axle on the
ground). A scene is a small vector world built around the ego: a main road (straight or curved, one to four lanes
per direction, one- or two-way, centre marking double yellow / dashed yellow / raised median island), optionally a
cross road (four-way or T junction with rounded corners), zebra crossings at the junction arms or mid-block,
sidewalks or grass beyond the road edges, vehicles and buildings. The same geometry feeds
- the painted BEV raster (synth_render.py): every marking is a ribbon centred exactly on its GT divider line, road
  edges are exactly the edges of the road-area polygon;
- the ground truth (gt.extract_vectors, the nuScenes/MapTR rules) and the drivable mask.
Sample i of seed S uses numpy's Generator seeded with [S, i], so output is independent of the worker count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box
from shapely.ops import unary_union

from scalablemap.data.gt import extract_vectors, rasterize_polygons_png
from scalablemap.geometry import CAMERA_ORDER, nuscenes_rig, quat_to_rot, rot_to_quat
from scalablemap.shapes import range_box

ROAD_HALF_LENGTH = 260.0  # metres of road either side of the ego (cameras see far past the 60 m GT range)
WHITE, YELLOW = "white", "yellow"


# ---------------------------------------------------------------- polyline helpers


def polyline_normals(center: np.ndarray) -> np.ndarray:
    """Unit left normals (N, 2) of a polyline (tangents by central differences)."""
    t = np.gradient(center, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def offset_polyline(center: np.ndarray, normals: np.ndarray, d: float) -> np.ndarray:
    """Offset d metres to the left (negative = right)."""
    return center + d * normals


def centerline(
    origin, heading: float, curves: list[tuple[float, float, float]], s0: float, s1: float, step: float = 1.0
) -> np.ndarray:
    """Centreline (N, 2) through `origin` at s = 0 with `heading` there, sampled every `step` m on [s0, s1].

    curves: (s_start, s_end, curvature 1/m) intervals; the curvature is 0 elsewhere (heading integrated
    numerically; paint and GT both come from this polyline, so its exactness does not matter).
    """
    s = np.arange(s0, s1 + 1e-9, step)
    kappa = np.zeros_like(s)
    for a, b, k in curves:
        kappa[(s >= a) & (s < b)] = k
    i0 = int(np.argmin(np.abs(s)))
    dtheta = np.concatenate([[0.0], 0.5 * (kappa[1:] + kappa[:-1]) * np.diff(s)])
    theta = np.cumsum(dtheta)
    theta = heading + theta - theta[i0]
    dx = np.concatenate([[0.0], 0.5 * (np.cos(theta[1:]) + np.cos(theta[:-1])) * np.diff(s)])
    dy = np.concatenate([[0.0], 0.5 * (np.sin(theta[1:]) + np.sin(theta[:-1])) * np.diff(s)])
    pts = np.stack([np.cumsum(dx), np.cumsum(dy)], axis=1)
    return pts - pts[i0] + np.asarray(origin, dtype=np.float64)


def random_curves(rng) -> list[tuple[float, float, float]]:
    """Zero to two constant-curvature stretches (radius 60-500 m, at most ~75 degrees of turn each)."""
    curves = []
    for side in (-1, 1):
        if rng.random() < 0.55:
            radius = float(rng.uniform(60.0, 500.0))
            k = float(rng.choice([-1, 1])) / radius
            length = min(ROAD_HALF_LENGTH, radius * math.radians(float(rng.uniform(20, 75))))
            start = float(rng.uniform(-30.0, 50.0))
            a, b = (start, start + length) if side > 0 else (-start - length, -start)
            curves.append((a, b, k))
    return curves


# ---------------------------------------------------------------- scene model


@dataclass
class Stripe:
    """A painted line: `offset` metres left of the road centreline, width, colour, optional dash pattern."""

    offset: float
    width: float
    color: str
    dash: tuple[float, float] | None = None  # (paint, gap) metres
    phase: float = 0.0


@dataclass
class Marking:
    """One GT divider (at `offset`) and the stripes that paint it."""

    offset: float
    kind: str  # "road_divider" | "lane_divider"
    stripes: list[Stripe]


@dataclass
class Road:
    center: np.ndarray  # (N, 2) ego metres, 1 m steps
    right_widths: list[float]  # lanes right of the centreline (direction of travel = polyline order)
    left_widths: list[float]
    median: str  # "none" | "double_yellow" | "dashed_yellow" | "island"
    median_width: float = 0.0
    traffic_right: bool = True
    markings: list[Marking] = field(default_factory=list)
    normals: np.ndarray = None

    def __post_init__(self):
        self.normals = polyline_normals(self.center)

    @property
    def half_median(self) -> float:
        return self.median_width / 2 if self.median == "island" else 0.0

    @property
    def left_edge(self) -> float:
        return self.half_median + sum(self.left_widths)

    @property
    def right_edge(self) -> float:
        return -(self.half_median + sum(self.right_widths))

    def line(self, d: float) -> LineString:
        return LineString(offset_polyline(self.center, self.normals, d))

    def band(self, d_right: float, d_left: float) -> Polygon:
        left = offset_polyline(self.center, self.normals, d_left)
        right = offset_polyline(self.center, self.normals, d_right)
        return Polygon(np.concatenate([left, right[::-1]])).buffer(0)

    def footprint(self) -> Polygon:
        return self.band(self.right_edge, self.left_edge)

    def island(self) -> Polygon | None:
        if self.median != "island":
            return None
        return self.band(-self.half_median, self.half_median)

    def lane_centers(self) -> list[tuple[float, int]]:
        """(offset, direction) of each lane centre: direction +1 along the polyline, -1 against it.

        Right-hand traffic: the lanes right of the centreline run along the polyline; left-hand: against it.
        One-way roads run along the polyline.
        """
        right_dir = 1 if (self.traffic_right or self.median == "oneway") else -1
        left_dir = 1 if self.median == "oneway" else -right_dir
        out, d = [], -self.half_median
        for w in self.right_widths:
            out.append((d - w / 2, right_dir))
            d -= w
        d = self.half_median
        for w in self.left_widths:
            out.append((d + w / 2, left_dir))
            d += w
        return out


@dataclass
class Box3D:
    """An upright box on the ground: centre (x, y), yaw, length, width, height, z of its bottom, RGB colour."""

    x: float
    y: float
    yaw: float
    length: float
    width: float
    height: float
    color: tuple[int, int, int]
    z0: float = 0.0

    def footprint(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hl, hw = self.length / 2, self.width / 2
        loc = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        return loc @ np.array([[c, s], [-s, c]]) + [self.x, self.y]


@dataclass
class Scene:
    roads: list[Road]
    area: object  # shapely road area (drivable), ego frame
    islands: list
    dividers: list  # GT: list of (kind, LineString) after cuts
    paint: list  # list of (LineString, Stripe) after cuts
    crossings: list  # shapely Polygons
    crossing_dirs: list  # unit road tangent (x, y) at each crossing: zebra bars run along it
    boxes: list[Box3D]
    style: dict
    meta: dict


def _random_marking_layout(rng, road: Road) -> None:
    """Fill road.markings: centre marking and lane dividers (dashed or solid white)."""
    dash = (float(rng.uniform(2.0, 4.0)), float(rng.uniform(4.0, 9.0)))
    width = float(rng.uniform(0.12, 0.2))
    lane_solid = rng.random() < 0.1
    for side, widths in ((-1, road.right_widths), (1, road.left_widths)):
        d = road.half_median
        for w in widths[:-1]:
            d += w
            stripe = Stripe(0.0, width, WHITE, None if lane_solid else dash, float(rng.uniform(0, 10)))
            road.markings.append(Marking(side * d, "lane_divider", [stripe]))
    if road.median == "double_yellow":
        gap = float(rng.uniform(0.08, 0.18))
        w = float(rng.uniform(0.1, 0.15))
        stripes = [Stripe(+(gap + w) / 2, w, YELLOW), Stripe(-(gap + w) / 2, w, YELLOW)]
        road.markings.insert(0, Marking(0.0, "road_divider", stripes))
    elif road.median == "dashed_yellow":
        road.markings.insert(0, Marking(0.0, "road_divider", [Stripe(0.0, width, YELLOW, dash, 0.0)]))
    elif road.median == "solid_white":
        road.markings.insert(0, Marking(0.0, "road_divider", [Stripe(0.0, width, WHITE)]))


def _random_layout(rng, two_way_p: float = 0.8) -> dict:
    """Lane widths (3.0-3.8 m) per side and the centre treatment of one road."""
    lane_w = float(rng.uniform(3.0, 3.8))

    def width():
        return float(np.clip(lane_w + rng.normal(0, 0.1), 3.0, 3.8))

    if rng.random() < two_way_p:
        n = int(rng.choice([1, 1, 2, 2, 3, 4]))
        m = n if rng.random() < 0.8 else max(1, n + int(rng.choice([-1, 1])))
        p = [0.4, 0.2, 0.1, 0.3] if n >= 2 else [0.55, 0.3, 0.1, 0.05]
        median = str(rng.choice(["double_yellow", "dashed_yellow", "solid_white", "island"], p=p))
        return {
            "right_widths": [width() for _ in range(n)],
            "left_widths": [width() for _ in range(m)],
            "median": median,
            "median_width": float(rng.uniform(1.0, 4.0)),
        }
    n = int(rng.choice([1, 2, 2, 3, 4]))
    k = int(rng.integers(0, n))  # lanes left of the centreline (the centreline is then a lane divider)
    return {
        "right_widths": [width() for _ in range(n - k)],
        "left_widths": [width() for _ in range(k)],
        "median": "oneway",
        "median_width": 0.0,
    }


def _oneway_center_marking(rng, road: Road):
    if road.median == "oneway" and road.left_widths and road.right_widths:
        dash = (float(rng.uniform(2.0, 4.0)), float(rng.uniform(4.0, 9.0)))
        road.markings.insert(0, Marking(0.0, "lane_divider", [Stripe(0.0, 0.15, WHITE, dash, 0.0)]))


def _arm_crossing(road: Road, zone, outward: int, gap: float, width: float):
    """A crossing band across `road` just outside `zone` on the side `outward` (+1 = along, -1 = against)."""
    inside = shapely.contains_xy(zone, road.center[:, 0], road.center[:, 1])
    idx = np.nonzero(inside)[0]
    if len(idx) == 0:
        return None
    i_edge = idx[-1] if outward > 0 else idx[0]
    i0 = i_edge + outward * int(round(gap))
    i1 = i0 + outward * max(2, int(round(width)))
    if not (0 <= min(i0, i1) and max(i0, i1) < len(road.center)):
        return None
    a, b = sorted((i0, i1))
    D = max(road.left_edge, -road.right_edge) + 3.0
    cut = Polygon(
        [
            road.center[a] + D * road.normals[a],
            road.center[b] + D * road.normals[b],
            road.center[b] - D * road.normals[b],
            road.center[a] - D * road.normals[a],
        ]
    )
    poly = cut.intersection(road.footprint())
    if poly.geom_type != "Polygon" or poly.area <= 1.0:
        return None
    return poly, _tangent(road, (a + b) // 2)


def _tangent(road: Road, i: int) -> tuple[float, float]:
    t = road.center[min(i + 1, len(road.center) - 1)] - road.center[max(i - 1, 0)]
    t = t / np.linalg.norm(t)
    return (float(t[0]), float(t[1]))


def _mid_crossing(rng, road: Road):
    i = int(np.argmin(np.linalg.norm(road.center, axis=1))) + int(rng.integers(-55, 56))
    w = int(rng.integers(3, 6))
    if i < 1 or i + w >= len(road.center):
        return None
    D = max(road.left_edge, -road.right_edge)
    cut = Polygon(
        [
            road.center[i] + (D + 3) * road.normals[i],
            road.center[i + w] + (D + 3) * road.normals[i + w],
            road.center[i + w] - (D + 3) * road.normals[i + w],
            road.center[i] - (D + 3) * road.normals[i],
        ]
    )
    poly = cut.intersection(road.footprint())
    if poly.geom_type != "Polygon" or poly.area <= 1.0:
        return None
    return poly, _tangent(road, i + w // 2)


def _place_vehicles(rng, roads, area, n: int) -> list[Box3D]:
    boxes, taken = [], [box(-3.0, -1.6, 5.5, 1.6)]  # the ego itself
    for _ in range(n * 4):
        if len(boxes) >= n:
            break
        road = roads[int(rng.integers(0, len(roads)))]
        lanes = road.lane_centers()
        parked = rng.random() < 0.2
        if parked:
            side = rng.choice([-1, 1])
            d = (road.left_edge - 1.1) if side > 0 else (road.right_edge + 1.1)
            direction = 1
        else:
            d, direction = lanes[int(rng.integers(0, len(lanes)))]
        i = int(
            np.clip(np.argmin(np.linalg.norm(road.center, axis=1)) + rng.integers(-80, 81), 1, len(road.center) - 2)
        )
        p = road.center[i] + d * road.normals[i]
        t = road.center[i + 1] - road.center[i - 1]
        yaw = math.atan2(t[1], t[0]) + (0.0 if direction > 0 else math.pi) + float(rng.normal(0, 0.03))
        truck = rng.random() < 0.15
        length = float(rng.uniform(7.0, 12.0) if truck else rng.uniform(3.8, 5.2))
        width = float(rng.uniform(2.3, 2.6) if truck else rng.uniform(1.7, 2.0))
        height = float(rng.uniform(2.8, 3.6) if truck else rng.uniform(1.4, 1.9))
        color = tuple(
            int(c) for c in (rng.integers(20, 235, 3) if rng.random() < 0.6 else np.full(3, rng.integers(20, 240)))
        )
        b = Box3D(float(p[0]), float(p[1]), yaw, length, width, height, color)
        fp = Polygon(b.footprint())
        if any(fp.buffer(0.5).intersects(o) for o in taken) or not area.contains(fp.centroid):
            continue
        taken.append(fp)
        boxes.append(b)
    return boxes


def _place_buildings(rng, road: Road, area, outer: float) -> list[Box3D]:
    """Buildings along the main road, set back beyond the sidewalk."""
    boxes = []
    i_ego = int(np.argmin(np.linalg.norm(road.center, axis=1)))
    for side in (-1, 1):
        i = i_ego - 120 + int(rng.integers(0, 20))
        while i < i_ego + 120 and i < len(road.center) - 2:
            length = float(rng.uniform(8, 30))
            j = min(len(road.center) - 2, i + int(length / 2))
            edge = road.left_edge if side > 0 else road.right_edge
            depth = float(rng.uniform(8, 20))
            d = edge + side * (outer + float(rng.uniform(2.0, 12.0)) + depth / 2)
            p = road.center[j] + d * road.normals[j]
            t = road.center[j + 1] - road.center[j - 1]
            g = int(rng.integers(90, 220))
            color = (g + int(rng.integers(-20, 21)), g, g - int(rng.integers(0, 30)))
            b = Box3D(
                float(p[0]),
                float(p[1]),
                math.atan2(t[1], t[0]),
                length,
                depth,
                float(rng.uniform(4, 22)),
                tuple(int(np.clip(c, 0, 255)) for c in color),
            )
            if not Polygon(b.footprint()).buffer(1.0).intersects(area):
                boxes.append(b)
            i += int(length + rng.uniform(2, 15))
    return boxes


def _main_road(rng) -> Road:
    """The main road: its traffic side, layout and a centreline placed so the ego sits in one of its lanes."""
    traffic_right = rng.random() < 0.5  # Boston drives on the right, Singapore on the left
    layout = _random_layout(rng)
    probe = Road(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]), traffic_right=traffic_right, **layout)
    # the ego sits in one lane of the main road, roughly aligned with it; place the centreline accordingly
    d_ego, direction = probe.lane_centers()[int(rng.integers(0, len(probe.lane_centers())))]
    d_ego += float(rng.normal(0, 0.25))
    heading = float(rng.normal(0, math.radians(2.5))) + (0.0 if direction > 0 else math.pi)
    origin = -d_ego * np.array([-math.sin(heading), math.cos(heading)])
    center = centerline(origin, heading, random_curves(rng), -ROAD_HALF_LENGTH, ROAD_HALF_LENGTH)
    return Road(center, traffic_right=traffic_right, **layout)


def _cross_road(rng, main: Road) -> tuple[Road, bool]:
    """The crossing road of a junction near the ego (a T when it starts at the main road); returns (road, tee)."""
    i_ego = int(np.argmin(np.linalg.norm(main.center, axis=1)))
    ic = int(np.clip(i_ego + rng.integers(-75, 76), 5, len(main.center) - 6))
    t = main.center[ic + 1] - main.center[ic - 1]
    turn = float(rng.choice([-1, 1])) * float(rng.uniform(math.radians(60), math.radians(120)))
    tee = rng.random() < 0.35
    s0 = 0.0 if tee else -ROAD_HALF_LENGTH
    cross_c = centerline(main.center[ic], math.atan2(t[1], t[0]) + turn, [], s0, ROAD_HALF_LENGTH)
    return Road(cross_c, traffic_right=main.traffic_right, **_random_layout(rng, two_way_p=0.85)), tee


def _road_area(rng, roads: list[Road], junction: bool, meta: dict):
    """The drivable area (rounded corners at a junction, islands cut out); returns (area, islands, zone).

    `zone` is the junction's box (None without a junction), where islands and markings stop.
    """
    footprints = [r.footprint() for r in roads]
    union = unary_union(footprints)
    zone = None
    if junction:
        corner = float(rng.uniform(4.0, 12.0))
        union = union.buffer(corner, join_style="round", quad_segs=6).buffer(-corner, join_style="round", quad_segs=6)
        zone = footprints[0].intersection(footprints[1]).buffer(corner + 1.0)
        meta["corner_radius"] = round(corner, 2)
    islands = []
    for r in roads:
        isl = r.island()
        if isl is None:
            continue
        if zone is not None:
            isl = isl.difference(zone.buffer(float(rng.uniform(0.5, 3.0))))
        islands.extend(g for g in getattr(isl, "geoms", [isl]) if g.area > 1.0)
    area = union.difference(unary_union(islands)) if islands else union
    return area, islands, zone


def _random_crossings(rng, roads: list[Road], zone) -> tuple[list, list]:
    """Pedestrian crossings: on the arms of a junction, or at most one across the main road; (polygons, dirs)."""
    crossings = []
    if zone is not None:
        for r in roads:
            for outward in (1, -1):
                if rng.random() < 0.7:
                    c = _arm_crossing(r, zone, outward, float(rng.uniform(0.5, 3.0)), float(rng.uniform(3.0, 5.5)))
                    if c is not None:
                        crossings.append(c)
    elif rng.random() < 0.45:
        c = _mid_crossing(rng, roads[0])
        if c is not None:
            crossings.append(c)
    return [p for p, _ in crossings], [d for _, d in crossings]


def _dividers_and_paint(rng, roads: list[Road], zone, crossings: list, islands: list) -> tuple[list, list]:
    """GT dividers (kind, line) and painted stripes (line, stripe), both cut at the junction, crossings, islands."""
    cut = zone
    if crossings:
        cc = unary_union(crossings).buffer(float(rng.uniform(0.3, 1.5)))
        cut = cc if cut is None else cut.union(cc)
    if islands:
        cut_isl = unary_union(islands)
        cut = cut_isl if cut is None else cut.union(cut_isl)
    dividers, paint = [], []
    for kind in ("road_divider", "lane_divider"):
        for r in roads:
            for m in r.markings:
                if m.kind != kind:
                    continue
                gt = r.line(m.offset)
                if cut is not None:
                    gt = gt.difference(cut)
                if gt.is_empty:
                    continue
                dividers.append((kind, gt))
                for s in m.stripes:
                    line = r.line(m.offset + s.offset)
                    if cut is not None:
                        line = line.difference(cut)
                    paint.append((line, s))
    return dividers, paint


def _boxes_and_style(rng, roads: list[Road], area) -> tuple[list, list, dict]:
    """Parked vehicles, roadside buildings and the look of the roadside; returns (vehicles, buildings, style)."""
    vehicles = _place_vehicles(rng, roads, area, int(rng.integers(0, 10)))
    sidewalk = float(rng.uniform(1.5, 5.0))
    surround = str(rng.choice(["sidewalk", "sidewalk", "grass", "dirt"]))
    buildings = _place_buildings(rng, roads[0], area, sidewalk) if surround == "sidewalk" and rng.random() < 0.5 else []
    style = {"sidewalk_width": sidewalk, "surround": surround, "curb": surround == "sidewalk"}
    return vehicles, buildings, style


def random_scene(rng: np.random.Generator) -> Scene:
    """Draw one scene around the ego (ego frame), stage by stage (each stage draws from `rng` in turn)."""
    main = _main_road(rng)
    roads = [main]
    junction = rng.random() < 0.45
    meta = {
        "traffic": "right" if main.traffic_right else "left",
        "junction": junction,
        "lanes": [len(main.right_widths), len(main.left_widths)],
        "median": main.median,
    }
    if junction:
        cross, meta["tee"] = _cross_road(rng, main)
        roads.append(cross)
    for r in roads:
        _random_marking_layout(rng, r)
        _oneway_center_marking(rng, r)
    area, islands, zone = _road_area(rng, roads, junction, meta)
    crossings, crossing_dirs = _random_crossings(rng, roads, zone)
    dividers, paint = _dividers_and_paint(rng, roads, zone, crossings, islands)
    vehicles, buildings, style = _boxes_and_style(rng, roads, area)
    meta.update(
        {
            "vehicles": len(vehicles),
            "buildings": len(buildings),
            "crossings": len(crossings),
            "surround": style["surround"],
        }
    )
    style["crossing_style"] = str(rng.choice(["zebra", "zebra", "zebra", "ladder"]))
    return Scene(roads, area, islands, dividers, paint, crossings, crossing_dirs, vehicles + buildings, style, meta)


# ---------------------------------------------------------------- ground truth and cameras


def scene_vectors(scene: Scene, x_range, y_range) -> list[dict]:
    """GT vectors in the ego frame, MapTR rules (dividers, crossings, boundaries)."""
    return extract_vectors([g for _, g in scene.dividers], scene.crossings, [scene.area], x_range, y_range)


def scene_drivable_png(scene: Scene, x_range, y_range, resolution: float = 0.15) -> np.ndarray:
    return rasterize_polygons_png([scene.area.intersection(range_box(x_range, y_range))], x_range, y_range, resolution)


def rig_cameras(rng: np.random.Generator | None, image_size=(1600, 900), jitter: bool = False) -> dict:
    """The real n015 rig scaled to `image_size` (W, H); with jitter, small per-camera pose/focal perturbations.

    Returns {camera: {"intrinsics": 3x3 list, "sensor2ego": {"translation", "rotation"}}} (camera -> ego).
    """
    rig = nuscenes_rig()
    W0, H0 = rig["image_size"]
    sx, sy = image_size[0] / W0, image_size[1] / H0
    out = {}
    for cam in CAMERA_ORDER:
        c = rig["cameras"][cam]
        K = np.array(c["intrinsics"], dtype=np.float64)
        t = np.array(c["sensor2ego"]["translation"], dtype=np.float64)
        q = np.array(c["sensor2ego"]["rotation"], dtype=np.float64)
        if jitter and rng is not None:
            ang = rng.normal(0, math.radians(0.4), 3)
            Rz = _rot_xyz(*ang)
            q = rot_to_quat(Rz @ quat_to_rot(q))
            t = t + rng.normal(0, 0.02, 3)
            K[0, 0] *= 1 + rng.normal(0, 0.01)
            K[1, 1] = K[0, 0]
            K[:2, 2] += rng.normal(0, 4.0, 2)
        K = np.diag([sx, sy, 1.0]) @ K
        out[cam] = {
            "intrinsics": K.tolist(),
            "sensor2ego": {"translation": t.tolist(), "rotation": list(map(float, q))},
        }
    return out


def make_sample(
    seed: int,
    index: int,
    image_size=(1600, 900),
    jitter: bool = False,
    x_range=(-60.0, 60.0),
    y_range=(-15.0, 15.0),
    style: str = "clean",
    effects=None,
) -> dict:
    """Generate sample `index` of `seed` (deterministic): images, calibration, GT vectors, drivable PNG array.

    Returns {"sample_id", "images" [6 uint8 (H, W, 3)] in CAMERA_ORDER, "cameras" {name: calibration},
    "vectors" (ego frame), "drivable" uint8 PNG array (0/255, forward up), "meta"}.
    A layout that the geometry library cannot process (rare) is redrawn from a sub-stream of (seed, index), so
    the sample stays deterministic and `synth` does not stop on it.
    `style` "rich" / "distractors" adds the effect families `effects` (rich_effects.resolve_effects) from the
    sample's separate effects stream: the ground truth and the clean parts stay the clean sample's, except that
    "distractors" removes the dividers (paint and ground truth). "jpeg_quality" is the quality to store each image at.
    `image_size` (W, H) or a synth_render.RenderView (training resolution: only the rows from `row0`, supersampled):
    the scene, cameras and ground truth do not depend on it, only the pixels do.
    """
    from scalablemap.data.rich_effects import resolve_effects

    effects = resolve_effects(style, None if effects is None else tuple(effects))
    from shapely.errors import ShapelyError

    attempts, last = 4, None
    for attempt in range(attempts):
        try:
            return _make_sample(seed, index, attempt, image_size, jitter, x_range, y_range, style, effects)
        except ShapelyError as e:  # a degenerate layout GEOS cannot process: draw another, still deterministic
            last = e
    raise RuntimeError(f"sample {index} of seed {seed}: no valid layout in {attempts} attempts ({last})") from last


def _make_sample(seed, index, attempt, image_size, jitter, x_range, y_range, style="clean", effects=()) -> dict:
    from scalablemap.data.synth_render import as_view, render_scene

    # Attempt 0 is the sample's own stream; later attempts (rare geometry failures only) use sub-streams.
    rng = np.random.default_rng([int(seed), int(index)] + ([attempt] if attempt else []))
    scene = random_scene(rng)
    if style == "distractors":  # no dividers at all: neither painted nor in the ground truth
        scene = replace(scene, dividers=[], paint=[])
    cameras = rig_cameras(rng, as_view(image_size).size, jitter)
    meta = {"generator": "scalablemap.synth", "seed": int(seed), "index": int(index), **scene.meta}
    if style == "clean":
        images, quality = render_scene(scene, cameras, image_size, rng), [90] * len(cameras)
    else:
        from scalablemap.data.rich_render import render_rich_scene

        images, quality, info = render_rich_scene(scene, cameras, image_size, rng, [seed, index, attempt], effects)
        meta.update({"scene_style": style, "effects": list(effects), **info})
    if attempt:
        meta["layout_attempt"] = attempt
    return {
        "sample_id": f"synth-{seed}-{index:06d}",
        "images": images,
        "cameras": cameras,
        "vectors": scene_vectors(scene, x_range, y_range),
        "drivable": scene_drivable_png(scene, x_range, y_range),
        "meta": meta,
        "jpeg_quality": quality,
    }


def _rot_xyz(a, b, c) -> np.ndarray:
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


__all__ = [
    "Box3D",
    "Road",
    "Scene",
    "centerline",
    "make_sample",
    "random_scene",
    "rig_cameras",
    "scene_drivable_png",
    "scene_vectors",
]
