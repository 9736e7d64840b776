"""Pictures of a whole map (map frame, north up): the built map over the truth, the drives' tracks, changes.

- The picture is cropped to the area seen by default (the map's elements, its drives' tracks, the changes, a
  margin): a town's truth reaches far beyond the corridor its drives mapped. `crop="all"` shows the truth too.
- Text (legend, scale bar) is sized to the picture: about 1/60 of its longer side, never under 16 px.
- Changes have colours of their own, none of them an element's (boundary green, divider red, crossing blue)
  or the truth's grey: added orange, removed magenta, moved cyan; a moved element's prior position
  (`prior_map_geometry`) is drawn thin in the same cyan, with a line from it to where it went.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from scalablemap.maps.mapfile import MapDocument, MapFeature
from scalablemap.render import COLOURS

CHANGE_COLOURS = {"added": (245, 130, 0), "removed": (210, 0, 170), "moved": (0, 175, 200)}
TRUTH = (200, 200, 200)
TRACK = (60, 60, 60)
DEFAULT_SIZE = 2400  # the longer side, pixels
CROPS = ("seen", "all")


def _font(px: int):
    try:
        return ImageFont.load_default(size=px)
    except TypeError:  # Pillow before 10.1: the fixed bitmap font
        return ImageFont.load_default()


class Canvas:
    """Map metres -> pixels, north up, `max_px` on the longer side, a margin around `bounds` (xmin, ymin, xmax,
    ymax); a legend band above the map, a scale-bar band below it, both with text of `text_px` pixels."""

    def __init__(self, bounds, max_px: int = DEFAULT_SIZE, margin_m: float = 20.0):
        x0, y0, x1, y1 = bounds
        self.x0, self.y1 = x0 - margin_m, y1 + margin_m
        w_m, h_m = (x1 - x0) + 2 * margin_m, (y1 - y0) + 2 * margin_m
        self.scale = max_px / max(w_m, h_m, 1.0)
        self.size = (max(int(w_m * self.scale), 64), max(int(h_m * self.scale), 64))
        self.text_px = max(16, round(max(self.size) / 60))
        self.font = _font(self.text_px)
        self.top = 2 * self.text_px  # the legend band
        self.img = Image.new("RGB", (self.size[0], self.size[1] + self.top + 2 * self.text_px), (255, 255, 255))
        self.draw = ImageDraw.Draw(self.img, "RGBA")

    def px(self, pts: np.ndarray) -> list[tuple[float, float]]:
        p = np.asarray(pts, dtype=np.float64)
        u = (p[:, 0] - self.x0) * self.scale
        v = (self.y1 - p[:, 1]) * self.scale + self.top
        return list(zip(u.tolist(), v.tolist()))

    def feature(self, f: MapFeature, colour, width: int, fill_alpha: int = 0) -> None:
        xy = self.px(f.points)
        if f.category == "ped_crossing" and f.closed and fill_alpha:
            self.draw.polygon(xy, fill=colour + (fill_alpha,))
        self.draw.line(xy, fill=colour, width=width, joint="curve")

    def legend(self, items: Sequence[tuple[str, tuple]]) -> None:
        """One row of swatches and names, wrapped onto the map when wider than the picture."""
        t, x, y = self.text_px, t_margin(self.text_px), self.text_px // 2
        for text, colour in items:
            w = self.draw.textlength(text, font=self.font)
            if x + 1.6 * t + w > self.img.width and x > t:
                x, y = t_margin(t), y + int(1.4 * t)
            self.draw.rectangle((x, y + t * 0.15, x + t, y + t * 0.95), fill=colour)
            self.draw.text((x + 1.4 * t, y), text, fill=(0, 0, 0), font=self.font)
            x += int(2.4 * t + w)

    def scale_bar(self, metres: float = 100.0) -> None:
        t = self.text_px
        y = self.img.height - t
        self.draw.line([(t, y), (t + metres * self.scale, y)], fill=(0, 0, 0), width=max(3, t // 5))
        label = f"{metres:.0f} m  (map frame: x east, y north; north up)"
        self.draw.text((t, y - 1.3 * t), label, fill=(0, 0, 0), font=self.font)


def t_margin(text_px: int) -> int:
    return max(10, text_px // 2)


def bounds_of(docs: Sequence[MapDocument], tracks: dict | None = None) -> tuple[float, float, float, float]:
    pts = [f.points for d in docs for f in d.features]
    pts += [np.asarray(t) for t in (tracks or {}).values() if len(t)]
    if not pts:
        return (0.0, 0.0, 100.0, 100.0)
    allp = np.concatenate(pts)
    return (*allp.min(axis=0).tolist(), *allp.max(axis=0).tolist())


def draw_map(
    built: MapDocument,
    truth: MapDocument | None = None,
    changes: MapDocument | None = None,
    *,
    crop: str = "seen",
    size: int | None = None,
) -> Image.Image:
    """The picture; `crop` "seen" (the map, its tracks and the changes) or "all" (the truth as well), `size` the
    longer side of the map in pixels (default DEFAULT_SIZE)."""
    if crop not in CROPS:
        raise ValueError(f"crop must be one of {CROPS}, got {crop!r}")
    tracks = (built.members.get("map") or {}).get("tracks") or {}
    framed = [built, changes] + ([truth] if crop == "all" else [])
    cv = Canvas(bounds_of([d for d in framed if d is not None], tracks), max_px=size or DEFAULT_SIZE)
    if truth is not None:
        for f in truth.features:
            cv.feature(f, TRUTH, width=max(3, min(12, round(1.5 * cv.scale))), fill_alpha=0)
    for pts in tracks.values():
        if len(pts) >= 2:
            cv.draw.line(cv.px(np.asarray(pts)), fill=TRACK + (160,), width=2)
            cv.draw.ellipse(_dot(cv.px(np.asarray(pts[:1]))[0], 4), fill=TRACK)
    for f in built.features:
        cv.feature(f, COLOURS[f.category], width=2, fill_alpha=60)
    items = [(c.replace("_", " "), COLOURS[c]) for c in COLOURS] + ([("drive track", TRACK)] if tracks else [])
    if truth is not None:
        items.append(("truth", TRUTH))
    if changes is not None:
        _draw_changes(cv, changes)
        items += list(CHANGE_COLOURS.items()) + [("moved: its prior place (thin)", CHANGE_COLOURS["moved"])]
    cv.legend(items)
    cv.scale_bar()
    return cv.img


def _dot(c, r):
    return (c[0] - r, c[1] - r, c[0] + r, c[1] + r)


def prior_points(f: MapFeature) -> np.ndarray | None:
    """A change's `prior_map_geometry` (LineString, or a Polygon's outer ring) as (N, 2) map metres, or None."""
    prior = f.extra.get("prior_map_geometry")
    if not isinstance(prior, dict):
        return None
    coords = prior.get("coordinates")
    if prior.get("type") == "Polygon" and isinstance(coords, list) and coords:
        coords = coords[0]
    try:
        pp = np.asarray(coords, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return pp if pp.ndim == 2 and pp.shape[1] >= 2 and len(pp) >= 2 else None


def _draw_changes(cv: Canvas, changes: MapDocument) -> None:
    ring = max(9, cv.text_px // 2)
    for f in changes.features:
        kind = f.properties.get("change")
        colour = CHANGE_COLOURS.get(kind, (0, 0, 0))
        prior = prior_points(f) if kind == "moved" else None
        if prior is not None:
            cv.draw.line(cv.px(prior[:, :2]), fill=colour, width=3)
            a, b = cv.px(prior[:, :2].mean(axis=0)[None])[0], cv.px(f.points.mean(axis=0)[None])[0]
            cv.draw.line([a, b], fill=colour, width=2)
        cv.feature(f, colour, width=6, fill_alpha=90)
        mid = f.points[len(f.points) // 2]
        c = cv.px(mid[None])[0]
        cv.draw.ellipse(_dot(c, ring), outline=colour, width=3)
