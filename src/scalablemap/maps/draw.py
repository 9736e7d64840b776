"""Pictures of a whole map (map frame, north up): the built map over the truth, the drives' tracks, changes."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

from scalablemap.maps.mapfile import MapDocument, MapFeature
from scalablemap.render import COLOURS

CHANGE_COLOURS = {"added": (0, 170, 0), "removed": (220, 0, 0), "moved": (200, 0, 200)}
TRUTH = (200, 200, 200)
TRACK = (60, 60, 60)


class Canvas:
    """Map metres -> pixels, north up, `scale` px per metre, a margin around `bounds` (xmin, ymin, xmax, ymax)."""

    def __init__(self, bounds, max_px: int = 2400, margin_m: float = 20.0):
        x0, y0, x1, y1 = bounds
        self.x0, self.y1 = x0 - margin_m, y1 + margin_m
        w_m, h_m = (x1 - x0) + 2 * margin_m, (y1 - y0) + 2 * margin_m
        self.scale = max_px / max(w_m, h_m, 1.0)
        self.size = (max(int(w_m * self.scale), 64), max(int(h_m * self.scale), 64))
        self.img = Image.new("RGB", (self.size[0], self.size[1] + 40), (255, 255, 255))
        self.draw = ImageDraw.Draw(self.img, "RGBA")

    def px(self, pts: np.ndarray) -> list[tuple[float, float]]:
        p = np.asarray(pts, dtype=np.float64)
        return list(zip(((p[:, 0] - self.x0) * self.scale).tolist(), ((self.y1 - p[:, 1]) * self.scale + 40).tolist()))

    def feature(self, f: MapFeature, colour, width: int, fill_alpha: int = 0) -> None:
        xy = self.px(f.points)
        if f.category == "ped_crossing" and f.closed and fill_alpha:
            self.draw.polygon(xy, fill=colour + (fill_alpha,))
        self.draw.line(xy, fill=colour, width=width, joint="curve")

    def legend(self, items: Sequence[tuple[str, tuple]]) -> None:
        x = 10
        for text, colour in items:
            self.draw.rectangle((x, 14, x + 18, 26), fill=colour)
            self.draw.text((x + 24, 14), text, fill=(0, 0, 0))
            x += 30 + 7 * len(text)

    def scale_bar(self, metres: float = 100.0) -> None:
        y = self.img.height - 20
        self.draw.line([(10, y), (10 + metres * self.scale, y)], fill=(0, 0, 0), width=3)
        self.draw.text((14, y - 14), f"{metres:.0f} m  (map frame: x east, y north; north up)", fill=(0, 0, 0))


def bounds_of(docs: Sequence[MapDocument], tracks: dict | None = None) -> tuple[float, float, float, float]:
    pts = [f.points for d in docs for f in d.features]
    pts += [np.asarray(t) for t in (tracks or {}).values() if len(t)]
    if not pts:
        return (0.0, 0.0, 100.0, 100.0)
    allp = np.concatenate(pts)
    return (*allp.min(axis=0).tolist(), *allp.max(axis=0).tolist())


def draw_map(built: MapDocument, truth: MapDocument | None = None, changes: MapDocument | None = None) -> Image.Image:
    tracks = (built.members.get("map") or {}).get("tracks") or {}
    cv = Canvas(bounds_of([d for d in (built, truth) if d is not None], tracks))
    if truth is not None:
        for f in truth.features:
            cv.feature(f, TRUTH, width=7, fill_alpha=0)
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
        items += list(CHANGE_COLOURS.items())
    cv.legend(items)
    cv.scale_bar()
    return cv.img


def _dot(c, r):
    return (c[0] - r, c[1] - r, c[0] + r, c[1] + r)


def _draw_changes(cv: Canvas, changes: MapDocument) -> None:
    for f in changes.features:
        kind = f.properties.get("change")
        colour = CHANGE_COLOURS.get(kind, (0, 0, 0))
        cv.feature(f, colour, width=6, fill_alpha=90)
        prior = f.extra.get("prior_map_geometry")
        if kind == "moved" and isinstance(prior, dict):
            pp = np.asarray(prior.get("coordinates", []), dtype=np.float64)
            if pp.ndim == 2 and len(pp) >= 2:
                cv.draw.line(cv.px(pp), fill=colour + (110,), width=4)
        mid = f.points[len(f.points) // 2]
        c = cv.px(mid[None])[0]
        cv.draw.ellipse(_dot(c, 9), outline=colour, width=3)
