"""One frame of a town drive: the town's geometry moved into the ego frame at the frame's true pose, its ground
truth (gt.extract_vectors, the same rules and range as `synth`) and its six camera images.

Ego frame: nuScenes (x forward, y left, z up, metres, origin at the rear axle on the ground); the town is in the
map frame (x east, y north, metres). The cameras reuse synth_render: the ground is drawn into the same label
rasters (fine 0.05 m, coarse 0.25 m), coloured with the same palettes and warped into each camera by
`render_camera`; boxes (buildings, parked cars) are drawn by it too. Only what lies within `CLIP_HALF` metres of
the ego (a square along its axes) is moved and drawn. The ground raster differs from a synth scene's in one
respect: a town's road area has holes (the blocks), which keep the sidewalk and the ground beyond it.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import shapely
from PIL import Image, ImageDraw
from shapely.geometry import box
from shapely.ops import unary_union

from scalablemap.data.gt import extract_vectors, rasterize_polygons_png
from scalablemap.data.synth import Box3D, Scene, rig_cameras
from scalablemap.data.synth_render import (
    ASPHALT,
    BG,
    COARSE,
    CURB,
    FINE,
    ISLAND,
    SHADOW,
    SIDEWALK,
    WHITE,
    YELLOW,
    as_view,
    ground_colours,
    random_palette,
    render_camera,
)
from scalablemap.data.town_drives import window

CLIP_HALF = 205.0  # metres: what is drawn around the ego (the coarse raster covers +-200 m)


class _Cache:
    """Per-town derived geometry in the map frame (sidewalk and kerb outlines, search trees)."""

    def __init__(self, town):
        sw = town.plan.style["sidewalk_width"]
        full = unary_union([town.world_area] + town.islands)
        self.sidewalk = full.buffer(sw, quad_segs=4)
        self.curb = town.world_area.buffer(0.25, quad_segs=4)
        isl = unary_union(town.islands) if town.islands else None
        self.island_in = isl.buffer(-0.25) if isl is not None else None
        self.islands = isl
        self.paint = shapely.STRtree([p for p, _ in town.paint])
        self.paint_labels = np.array([WHITE if c == "white" else YELLOW for _, c in town.paint])
        self.zebras = shapely.STRtree(town.zebras) if town.zebras else None
        self.elements = shapely.STRtree([e.geom for e in town.elements])
        self.box_xy = np.array([(b.x, b.y) for b in town.boxes]).reshape(-1, 2)


_CACHES: dict[int, tuple[object, _Cache]] = {}


def _cache(town) -> _Cache:
    hit = _CACHES.get(id(town))
    if hit is None or hit[0] is not town:
        _CACHES.clear()
        hit = (town, _Cache(town))
        _CACHES[id(town)] = hit
    return hit[1]


def prepare(town) -> None:
    """Build the town's derived geometry now (before worker processes fork, so they share it)."""
    _cache(town)


def to_ego(geom, x: float, y: float, yaw: float):
    """Map-frame geometry (or an array of them) -> the ego frame of pose (x, y, yaw)."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])  # ego -> map

    def fn(p):
        return (p - (x, y)) @ R

    return shapely.transform(geom, fn)


def _clip_to_ego(geom, clip, pose):
    if geom is None:
        return None
    g = geom.intersection(clip)
    return None if g.is_empty else to_ego(g, *pose)


def frame_vectors(town, pose, x_range=(-60.0, 60.0), y_range=(-15.0, 15.0)) -> list[dict]:
    """The frame's GT vectors (ego frame) cut from the town's truth at the true `pose` = (x, y, yaw)."""
    win = window(*pose, x_range, y_range).buffer(2.0, join_style="mitre")
    cache = _cache(town)
    idx = sorted(cache.elements.query(win))
    els = [town.elements[i] for i in idx]
    divs = [to_ego(e.geom, *pose) for e in els if e.category == "divider"]
    xs = [to_ego(e.geom, *pose) for e in els if e.category == "ped_crossing"]
    area = _clip_to_ego(town.truth_area, win.buffer(3.0, join_style="mitre"), pose)
    return extract_vectors(divs, xs, [area] if area is not None else [], x_range, y_range)


def frame_drivable(town, pose, x_range=(-60.0, 60.0), y_range=(-15.0, 15.0), resolution: float = 0.15):
    """The frame's drivable PNG array (synth's convention) from the town's truth road area."""
    win = window(*pose, x_range, y_range).buffer(2.0, join_style="mitre")
    area = _clip_to_ego(town.truth_area, win, pose)
    return rasterize_polygons_png([area] if area is not None else [], x_range, y_range, resolution)


def _px(spec, coords):
    c = np.asarray(coords, dtype=np.float64)[:, :2]
    cols = (spec["y"][1] - c[:, 1]) / spec["res"] - 0.5
    rows = (spec["x"][1] - c[:, 0]) / spec["res"] - 0.5
    return list(zip(cols.tolist(), rows.tolist()))


def _polys(geom):
    if geom is None or geom.is_empty:
        return []
    if geom.geom_type == "Polygon":
        return [geom]
    return [p for g in getattr(geom, "geoms", []) for p in _polys(g)]


def _fill(img, spec, geom, label: int) -> None:
    """Fill polygons with `label`, leaving their holes as they are."""
    draw = ImageDraw.Draw(img)
    for p in _polys(geom):
        if not p.interiors:
            draw.polygon(_px(spec, p.exterior.coords), fill=label)
            continue
        mask = Image.new("1", img.size, 0)
        md = ImageDraw.Draw(mask)
        md.polygon(_px(spec, p.exterior.coords), fill=1)
        for h in p.interiors:
            md.polygon(_px(spec, h.coords), fill=0)
        img.paste(label, mask=mask)


def _label_rasters(parts) -> tuple[np.ndarray, np.ndarray]:
    out = []
    for spec in (FINE, COARSE):
        w = int(round((spec["y"][1] - spec["y"][0]) / spec["res"]))
        h = int(round((spec["x"][1] - spec["x"][0]) / spec["res"]))
        bounds = box(spec["x"][0] - 2, spec["y"][0] - 2, spec["x"][1] + 2, spec["y"][1] + 2)
        img = Image.new("L", (w, h), BG)

        def clip(g, bounds=bounds):
            return None if g is None else shapely.make_valid(g).intersection(bounds)

        _fill(img, spec, clip(parts["sidewalk"]), SIDEWALK)
        _fill(img, spec, clip(parts["curb"]), CURB)
        _fill(img, spec, clip(parts["area"]), ASPHALT)
        _fill(img, spec, clip(parts["islands"]), CURB)
        _fill(img, spec, clip(parts["island_in"]), ISLAND)
        draw = ImageDraw.Draw(img)
        for poly, label in parts["paint"]:
            for p in _polys(poly):
                if p.intersects(bounds):
                    draw.polygon(_px(spec, p.exterior.coords), fill=int(label))
        for z in parts["zebras"]:
            for p in _polys(z):
                draw.polygon(_px(spec, p.exterior.coords), fill=WHITE)
        for b in parts["boxes"]:
            if b.height < 4.0:
                draw.polygon(_px(spec, shapely.Polygon(b.footprint()).buffer(0.25).exterior.coords), fill=SHADOW)
        out.append(np.asarray(img))
    return out[0], out[1]


def frame_parts(town, pose) -> dict:
    """The town's ground and boxes within CLIP_HALF of the ego, in the ego frame of `pose` = (x, y, yaw)."""
    cache = _cache(town)
    clip = window(*pose, (-CLIP_HALF, CLIP_HALF), (-CLIP_HALF, CLIP_HALF))
    idx = sorted(cache.paint.query(clip))
    paint = to_ego(np.array([town.paint[i][0] for i in idx], dtype=object), *pose) if idx else []
    zidx = sorted(cache.zebras.query(clip)) if cache.zebras is not None else []
    zebras = list(to_ego(np.array([town.zebras[i] for i in zidx], dtype=object), *pose)) if zidx else []
    x, y, yaw = pose
    near = np.nonzero(np.abs(cache.box_xy - (x, y)).max(axis=1) < CLIP_HALF * 1.2)[0] if len(cache.box_xy) else []
    c, s = math.cos(yaw), math.sin(yaw)
    boxes = []
    for i in near:
        b = town.boxes[int(i)]
        dx, dy = b.x - x, b.y - y
        boxes.append(Box3D(c * dx + s * dy, -s * dx + c * dy, b.yaw - yaw, b.length, b.width, b.height, b.color, b.z0))
    return {
        "sidewalk": _clip_to_ego(cache.sidewalk, clip, pose),
        "curb": _clip_to_ego(cache.curb, clip, pose),
        "area": _clip_to_ego(town.world_area, clip, pose),
        "islands": _clip_to_ego(cache.islands, clip, pose),
        "island_in": _clip_to_ego(cache.island_in, clip, pose),
        "paint": list(zip(paint, cache.paint_labels[idx].tolist())) if idx else [],
        "zebras": zebras,
        "boxes": boxes,
    }


@lru_cache(maxsize=8)
def cameras(image_size: tuple[int, int]) -> dict:
    """The real rig (n015) scaled to `image_size`, no jitter: every frame of a town uses it."""
    return rig_cameras(None, image_size, jitter=False)


def frame_look(town, rng):
    """The palette (light, colours, sky, haze) of one frame, drawn from the frame's own stream as synth draws one
    per sample, so a town's frames cover the looks the default model was trained on."""
    style_only = Scene([], None, [], [], [], [], [], [], town.plan.style, {})
    return random_palette(rng, style_only)


def render_frame(town, pose, image_size, rng, look=None) -> list[np.ndarray]:
    """The six camera images (CAMERA_ORDER, uint8 RGB) of the frame at the true `pose` = (x, y, yaw); `look`
    (a synth palette) defaults to one drawn from `rng` (frame_look)."""
    look = frame_look(town, rng) if look is None else look
    parts = frame_parts(town, pose)
    fine, coarse = _label_rasters(parts)
    cams = cameras(as_view(image_size).size)
    fine, coarse = ground_colours(fine, coarse, look, image_size, len(cams))
    return [render_camera(cam, image_size, fine, coarse, parts["boxes"], look, rng) for cam in cams.values()]


def frame_roads(town, pose, reach: float = 130.0) -> tuple[list, list]:
    """(roads, crossings) near the ego in the ego frame of `pose`: the streets' synth.Road centrelines moved into
    the ego frame (for placing traffic and paint) and the painted crossings' polygons."""
    from dataclasses import replace

    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])  # ego -> map; rows @ R maps map offsets into the ego frame
    roads = []
    for st in town.plan.streets:
        centre = (st.road.center - (x, y)) @ R
        if len(centre) > 4 and np.linalg.norm(centre, axis=1).min() < reach:
            roads.append(replace(st.road, center=centre))
    clip = window(x, y, yaw, (-reach, reach), (-reach, reach))
    crossings = [to_ego(p, x, y, yaw) for p, _ in town.crossings if p.intersects(clip)]
    return roads, crossings


def render_frame_styled(town, pose, image_size, rng, style: str, effects, words):
    """The frame's images in a scene style (rich_effects): (images, JPEG qualities, info). The clean parts draw
    what `render_frame` draws from `rng`; the effects draw from the streams of `words` (the frame's seed words)."""
    if style == "clean":
        return render_frame(town, pose, image_size, rng), [90] * 6, {}
    from shapely.geometry import Polygon

    from scalablemap.data.rich_effects import effect_streams
    from scalablemap.data.rich_render import build_layer, render_layer

    look = frame_look(town, rng)
    parts = frame_parts(town, pose)
    fine, coarse = _label_rasters(parts)
    roads, crossings = frame_roads(town, pose)
    area = parts["area"] if parts["area"] is not None else Polygon()
    cams = cameras(as_view(image_size).size)
    layer = build_layer(
        effect_streams(words), effects, roads, area, crossings, parts["boxes"], town.plan.style, len(cams)
    )
    images, quality = render_layer(layer, fine, coarse, look, cams, image_size, rng)
    return images, quality, layer.info


__all__ = [
    "CLIP_HALF",
    "cameras",
    "frame_look",
    "frame_drivable",
    "frame_parts",
    "frame_vectors",
    "prepare",
    "frame_roads",
    "render_frame",
    "render_frame_styled",
    "to_ego",
]
