"""The rich style's renderer: the clean renderer (synth_render) plus the effect families of rich_effects.

A `RichLayer` holds everything a frame adds to the clean scene, all drawn from the effects' own streams:
objects (rich_scene.Obj: traffic, furniture, the scene's own boxes), ground overlays (distractor paint, patches,
cracks, kerb faces, verges, contact shadows), cast-shadow polygons, the lighting and the per-camera sensors. It
is applied in the clean pipeline's order, which keeps the main stream's draws (and so the ground truth and the
clean parts of the frame) exactly those of the clean style:
1. `overlay` puts the overlays into the clean label rasters (paint only on asphalt, verges only on sidewalk);
2. `look` tints the clean palette for the light and appends the new labels' colours;
3. `shade` darkens the coloured ground rasters under the cast shadows (a soft-edged mask);
4. `render_layer` warps the ground into each camera (synth_render.render_camera) and draws the objects there:
   whole objects far to near by their footprint's distance to the camera (painter's order), each box as its
   front faces (near-plane clipped, shaded by the sun), facades with window grids; then the sensor effects.
Frame: nuScenes ego frame (x forward, y left, z up, metres).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from PIL import Image, ImageDraw, ImageFilter
from shapely.geometry import Point, box

from scalablemap.data.draw import clip_polygon_near
from scalablemap.data.rich_effects import (
    Lighting,
    apply_lighting,
    apply_sensor,
    draw_lighting,
    draw_sensor,
    effect_streams,
    sensor_for_width,
)
from scalablemap.data.synth_render import (
    ASPHALT,
    COARSE,
    CURB,
    FINE,
    NUM_LABELS,
    PATCH,
    SHADOW,
    SIDEWALK,
    WHITE,
    YELLOW,
    Z_NEAR,
    _Canvas,
    _sensor_noise,
    ground_colours,
    merge_overlays,
    render_camera,
    shade_rgb,
)

# labels the rich style adds to synth_render's (palette rows appended by RichLayer.look)
WORN, CRACK, TAR, KERB_FACE, VERGE, JOINT, TRACK = range(NUM_LABELS, NUM_LABELS + 7)
PAINT = {"white": WHITE, "yellow": YELLOW, "worn": WORN}
TARGETS = {"road": (ASPHALT, PATCH), "curb": (CURB,), "sidewalk": (SIDEWALK,), "any": None}
_FACES = ((0, 1, 2, 3), (4, 7, 6, 5), (0, 4, 5, 1), (1, 5, 6, 2), (2, 6, 7, 3), (3, 7, 4, 0))
NEAR_BOX = box(-130, -130, 130, 130)


@dataclass
class RichLayer:
    effects: tuple
    objects: list = field(default_factory=list)
    ground: list = field(default_factory=list)  # (geometry, label, target, fine_only)
    shadows: list = field(default_factory=list)
    light: Lighting = None
    sensors: list | None = None
    sensor_rng: np.random.Generator | None = None
    kerbs: np.ndarray | None = None  # (n, 4, 3) vertical kerb faces (surfaces)
    extra_pal: np.ndarray = None  # (6,) mixing weights of the new labels' colours
    info: dict = field(default_factory=dict)

    # ------------------------------------------------ ground
    def overlay(self, labels: np.ndarray, spec) -> np.ndarray:
        """The label raster with the overlays drawn on their target labels."""
        return merge_overlays(labels, self.overlay_layers(spec)).astype(np.uint8)

    def overlay_layers(self, spec) -> list:
        """[(ov, lut)] of synth_render.merge_overlays: one label raster of overlays per target, drawn only on
        the target's labels (lut; None: on any)."""
        fine = spec is FINE
        layers = []
        for target, classes in TARGETS.items():
            items = [(g, lab) for g, lab, tg, fo in self.ground if tg == target and (fine or not fo)]
            if not items:
                continue
            cv = _Canvas(spec)
            for g, lab in items:
                cv.fill(g, lab)
            lut = None
            if classes is not None:
                lut = np.zeros(256, bool)
                lut[list(classes)] = True
            layers.append((cv.array(), lut))
        return layers

    def look(self, look: dict) -> dict:
        """The palette under this layer's light, with the colours of the added labels."""
        lit = apply_lighting(look, self.light) if self.light.mode != "clean" else dict(look)
        pal, amp = lit["pal"], lit["amp"]
        w = self.extra_pal
        asphalt, paint, curb = pal[ASPHALT], pal[WHITE], pal[CURB]
        extra = np.stack(
            [
                asphalt * (1 - w[0]) + paint * w[0],  # WORN: faded paint
                asphalt * w[1],  # CRACK
                asphalt * w[2],  # TAR: patched / sealed asphalt
                curb * w[3],  # KERB_FACE: the kerb's vertical face
                np.array([55.0, 95.0, 40.0]) * w[4] * lit["gain"],  # VERGE: grass
                pal[SIDEWALK] * 0.78,  # JOINT: between sidewalk slabs
                asphalt * w[5],  # TRACK: where the tyres run
            ]
        ).astype(np.float32)
        lit["pal"] = np.concatenate([pal, extra]).astype(np.float32)
        extra_amp = np.array([6, 4, 8, 6, 20, 4, 6], np.float32) * lit["gain"]
        lit["amp"] = np.concatenate([amp, extra_amp]).astype(np.float32)
        if "surfaces" in self.effects:
            lit["amp"][ASPHALT] *= 1.3
        return lit

    def shade(self, rgb: np.ndarray, spec) -> np.ndarray:
        """The coloured ground raster darkened under the cast shadows."""
        keep = self.shadow_keep(spec)
        return rgb if keep is None else shade_rgb(rgb, keep)

    def shadow_keep(self, spec) -> np.ndarray | None:
        """(H, W) uint16 factors 0..256 of the ground colour under the cast shadows (None: no shadows)."""
        if not self.shadows or self.light.shadow <= 0:
            return None
        cv = _Canvas(spec)
        for p in self.shadows:
            cv.fill(p, 255)
        bbox = cv.img.getbbox()
        if bbox is None:  # no shadow inside the raster: keep everything (256)
            return None
        # blur only around the shadows: beyond `pad` pixels of them the blurred mask is 0 (the same bytes as
        # blurring the whole raster, whose edges PIL extends as this crop's zero border)
        r = 3 if spec is FINE else 1
        pad = 2 * r + 2
        x0, y0 = max(bbox[0] - pad, 0), max(bbox[1] - pad, 0)
        x1, y1 = min(bbox[2] + pad, cv.w), min(bbox[3] + pad, cv.h)
        mask = np.asarray(cv.img.crop((x0, y0, x1, y1)).filter(ImageFilter.BoxBlur(r)), dtype=np.uint16)
        # keep = 256 * (1 - shadow * mask / 255), in integers (faster than in floats; within 1 of them)
        keep = np.full((cv.h, cv.w), 256, np.uint16)
        keep[y0:y1, x0:x1] -= (mask * np.uint16(round(self.light.shadow * 256))) >> 8
        return keep


def _face_windows(verts, f, spec):
    """Window quads (n, 4, 3) on the vertical face f (indices into the box's 8 corners)."""
    a, b = verts[f[0]], verts[f[3]]
    z0, z1 = float(verts[f[0], 2]), float(verts[f[1], 2])
    L = float(np.hypot(*(b - a)[:2]))
    cols, rows = int(L / spec["spacing"]), int((z1 - z0 - 1.0) / spec["floor"])
    if cols < 1 or rows < 1:
        return None
    u = (b - a) / L
    ww, wh = spec["spacing"] * spec["fill"], spec["floor"] * 0.55
    pad = (L - cols * spec["spacing"]) / 2
    c = pad + (np.arange(cols) + 0.5) * spec["spacing"]
    z = z0 + 1.0 + (np.arange(rows) + 0.3) * spec["floor"]
    shop = bool(spec.get("shop")) and L > 4.0 and rows > 1
    if shop:
        z = z[1:]  # the ground floor is the shop front
    cc, zz = (g.ravel() for g in np.meshgrid(c, z))
    quad = np.array([[-0.5, 0], [0.5, 0], [0.5, 1], [-0.5, 1]])
    along = cc[:, None] + quad[None, :, 0] * ww
    up = zz[:, None] + quad[None, :, 1] * wh
    if shop:
        along = np.vstack([along, [[0.6, L - 0.6, L - 0.6, 0.6]]])
        up = np.vstack([up, z0 + np.array([[0.3, 0.3, 0.3 + 0.8 * spec["floor"], 0.3 + 0.8 * spec["floor"]]])])
    pts = a[None, None, :] + along[..., None] * u[None, None, :]
    pts[..., 2] = up
    return pts


def _draw_windows(draw, pts_ego, K, R, t, color, shade, W, H):
    cam = (pts_ego.reshape(-1, 3) - t) @ R
    cam = cam.reshape(-1, 4, 3)
    ok = (cam[..., 2] >= Z_NEAR).all(axis=1)
    if not ok.any():
        return
    cam = cam[ok]
    uvw = cam @ K.T
    uv = uvw[..., :2] / uvw[..., 2:3]
    big = np.abs(uv[:, 1, 0] - uv[:, 0, 0]) + np.abs(uv[:, 2, 1] - uv[:, 1, 1]) > 3.0
    lo, hi = uv.min(axis=1), uv.max(axis=1)  # windows wholly off the image draw nothing
    big &= (hi[:, 0] >= -2) & (lo[:, 0] <= W + 2) & (hi[:, 1] >= -2) & (lo[:, 1] <= H + 2)
    col = tuple(int(v) for v in np.clip(np.asarray(color) * shade, 0, 255))
    for q in uv[big]:
        draw.polygon([tuple(p) for p in q.tolist()], fill=col)


_FACE_IDX = np.array(_FACES)


def _visible_faces(cam: np.ndarray):
    """Indices of the faces turned to the camera and their unit outward normals (camera frame)."""
    pts = cam[_FACE_IDX]  # (6, 4, 3)
    v1, v2 = pts[:, 1] - pts[:, 0], pts[:, 2] - pts[:, 0]
    n = np.stack(
        [v1[:, 1] * v2[:, 2] - v1[:, 2] * v2[:, 1], v1[:, 2] * v2[:, 0] - v1[:, 0] * v2[:, 2],
         v1[:, 0] * v2[:, 1] - v1[:, 1] * v2[:, 0]], axis=1,
    )  # fmt: skip
    fc = pts.mean(axis=1)
    n *= np.where(((fc - cam.mean(axis=0)) * n).sum(axis=1) < 0, -1.0, 1.0)[:, None]  # outward
    seen = np.nonzero((n * fc).sum(axis=1) < 0)[0]
    n = n[seen] / (np.linalg.norm(n[seen], axis=1, keepdims=True) + 1e-9)
    return seen, n


def _part_faces(draw, b, verts, K, R, t, light, gain, windows, W, H):
    cam = (verts - t) @ R
    front = cam[:, 2] >= Z_NEAR
    if not front.any():
        return
    if front.all():
        u = cam[:, 0] * K[0, 0] / cam[:, 2] + K[0, 2]
        if u.max() < 0 or u.min() > W:
            return
        v = cam[:, 1] * K[1, 1] / cam[:, 2] + K[1, 2]
        if v.max() < -2 or v.min() > H + 2:  # wholly above or below the image (a training view's sky rows)
            return
    base = np.array(b.color, np.float32)
    seen, normals = _visible_faces(cam)
    shades = (light.ambient + light.diffuse * np.maximum(0.0, (normals @ R.T) @ light.sun)) * gain
    for k, shade in zip(seen.tolist(), shades.tolist()):
        pts = cam[_FACE_IDX[k]]
        poly = pts if front.all() else clip_polygon_near(pts, Z_NEAR)
        if len(poly) < 3:
            continue
        uvw = poly @ K.T
        uv = uvw[:, :2] / uvw[:, 2:3]
        draw.polygon([tuple(p) for p in uv.tolist()], fill=tuple(int(c) for c in np.clip(base * shade, 0, 255)))
        if windows is not None and k >= 2:  # the four sides
            quads = _face_windows(verts, _FACES[k], windows)
            if quads is not None:
                glow = max(shade, 0.95) if windows.get("lit") else shade
                _draw_windows(draw, quads, K, R, t, windows["color"], glow, W, H)


def _draw_kerbs(draw, quads, K, R, t, color) -> None:
    """Kerb faces seen from the road side (the camera left of their edge), before every object."""
    if not len(quads):
        return
    a, b = quads[:, 0, :2], quads[:, 1, :2]
    e = b - a
    facing = (-e[:, 1] * (t[0] - a[:, 0]) + e[:, 0] * (t[1] - a[:, 1])) > 0  # left normal . (camera - a)
    cam = (quads[facing].reshape(-1, 3) - t) @ R
    cam = cam.reshape(-1, 4, 3)
    col = tuple(int(v) for v in np.clip(color, 0, 255))
    for q in cam:
        if (q[:, 2] < Z_NEAR).all():
            continue
        poly = q if (q[:, 2] >= Z_NEAR).all() else clip_polygon_near(q, Z_NEAR)
        if len(poly) < 3:
            continue
        uvw = poly @ K.T
        uv = uvw[:, :2] / uvw[:, 2:3]
        draw.polygon([tuple(p) for p in uv.tolist()], fill=col)


def _draw_lamps(draw, lights, K, R, t, light) -> None:
    """A vehicle's lamps on the faces turned to the camera (lit brighter at dusk)."""
    quads, normals, colors = lights
    centre = quads.mean(axis=1)[:, :2]
    facing = ((np.asarray(t[:2]) - centre) * normals).sum(axis=1) > 0
    if not facing.any():
        return
    cam = (quads[facing].reshape(-1, 3) - t) @ R
    cam = cam.reshape(-1, 4, 3)
    glow = 1.25 if light.mode == "dusk" else 0.9
    for q, col in zip(cam, colors[facing]):
        if (q[:, 2] < Z_NEAR).any():
            continue
        uvw = q @ K.T
        uv = uvw[:, :2] / uvw[:, 2:3]
        draw.polygon([tuple(p) for p in uv.tolist()], fill=tuple(int(v) for v in np.clip(col * glow, 0, 255)))


def draw_objects(image: Image.Image, K, R, t, objects, light: Lighting, gain: float, kerbs=None, kerb_color=None):
    """Kerb faces, then objects far to near (painter's order per camera), each box's front faces shaded."""
    draw = ImageDraw.Draw(image)
    if kerbs is not None:
        _draw_kerbs(draw, kerbs, K, R, t, kerb_color)
    cam_pt = Point(float(t[0]), float(t[1]))
    order = sorted(((o.footprint.distance(cam_pt), k) for k, o in enumerate(objects)), reverse=True)
    W, H = image.size
    for d, k in order:
        if d > 250:
            continue
        o = objects[k]
        for b, verts in zip(o.parts, o.verts):
            _part_faces(draw, b, verts, K, R, t, light, gain, o.windows, W, H)
        if o.lights is not None and d < 80:
            _draw_lamps(draw, o.lights, K, R, t, light)


def _ground_items(streams, effects, roads, area, crossings, objects, style) -> list:
    """(geometry, label, target, fine_only) overlays of the effects on the ground."""
    from scalablemap.data.rich_scene import cracks, manholes, patches, sidewalk_joints, wheel_tracks

    items = []
    near = area.intersection(NEAR_BOX)
    if "surfaces" in effects:
        fs = streams["surfaces"]
        if fs.random() < 0.5:
            items += [(p, TRACK, "road", False) for p in wheel_tracks(fs, roads)]
        walk = float(style.get("sidewalk_width", 2.0))
        items += [(j, JOINT, "sidewalk", True) for j in sidewalk_joints(fs, roads, walk)]
        items += [(p, TAR, "road", False) for p in patches(fs, near, int(fs.integers(2, 10)))]
        items += [(ln.buffer(w / 2), CRACK, "road", True) for ln, w in cracks(fs, near, int(fs.integers(3, 15)))]
        items += [(m, CRACK, "road", True) for m in manholes(fs, near, int(fs.integers(0, 4)))]
        items.append((near.buffer(0.14, quad_segs=3).difference(near), KERB_FACE, "curb", False))
        if fs.random() < 0.5:
            verge = near.buffer(float(fs.uniform(1.2, 2.2)), quad_segs=3).difference(near.buffer(0.3, quad_segs=3))
            items.append((verge, VERGE, "sidewalk", False))
    if "distractors" in effects:
        from scalablemap.data.distractors import distractor_markings

        for g, paint in distractor_markings(streams["distractors"], roads, crossings):
            items.append((g, PAINT[paint], "road", False))
    for o in objects:
        if o.kind == "vehicle" and o.parts[0].height < 4.0:
            items.append((o.footprint.buffer(0.25), SHADOW, "any", False))
    return items


def _backdrop(fs, road, area, style) -> list:
    """City blocks behind the sidewalks of a scene that has no buildings (most of the time along sidewalks)."""
    from scalablemap.data.synth import _place_buildings

    if fs.random() > (0.75 if style.get("surround") == "sidewalk" else 0.35):
        return []
    return _place_buildings(fs, road, area, float(style.get("sidewalk_width", 2.0)))


def build_layer(streams, effects, roads, area, crossings, boxes, style, n_cameras: int) -> RichLayer:
    """Everything the effects add to one frame (ego frame), from the effects' own streams."""
    from scalablemap.data.rich_scene import place_objects, scene_objects, shadow_polygons

    layer = RichLayer(tuple(effects))
    fs = streams["surfaces"]
    boxes = list(boxes)
    if "surfaces" in effects and roads and not any(b.height >= 4.0 for b in boxes):
        boxes += _backdrop(fs, roads[0], area, style)
    objects = scene_objects(boxes, fs, "surfaces" in effects, "traffic" in effects)
    traffic = []
    if "traffic" in effects:
        traffic = place_objects(streams["traffic"], roads, area, crossings, boxes, style)
    layer.objects = objects + traffic
    layer.ground = _ground_items(streams, effects, roads, area, crossings, traffic, style)
    if "surfaces" in effects and style.get("curb", True):
        from scalablemap.data.rich_scene import kerb_faces

        layer.kerbs = kerb_faces(area, float(fs.uniform(0.1, 0.16)))
    layer.light = draw_lighting(streams["shadows"], "shadows" in effects)
    if "shadows" in effects and layer.light.shadow > 0:
        layer.shadows = shadow_polygons(layer.objects, layer.light.sun)
    if "sensor" in effects:
        layer.sensors = draw_sensor(streams["sensor"], n_cameras)
        layer.sensor_rng = streams["sensor"]
    layer.extra_pal = np.array([fs.uniform(0.2, 0.45), fs.uniform(0.4, 0.6), fs.uniform(0.6, 0.85),
                                fs.uniform(0.5, 0.7), fs.uniform(0.8, 1.2), fs.uniform(0.86, 0.95)])  # fmt: skip
    layer.info = {
        "rich_objects": len(traffic),
        "lighting": layer.light.mode,
        "distractor_markings": sum(1 for _, lab, _, _ in layer.ground if lab in (WHITE, YELLOW, WORN)),
    }
    return layer


def render_layer(layer: RichLayer, fine, coarse, look, cameras: dict, image_size, rng):
    """The frame's images (CAMERA_ORDER uint8 RGB) and JPEG qualities from the clean label rasters and palette;
    `rng` is the frame's main stream (the clean renderer's sensor-noise offsets)."""
    from functools import partial

    lit = layer.look(look)
    keep = (layer.shadow_keep(FINE), layer.shadow_keep(COARSE))
    layers = (layer.overlay_layers(FINE), layer.overlay_layers(COARSE))
    fine_rgb, coarse_rgb = ground_colours(fine, coarse, lit, image_size, len(cameras), keep, layers)
    light = layer.light
    if light.mode == "clean":  # the clean style's sun (face shading only, no cast shadows)
        light = replace(light, sun=np.asarray(look["sun"]) / np.linalg.norm(look["sun"]))
    kerb_color = lit["pal"][CURB] * (light.ambient + 0.3 * light.diffuse)
    draw = partial(draw_objects, objects=layer.objects, light=light, gain=float(lit["gain"]), kerbs=layer.kerbs,
                   kerb_color=kerb_color)  # fmt: skip
    images, quality = [], []
    for k, cam in enumerate(cameras.values()):
        img = render_camera(cam, image_size, fine_rgb, coarse_rgb, None, lit, rng, draw=draw)
        if layer.sensors is not None:
            sensor = sensor_for_width(layer.sensors[k], img.shape[1])
            img = apply_sensor(img, sensor, _sensor_noise(), layer.sensor_rng)
            quality.append(layer.sensors[k].jpeg_quality)
        else:
            quality.append(90)
        images.append(img)
    return images, quality


def render_rich_scene(scene, cameras: dict, image_size, rng, words, effects):
    """A synth scene's images in the rich style: the clean pipeline's draws from `rng` (rasters, palette, noise
    offsets) in the clean order, the effects from the streams of `words` (the sample's seed words).

    Returns (images, JPEG qualities, info for the sample's meta)."""
    from scalablemap.data.synth_render import random_palette, scene_rasters

    fine, coarse = scene_rasters(scene, rng)
    look = random_palette(rng, scene)
    layer = build_layer(
        effect_streams(words), effects, scene.roads, scene.area, scene.crossings, scene.boxes, scene.style, len(cameras)
    )
    images, quality = render_layer(layer, fine, coarse, look, cameras, image_size, rng)
    return images, quality, layer.info


__all__ = [
    "CRACK",
    "JOINT",
    "KERB_FACE",
    "TRACK",
    "TAR",
    "VERGE",
    "WORN",
    "RichLayer",
    "build_layer",
    "draw_objects",
    "render_layer",
    "render_rich_scene",
]
