"""Rendering of a synthetic scene into the six cameras by inverse warping of the ground plane.

1. The scene's ground (grass / sidewalk / curb / asphalt / paint / shadows) is drawn with PIL into two label
   rasters in the ego frame: fine (0.05 m over x in [-64, 64], y in [-36, 36]) and coarse (0.25 m out to 200 m).
   Raster layout = the drivable-PNG convention: row 0 at the largest x, column 0 at the largest y.
2. Each camera pixel (u, v) is back-projected onto the ground z = 0: ray = R K^-1 [u, v, 1], depth
   lambda = -t_z / ray_z. Only pixels with depth >= Z_NEAR hit the ground (no behind-camera artefacts); they take
   the label of the fine raster when inside it, else of the coarse one, then a per-label colour, a BEV-anchored
   texture, distance haze. Other pixels show a sky gradient over a skyline silhouette.
3. Vehicles and buildings are upright boxes drawn with the painter's algorithm, faces clipped at the near plane
   before projection (draw.clip_polygon_near).
Pixel centres are at integer (u, v), as in PIL drawing and the GT overlays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import shapely
from PIL import Image, ImageDraw
from shapely.geometry import box

from scalablemap.data.draw import clip_polygon_near
from scalablemap.geometry import quat_to_rot

Z_NEAR = 0.5
FINE = {"res": 0.05, "x": (-64.0, 64.0), "y": (-36.0, 36.0)}
COARSE = {"res": 0.25, "x": (-200.0, 200.0), "y": (-200.0, 200.0)}
BG, SIDEWALK, CURB, ASPHALT, WHITE, YELLOW, ISLAND, SHADOW, PATCH = range(9)
NUM_LABELS = 9
TEX = 1024  # texture tile size (fine raster pixels)


# ---------------------------------------------------------------- fixed noise tiles (same in every process)


@lru_cache(maxsize=1)
def _texture_tile() -> np.ndarray:
    """(TEX, TEX) float32 multi-scale noise in about [-1, 1], from a fixed seed."""
    rng = np.random.default_rng(20231106)
    out = np.zeros((TEX, TEX), np.float32)
    for cell, amp in ((1, 0.55), (4, 0.3), (32, 0.35)):
        n = TEX // cell
        coarse = rng.standard_normal((n, n)).astype(np.float32)
        out += amp * np.kron(coarse, np.ones((cell, cell), np.float32))
    return out / 1.2


@lru_cache(maxsize=1)
def _sensor_noise() -> np.ndarray:
    """(1100, 1800, 3) float32 Gaussian sensor noise (sigma 3), cropped at random offsets per image."""
    rng = np.random.default_rng(77)
    return rng.standard_normal((1100, 1800, 3), dtype=np.float32) * np.float32(3.0)


# ---------------------------------------------------------------- label rasters


def _inside(b, outer) -> bool:
    return b[0] >= outer[0] and b[1] >= outer[1] and b[2] <= outer[2] and b[3] <= outer[3]


class _Canvas:
    """A PIL label raster covering x_range x y_range at `res` m/px (row 0 at x1, column 0 at y1)."""

    def __init__(self, spec):
        self.res = spec["res"]
        self.x1, self.y1 = spec["x"][1], spec["y"][1]
        self.h = int(round((spec["x"][1] - spec["x"][0]) / self.res))
        self.w = int(round((spec["y"][1] - spec["y"][0]) / self.res))
        self.box = (spec["x"][0] - 2, spec["y"][0] - 2, spec["x"][1] + 2, spec["y"][1] + 2)
        self.bounds = box(*self.box)
        self.img = Image.new("L", (self.w, self.h), BG)
        self.draw = ImageDraw.Draw(self.img)

    def _px(self, coords):
        c = np.asarray(coords, dtype=np.float64)[:, :2]
        cols = (self.y1 - c[:, 1]) / self.res - 0.5
        rows = (self.x1 - c[:, 0]) / self.res - 0.5
        return list(zip(cols.tolist(), rows.tolist()))

    def fill(self, geom, label: int, hole_label: int | None = None, clip: bool = True):
        if geom is None or geom.is_empty:
            return
        if clip and not _inside(geom.bounds, self.box):  # (inside the canvas: drawn as it is)
            try:
                geom = geom.intersection(self.bounds)
            except shapely.errors.GEOSException:
                # Unions and buffers of near-touching road pieces can come out self-touching by a rounding
                # error, and GEOS refuses to clip them; make_valid keeps the same area.
                geom = shapely.make_valid(geom).intersection(self.bounds)
        for g in getattr(geom, "geoms", [geom]):
            if g.geom_type == "Polygon" and not g.is_empty:
                self.draw.polygon(self._px(g.exterior.coords), fill=label)
                for hole in g.interiors:
                    self.draw.polygon(self._px(hole.coords), fill=label if hole_label is None else hole_label)
            elif hasattr(g, "geoms"):
                self.fill(g, label, hole_label, clip=False)

    def array(self) -> np.ndarray:
        return np.asarray(self.img)


def _dashes(line, dash, phase):
    """Sub-lines of `line` painted by a (paint, gap) dash pattern.

    Each piece is what shapely.ops.substring(line, a, b) gives (the points at a and b, GEOS-interpolated, and
    the vertices strictly between, by the same running sum of segment lengths), for all pieces of the line in
    one pass instead of one walk along the line per dash."""
    from shapely.geometry import LineString

    if dash is None:
        return [line]
    paint, gap = dash
    period = paint + gap
    spans, s = [], -(phase % period)
    L = line.length
    while s < L:
        a, b = max(s, 0.0), min(s + paint, L)
        if b - a > 0.05:
            spans.append((a, b))
        s += period
    if not spans:
        return []
    xy = shapely.get_coordinates(line)
    seg = np.sqrt(np.diff(xy[:, 0]) ** 2 + np.diff(xy[:, 1]) ** 2)
    at = np.concatenate([[0.0], np.cumsum(seg[:-1])])  # distance along the line of vertices 0..n-2
    ends = shapely.get_coordinates(shapely.line_interpolate_point(line, np.asarray(spans).ravel())).reshape(-1, 2, 2)
    out = []
    for (a, b), (p, q) in zip(spans, ends):
        lo, hi = np.searchsorted(at, a, side="right"), np.searchsorted(at, b, side="left")
        out.append(LineString(np.vstack([p[None], xy[lo:hi], q[None]])))
    return out


def _zebra(poly, tangent, style: str, rng_bar: float, rng_gap: float):
    """Paint polygons of a crossing: bars along the road tangent (zebra), or two edge lines (ladder)."""
    from shapely.affinity import rotate
    from shapely.geometry import MultiPolygon, Polygon

    ang = math.degrees(math.atan2(tangent[1], tangent[0]))
    c = poly.centroid
    local = rotate(poly, -ang, origin=c)  # road tangent -> +x
    x0, y0, x1, y1 = local.bounds
    bars = []
    if style == "zebra":
        y = y0 + 0.3
        while y < y1 - 0.3:
            bars.append(box(x0 - 1, y, x1 + 1, min(y + rng_bar, y1 - 0.3)))
            y += rng_bar + rng_gap
    else:
        w = 0.3
        bars = [box(x0 - 1, y0 - 1, x0 + w, y1 + 1), box(x1 - w, y0 - 1, x1 + 1, y1 + 1)]
    paint = MultiPolygon([b for b in bars if isinstance(b, Polygon)]).intersection(local)
    return rotate(paint, ang, origin=c)


def _marking_lines(paint):
    """(painted centre line, width, label) of every dash / solid line. Dash patterns restart at the start of
    every piece (a cut at a junction or crossing), so even a short divider piece starts with paint."""
    out = []
    for line, stripe in paint:
        label = YELLOW if stripe.color == "yellow" else WHITE
        for part in getattr(line, "geoms", [line]):
            if part.geom_type != "LineString" or part.is_empty:
                continue
            out.extend((d, stripe.width, label) for d in _dashes(part, stripe.dash, 0.0))
    return out


def scene_rasters(scene, rng) -> tuple[np.ndarray, np.ndarray]:
    """(fine, coarse) uint8 label rasters of the scene's ground."""
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    rasters = []
    islands = unary_union(scene.islands) if scene.islands else None
    patches = []
    for _ in range(int(rng.integers(0, 6))):
        cx, cy = rng.uniform(-60, 60), rng.uniform(-20, 20)
        w, h = rng.uniform(1, 8), rng.uniform(1, 4)
        patches.append(box(cx - w, cy - h, cx + w, cy + h).intersection(scene.area))
    bar, gap = float(rng.uniform(0.4, 0.6)), float(rng.uniform(0.45, 0.8))
    style = scene.style
    zebras = [_zebra(p, d, style["crossing_style"], bar, gap) for p, d in zip(scene.crossings, scene.crossing_dirs)]
    marks = _marking_lines(scene.paint)
    # the same shapes on both rasters: made once
    full = scene.area if islands is None else scene.area.union(islands)
    sidewalk = full.buffer(style["sidewalk_width"], quad_segs=4) if style["surround"] == "sidewalk" else None
    curb = scene.area.buffer(0.25, quad_segs=4) if style["curb"] else None
    island = islands.buffer(-0.25) if islands is not None and style["curb"] else None
    shadows = [Polygon(b.footprint()).buffer(0.25) for b in scene.boxes if b.height < 4.0]
    for spec in (FINE, COARSE):
        cv = _Canvas(spec)
        if sidewalk is not None:
            cv.fill(sidewalk, SIDEWALK)
        if curb is not None:
            cv.fill(curb, CURB)
        cv.fill(scene.area, ASPHALT, hole_label=CURB if style["curb"] else ISLAND)
        if island is not None:
            cv.fill(island, ISLAND)
        for p in patches:
            cv.fill(p, PATCH)
        minw = spec["res"] * 1.01  # keep thin lines visible on the coarse raster
        for line, width, label in marks:
            if line.intersects(cv.bounds):
                cv.fill(line.buffer(max(width, minw) / 2, cap_style="flat"), label)
        for z in zebras:
            cv.fill(z, WHITE)
        for shadow in shadows:  # vehicles cast a soft contact shadow
            cv.fill(shadow, SHADOW)
        rasters.append(cv.array())
    return rasters[0], rasters[1]


# ---------------------------------------------------------------- appearance


def random_palette(rng, scene) -> dict:
    """Per-label base colours (float RGB 0-255), texture amplitudes, lighting, sky, haze."""
    gain = float(rng.uniform(0.55, 1.25))
    tint = rng.uniform(0.92, 1.08, 3)
    asphalt = rng.uniform(55, 120) * np.array([1.0, 1.0, 1.0]) + rng.uniform(-6, 6, 3)
    surround = scene.style["surround"]
    bg = {
        "sidewalk": rng.uniform(80, 150) * np.array([0.85, 0.95, 0.7]),
        "grass": np.array([rng.uniform(50, 90), rng.uniform(80, 130), rng.uniform(30, 70)]),
        "dirt": np.array([rng.uniform(110, 160), rng.uniform(90, 130), rng.uniform(60, 100)]),
    }[surround]
    pal = np.zeros((NUM_LABELS, 3), np.float32)
    pal[BG] = bg
    pal[SIDEWALK] = rng.uniform(130, 200) * np.array([1.0, 0.98, 0.95])
    pal[CURB] = rng.uniform(150, 215) * np.array([1.0, 1.0, 1.0])
    pal[ASPHALT] = asphalt
    pal[WHITE] = rng.uniform(185, 245) * np.array([1.0, 1.0, 1.0])
    pal[YELLOW] = np.array([rng.uniform(190, 240), rng.uniform(150, 200), rng.uniform(20, 70)])
    pal[ISLAND] = pal[BG] if rng.random() < 0.5 else np.array([70, 110, 50])
    pal[SHADOW] = asphalt * 0.45
    pal[PATCH] = asphalt * rng.uniform(0.75, 1.25)
    paint_wear = rng.uniform(0.0, 0.5)  # faded markings
    pal[WHITE] = pal[WHITE] * (1 - paint_wear) + asphalt * paint_wear
    pal[YELLOW] = pal[YELLOW] * (1 - paint_wear) + asphalt * paint_wear
    amp = np.array([22, 12, 8, rng.uniform(4, 16), 10, 10, 18, 4, 8], np.float32)
    sky_top = np.array([rng.uniform(60, 140), rng.uniform(110, 170), rng.uniform(170, 240)])
    sky_low = sky_top * 0.4 + rng.uniform(170, 235) * 0.6
    prof = np.cumsum(rng.normal(0, 0.004, 720))
    prof = np.clip(0.02 + 0.06 * rng.random() + prof - prof.mean(), 0.0, 0.25).astype(np.float32)
    return {
        "pal": (pal * tint * gain).astype(np.float32),
        "amp": amp * gain,
        "sky_top": (sky_top * tint * min(gain * 1.1, 1.3)).astype(np.float32),
        "sky_low": (sky_low * tint * min(gain * 1.1, 1.3)).astype(np.float32),
        "skyline": prof,
        "skyline_color": (rng.uniform(40, 110, 3) * gain).astype(np.float32),
        "haze_dist": float(rng.uniform(120, 400)),
        "far": float(rng.uniform(150, 260)),
        "sun": np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.8, 1.5)]),
        "gain": gain,
    }


def _sky(rx, ry, rz, look) -> np.ndarray:
    """Sky gradient over a skyline silhouette, (..., 3) float32, for ray directions (...)."""
    elev = np.arctan2(rz, np.sqrt(rx * rx + ry * ry))
    az = ((np.arctan2(ry, rx) + math.pi) * (720 / (2 * math.pi))).astype(np.int32) % 720
    t = np.clip(elev * (1 / 0.6), 0, 1)[..., None]
    col = look["sky_low"] * (1 - t) + look["sky_top"] * t
    sil = (elev < look["skyline"][az])[..., None]
    shade = (0.8 + 0.2 * np.clip(elev * 4.0, 0, 1))[..., None]
    return np.where(sil, look["skyline_color"] * shade, col).astype(np.float32)


def colorize(labels: np.ndarray, look) -> np.ndarray:
    """Label raster (H, W) -> textured colour raster (H, W, 3) uint8 (texture anchored to raster pixels)."""
    H, W = labels.shape
    tile = _texture_tile()
    tex = np.tile(tile, (-(-H // TEX), -(-W // TEX)))[:H, :W]
    col = look["pal"].take(labels, axis=0)
    col += (look["amp"].take(labels) * tex)[..., None]
    np.clip(col, 0, 255, out=col)
    return col.astype(np.uint8)


def merge_overlays(labels: np.ndarray, layers) -> np.ndarray:
    """Label values with overlay layers drawn on them, in order: each layer (ov, lut) puts its non-zero labels
    where `lut[labels]` is true (every label when lut is None); arrays of any shape, the same points in each."""
    out = labels
    for ov, lut in layers:
        hit = ov > 0
        if lut is not None:
            hit &= lut[labels]
        out = np.where(hit, ov, out)
    return out


def shade_rgb(rgb: np.ndarray, keep) -> np.ndarray:
    """uint8 colours (..., 3) times shadow factors keep (...) uint16 in [0, 256], / 256 (None: unchanged)."""
    if keep is None:
        return rgb
    k = keep[..., None] if keep.ndim == rgb.ndim - 1 else keep
    return ((rgb.astype(np.uint16) * k) >> 8).astype(np.uint8)


class GroundColours:
    """The colours of a label raster, as `colorize` gives them (after overlay layers, merge_overlays, and an
    optional shadow `keep` factor), pixel for pixel, for the pixels the cameras look up only.

    A camera at training resolution looks up far fewer ground points than the rasters hold (six 768x256 views:
    1.2 M against 3.7 M fine and 2.6 M coarse pixels), so colouring only those saves much of a scene's fixed
    cost. With `full` (or when given a colour raster) the whole raster is coloured once, the original way. Both
    give the same bytes: the same float32 and integer operations on the same values.

    layers: [(ov (H, W) uint8, lut (256,) bool or None)]; keep: (H, W) uint16 in [0, 256], the factor of
    `RichLayer.shade` (rgb * keep >> 8), or None.
    """

    def __init__(self, labels: np.ndarray, look, keep: np.ndarray | None = None, full: bool = False, layers=()):
        self.shape = labels.shape[:2]
        self.labels, self.look, self.keep, self.layers = labels, look, keep, list(layers)
        self.rgb = None
        if labels.ndim == 3:  # already a colour raster
            self.rgb = labels
        elif full:
            self.rgb = shade_rgb(colorize(merge_overlays(labels, self.layers), look), keep)

    def take(self, flat: np.ndarray) -> np.ndarray:
        """uint8 (..., 3) colours at flat raster indices (row * W + column)."""
        if self.rgb is not None:
            return self.rgb.reshape(-1, 3).take(flat, axis=0)
        W = self.shape[1]
        lab = self.labels.reshape(-1).take(flat)
        if self.layers:
            lab = merge_overlays(lab, [(ov.reshape(-1).take(flat), lut) for ov, lut in self.layers])
        tex = _texture_tile()[(flat // W) % TEX, (flat % W) % TEX]
        col = self.look["pal"].take(lab, axis=0)
        col += (self.look["amp"].take(lab) * tex)[..., None]
        np.clip(col, 0, 255, out=col)
        rgb = col.astype(np.uint8)
        return rgb if self.keep is None else shade_rgb(rgb, self.keep.reshape(-1).take(flat))


def _lookup(raster, spec, x, y):
    """Colours (h, W, 3) uint8 of a colour raster (or GroundColours) at ego (x, y), and the inside mask."""
    inv = 1.0 / spec["res"]
    i = np.floor((spec["x"][1] - x) * inv).astype(np.int32)
    j = np.floor((spec["y"][1] - y) * inv).astype(np.int32)
    if not isinstance(raster, GroundColours):
        raster = GroundColours(raster, None)
    H, W = raster.shape
    inside = (i.view(np.uint32) < H) & (j.view(np.uint32) < W)  # negative indices wrap to huge values
    rgb = raster.take(np.where(inside, i * W + j, 0))
    return rgb, inside


def _render_ground(K, R, t, W, H, fine_rgb, coarse_rgb, look) -> np.ndarray:
    """(H, W, 3) float32 ground + sky image of one camera (ground hits only where camera depth >= Z_NEAR).

    fine_rgb / coarse_rgb: colour rasters (colorize) of the FINE / COARSE label rasters.
    """
    M = (R @ np.linalg.inv(K)).astype(np.float32)  # pixel (u, v, 1) -> ego ray direction (camera depth 1)
    u = np.arange(W, dtype=np.float32)
    v = np.arange(H, dtype=np.float32)[:, None]
    tx, ty, tz = (float(c) for c in t)
    far = look["far"]
    rz_full = M[2, 0] * u + M[2, 1] * v + M[2, 2]  # (H, W)
    # a ground hit needs rz < 0, depth = -tz / rz >= Z_NEAR and distance < far
    hit_rows = np.nonzero((rz_full < -tz / (far * 1.5)).any(axis=1))[0]
    sky_rows = np.nonzero((rz_full > -tz / far).any(axis=1))[0]
    img = np.empty((H, W, 3), np.float32)
    r1 = int(sky_rows[-1]) + 1 if len(sky_rows) else 0
    if r1 > 0:  # the sky is smooth: evaluate it on a 4x coarser grid and repeat
        us, vs = u[::4] + 1.5, v[:r1:4] + 1.5
        sky = _sky(
            M[0, 0] * us + M[0, 1] * vs + M[0, 2],
            M[1, 0] * us + M[1, 1] * vs + M[1, 2],
            M[2, 0] * us + M[2, 1] * vs + M[2, 2],
            look,
        )
        img[:r1] = np.repeat(np.repeat(sky, 4, axis=0), 4, axis=1)[:r1, :W]
    if len(hit_rows) == 0:
        return img
    r0 = int(hit_rows[0])
    vg = v[r0:]
    rz = rz_full[r0:]
    rx = M[0, 0] * u + M[0, 1] * vg + M[0, 2]
    ry = M[1, 0] * u + M[1, 1] * vg + M[1, 2]
    lam = np.divide(-tz, rz, out=np.zeros(rz.shape, np.float32), where=rz < -1e-6)  # camera depth (0: no hit)
    dx, dy = lam * rx, lam * ry
    x, y = dx + tx, dy + ty
    dist = np.sqrt(dx * dx + dy * dy)
    ground = (lam >= Z_NEAR) & (dist < far)
    rgb, inf = _lookup(fine_rgb, FINE, x, y)
    if not inf.all():  # the coarse raster where the fine one ends, the background beyond both
        out = ~inf
        rgb_c, inc = _lookup(coarse_rgb, COARSE, x[out], y[out])
        bg = np.clip(look["pal"][BG], 0, 255).astype(np.uint8)
        rgb[out] = np.where(inc[..., None], rgb_c, bg)
    col = rgb.astype(np.float32)  # (h, W, 3)
    haze = (1.0 - np.exp(dist * (-1.0 / look["haze_dist"])))[..., None]
    col += (look["sky_low"] - col) * haze
    block = img[r0:]
    if r0 < r1:  # rows holding both sky and ground
        np.copyto(block, col, where=ground[..., None])
        low = r1 - r0
        rest = block[low:]
        np.copyto(rest, col[low:])
        if not ground[low:].all():  # ground beyond `far` below the sky rows cannot happen; keep safe
            rest[~ground[low:]] = look["sky_low"]
    else:
        block[:] = col
        block[~ground] = look["sky_low"]
    return img


_FACES = ((0, 1, 2, 3), (4, 7, 6, 5), (0, 4, 5, 1), (1, 5, 6, 2), (2, 6, 7, 3), (3, 7, 4, 0))


def _draw_boxes(image: Image.Image, boxes, K, R, t, look):
    """Painter's algorithm for convex upright boxes, near-plane clipped faces."""
    draw = ImageDraw.Draw(image)
    sun = look["sun"] / np.linalg.norm(look["sun"])
    items = []
    for b in boxes:
        fp = b.footprint()
        d = float(np.hypot(b.x - t[0], b.y - t[1]))
        if d > 250:
            continue
        bottom = np.concatenate([fp, np.full((4, 1), b.z0)], axis=1)
        top = np.concatenate([fp, np.full((4, 1), b.z0 + b.height)], axis=1)
        items.append((d, np.concatenate([bottom, top]), b))
        if b.height < 4.0:  # a cabin on cars and trucks
            c, s = math.cos(b.yaw), math.sin(b.yaw)
            shift = np.array([c, s]) * (-0.12 * b.length)
            loc = np.array([[0.28, 0.45], [-0.3, 0.45], [-0.3, -0.45], [0.28, -0.45]]) * [b.length, b.width]
            R2 = np.array([[c, s], [-s, c]])
            cab_fp = loc @ R2 + [b.x, b.y] + shift
            z1 = b.z0 + b.height
            z2 = z1 + 0.45 * b.height if b.length < 6 else z1 + 0.15
            cb = np.concatenate(
                [np.concatenate([cab_fp, np.full((4, 1), z1)], 1), np.concatenate([cab_fp, np.full((4, 1), z2)], 1)]
            )
            items.append((d - 1e-3, cb, None))
    items.sort(key=lambda it: -it[0])
    Rt = R.T
    for _, verts, b in items:
        cam = (verts - t) @ Rt.T  # (8, 3) camera frame
        if np.all(cam[:, 2] < Z_NEAR):
            continue
        base = np.array(b.color if b is not None else (40, 48, 58), np.float32)
        centre = cam.mean(axis=0)
        for f in _FACES:
            pts = cam[list(f)]
            n = np.cross(pts[1] - pts[0], pts[2] - pts[0])
            fc = pts.mean(axis=0)
            if np.dot(n, fc - centre) < 0:
                n = -n  # outward
            if np.dot(n, fc) >= 0:  # back face
                continue
            poly = clip_polygon_near(pts, Z_NEAR)
            if len(poly) < 3:
                continue
            uvw = poly @ K.T
            uv = uvw[:, :2] / uvw[:, 2:3]
            n_ego = R @ (n / (np.linalg.norm(n) + 1e-9))
            shade = 0.45 + 0.55 * max(0.0, float(np.dot(n_ego, sun)))
            colr = tuple(int(c) for c in np.clip(base * shade * look["gain"], 0, 255))
            draw.polygon([tuple(p) for p in uv.tolist()], fill=colr)


@dataclass(frozen=True)
class RenderView:
    """What `synth` renders of each camera image.

    size: the image (W, H) the intrinsics refer to and the file has;
    row0: the first rendered row: rows above it (the sky the network crops away, `crop_top`) are not rendered
        but copied from row `row0`, so the file keeps its full size and intrinsics with no edge in it;
    supersample: each pixel is the mean of supersample x supersample rendered sub-pixels (ground, sky and
        objects; the sensor effects act on the final pixels).
    (1600, 900), 0, 1 is the original renderer, byte for byte.
    """

    size: tuple[int, int]
    row0: int = 0
    supersample: int = 1

    def __post_init__(self):
        w, h = (int(v) for v in self.size)
        object.__setattr__(self, "size", (w, h))
        if not 0 <= int(self.row0) < h:
            raise ValueError(f"row0 {self.row0} must lie in [0, {h}) for a {w}x{h} image")
        if not 1 <= int(self.supersample) <= 8:
            raise ValueError(f"supersample must be 1..8, got {self.supersample}")

    @property
    def plain(self) -> bool:
        return self.row0 == 0 and self.supersample == 1

    @property
    def lookups(self) -> int:
        """Ground points one camera renders (to choose whole-raster or per-pixel colouring)."""
        w, h = self.size
        return w * (h - self.row0) * self.supersample**2

    def info(self) -> dict:
        """dataset.json's record of the render: image_size (W, H) always; the first rendered row and the
        supersampling only when not the original full-frame render (older datasets read as 0 and 1)."""
        out = {"image_size": list(self.size)}
        if not self.plain:
            out.update(rendered_from_row=int(self.row0), supersample=int(self.supersample))
        return out

    def render_intrinsics(self, K: np.ndarray) -> np.ndarray:
        """K of the rendered block: rows row0.. of the image, `supersample` sub-pixels per pixel (pixel centres
        at integers: sub-pixel centres of pixel u at u + (k + 0.5) / s - 0.5)."""
        s = float(self.supersample)
        S = np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5 - s * self.row0], [0.0, 0.0, 1.0]])
        return S @ K


def as_view(image_size) -> RenderView:
    return image_size if isinstance(image_size, RenderView) else RenderView(tuple(image_size))


def _add_noise(img: np.ndarray, rng) -> None:
    H, W = img.shape[:2]
    noise = _sensor_noise()
    if H <= noise.shape[0] and W <= noise.shape[1]:
        oy, ox = int(rng.integers(0, noise.shape[0] - H + 1)), int(rng.integers(0, noise.shape[1] - W + 1))
        img += noise[oy : oy + H, ox : ox + W]
    else:  # larger than the tile: repeat it
        img += np.resize(noise, (H, W, 3))
    np.clip(img, 0, 255, out=img)


def finish_view(block: np.ndarray, view: RenderView) -> np.ndarray:
    """The rendered block (sub-pixels, rows row0..) -> the (H, W, 3) uint8 image of `view`."""
    W, H = view.size
    s = view.supersample
    if s > 1:  # box filter: the mean of each s x s block of sub-pixels, rounded
        acc = np.full((H - view.row0, W, 3), (s * s) // 2, np.uint16)
        for dy in range(s):
            for dx in range(s):
                acc += block[dy::s, dx::s]
        block = (acc // (s * s)).astype(np.uint8)
    out = np.empty((H, W, 3), np.uint8)
    out[view.row0 :] = block
    out[: view.row0] = block[:1]  # not rendered (cropped away by the network): the first rendered row
    return out


def render_camera(cam: dict, image_size, fine, coarse, boxes, look, rng, draw=None) -> np.ndarray:
    """One camera image (H, W, 3) uint8 RGB for a calibration dict {"intrinsics", "sensor2ego"}.

    image_size: (W, H) or a RenderView (rows from row0 only, supersampled). fine / coarse: colour rasters or
    GroundColours. `draw(image, K, R, t)`, when given, draws the objects instead of the painter's boxes (the
    rich style)."""
    view = as_view(image_size)
    W, H = view.size
    K = np.asarray(cam["intrinsics"], dtype=np.float64)
    if not view.plain:
        K = view.render_intrinsics(K)
        W, H = W * view.supersample, (H - view.row0) * view.supersample
    R = quat_to_rot(cam["sensor2ego"]["rotation"])
    t = np.asarray(cam["sensor2ego"]["translation"], dtype=np.float64)
    img = _render_ground(K, R, t, W, H, fine, coarse, look)
    _add_noise(img, rng)
    pil = Image.fromarray(img.astype(np.uint8))
    if draw is None:
        _draw_boxes(pil, boxes, K, R, t, look)
    else:
        draw(pil, K, R, t)
    arr = np.asarray(pil)
    return arr if view.plain else finish_view(arr, view)


def ground_colours(fine, coarse, look, view, n_cameras: int, keep=(None, None), layers=((), ())) -> tuple:
    """GroundColours of the fine and coarse label rasters, per pixel looked up when the cameras of `view` look
    up fewer points than a raster holds, else coloured whole (the original way; the same bytes either way)."""
    n = as_view(view).lookups * n_cameras
    return tuple(
        GroundColours(lab, look, k, full=n >= lab.shape[0] * lab.shape[1], layers=ly)
        for lab, k, ly in zip((fine, coarse), keep, layers)
    )


def render_scene(scene, cameras: dict, image_size, rng) -> list[np.ndarray]:
    """Render the scene into every camera of `cameras` (dict in CAMERA_ORDER); returns uint8 RGB arrays."""
    fine, coarse = scene_rasters(scene, rng)
    look = random_palette(rng, scene)
    fine, coarse = ground_colours(fine, coarse, look, image_size, len(cameras))
    return [render_camera(cam, image_size, fine, coarse, scene.boxes, look, rng) for cam in cameras.values()]


__all__ = [
    "FINE",
    "COARSE",
    "Z_NEAR",
    "GroundColours",
    "RenderView",
    "as_view",
    "colorize",
    "ground_colours",
    "merge_overlays",
    "random_palette",
    "render_camera",
    "render_scene",
    "finish_view",
    "scene_rasters",
    "shade_rgb",
]
