"""Pictures of predictions with PIL only (no matplotlib): a bird's-eye view and the six camera images.

Frame: the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear axle on the ground). In the BEV
forward is up and left is left (pixel column grows with -y, pixel row with -x); the ego car is drawn at the
origin, with a metric grid labelled every 10 m. Colours follow the paper's figures: boundaries green, dividers
red, ped crossings blue.

- `render_bev(prediction, ground_truth=None, ...) -> PIL.Image` (prediction and ground truth side by side);
- `render_cameras(prediction, images, calibration) -> PIL.Image`: the elements drawn on the ground plane (z = 0)
  of each camera, clipped at a near plane before the perspective division (nothing behind a camera is drawn;
  numpy only),
  arranged like the nuScenes display (FRONT_LEFT, FRONT, FRONT_RIGHT on top; BACK_LEFT, BACK, BACK_RIGHT below);
- `render_figure(...)`: cameras and BEV in one picture;
- `render_bev_png(geojson_dict, **kw) -> bytes`: what the service returns for `Accept: image/png` (stable);
- `project_polyline_to_image(points, ego2img, image_size)`: the near-plane-correct projection of a ground polyline
  into one camera (numpy only), the one the camera pictures and the synthetic-data previews draw with.

Part of the torch-free core: it imports neither the client nor the service (both use it: the client's
`scalablemap.client.render` re-exports it, the service draws its PNG answers with it). A prediction is a GeoJSON
FeatureCollection dict (the service's profile), an object with an `elements` list (the client's MapPrediction), a
ManifestSample (its ground-truth vectors) or a list of elements (dicts or pydantic models).
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from scalablemap.formats.geojson import decode_feature_collection
from scalablemap.geometry import CLASSES, ego_to_image
from scalablemap.schema import Calibration, ManifestSample

COLOURS: dict[str, tuple[int, int, int]] = {
    "boundary": (0, 160, 60),
    "divider": (220, 40, 40),
    "ped_crossing": (40, 90, 230),
}
LABELS = {"divider": "divider", "ped_crossing": "ped crossing", "boundary": "boundary"}
DISPLAY_GRID: tuple[tuple[str, ...], ...] = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)
FRAME_TITLE = "ego frame: x forward (up), y left (left), metres, origin rear axle"
# Ego car outline in ego metres (nuScenes Renault Zoe: about 4.1 m x 1.8 m; the origin is the rear axle).
EGO_BOX = (-0.9, 3.2, -0.9, 0.9)  # x0, x1, y0, y1
_BG = (255, 255, 255)
_GRID = (222, 222, 222)
_AXIS = (170, 170, 170)
_TEXT = (40, 40, 40)


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType: fixed bitmap font
        return ImageFont.load_default()


# --- inputs --------------------------------------------------------------------------------------------------------
def _as_elements(obj: Any, score_threshold: float = 0.0) -> list[tuple[str, np.ndarray, bool, float]]:
    """(category, points (P, 2) ego metres, closed, score) from a GeoJSON dict, an object with an `elements` list
    (a MapPrediction), a ManifestSample (its GT vectors) or a list of MapElement / VectorElement / dicts."""
    if obj is None:
        return []
    if isinstance(obj, Mapping) and obj.get("type") == "FeatureCollection":
        items: Iterable = decode_feature_collection(dict(obj)).elements  # the one GeoJSON decoder
    elif isinstance(getattr(obj, "elements", None), list):
        items = obj.elements
    elif isinstance(obj, ManifestSample):
        items = obj.vectors or []
    elif isinstance(obj, (list, tuple)):
        items = obj
    else:
        raise TypeError(f"cannot draw {type(obj).__name__}: pass a MapPrediction, GeoJSON dict or element list")
    out, seen = [], {}  # query id -> its place in `out`
    for e in items:
        d = e if isinstance(e, Mapping) else e.model_dump()
        cat = d.get("category")
        if cat not in COLOURS:
            raise ValueError(f"unknown category {cat!r}")
        pts = np.asarray(d["points"], dtype=np.float64).reshape(-1, 2)
        score = float(d.get("score", 1.0))
        if score < score_threshold or len(pts) < 2:
            continue
        item, q = (cat, pts, bool(d.get("closed", False)), score), d.get("query_id")
        if q is None:
            out.append(item)
        elif q not in seen:
            seen[q] = len(out)
            out.append(item)
        elif out[seen[q]][3] < score:  # an answer of contract 1 (top k over query x class): a query drawn once
            out[seen[q]] = item
    return out


def _coerce_calibration(calibration: Any) -> Calibration:
    """A Calibration from a Calibration, its dict or a ManifestSample (ValueError otherwise)."""
    if isinstance(calibration, ManifestSample):
        return calibration.calibration()
    if isinstance(calibration, Mapping):
        try:
            return Calibration.model_validate(calibration)
        except ValueError as e:
            raise ValueError(f"invalid calibration: {e}") from e
    if not isinstance(calibration, Calibration):
        raise ValueError(f"calibration must be a Calibration (or its dict), got {type(calibration).__name__}")
    return calibration


def _model_ranges(obj: Any) -> tuple[tuple | None, tuple | None]:
    model = getattr(obj, "model", None)
    if model is None and isinstance(obj, Mapping):
        model = obj.get("model")
    if isinstance(model, Mapping):
        xr, yr = model.get("x_range"), model.get("y_range")
        ok = lambda r: isinstance(r, (list, tuple)) and len(r) == 2 and float(r[1]) > float(r[0])  # noqa: E731
        return (tuple(map(float, xr)) if ok(xr) else None), (tuple(map(float, yr)) if ok(yr) else None)
    return None, None


def auto_ranges(elements_lists: Sequence[list]) -> tuple[tuple[float, float], tuple[float, float]]:
    """The smallest standard range holding every point: 60 x 30 m (regular), 120 x 30 m (ScalableMap long range),
    else the bounding box rounded out to 10 m (symmetric about the ego)."""
    pts = [p for els in elements_lists for _, p, _, _ in els]
    if not pts:
        return (-30.0, 30.0), (-15.0, 15.0)
    allp = np.concatenate(pts)
    ax, ay = float(np.abs(allp[:, 0]).max()), float(np.abs(allp[:, 1]).max())
    if ax <= 30.5 and ay <= 15.5:
        return (-30.0, 30.0), (-15.0, 15.0)
    if ax <= 60.5 and ay <= 15.5:
        return (-60.0, 60.0), (-15.0, 15.0)
    rx, ry = 10.0 * math.ceil(ax / 10.0), 10.0 * math.ceil(ay / 10.0)
    return (-rx, rx), (-ry, ry)


# --- BEV -----------------------------------------------------------------------------------------------------------
class _BevMap:
    """Ego metres <-> plot pixels: forward up, left left."""

    def __init__(self, x_range, y_range, height: int):
        self.x0, self.x1 = map(float, x_range)
        self.y0, self.y1 = map(float, y_range)
        if not (self.x1 > self.x0 and self.y1 > self.y0):
            raise ValueError(f"empty range x {x_range}, y {y_range}")
        self.scale = height / (self.x1 - self.x0)  # px per metre
        self.h = int(round(height))
        self.w = max(1, int(round((self.y1 - self.y0) * self.scale)))

    def px(self, pts: np.ndarray) -> list[tuple[float, float]]:
        col = (self.y1 - pts[:, 1]) * self.scale
        row = (self.x1 - pts[:, 0]) * self.scale
        return list(zip(col.tolist(), row.tolist()))


def _grid_ticks(lo: float, hi: float, step: float = 10.0) -> list[float]:
    first = math.ceil(lo / step) * step
    return [first + k * step for k in range(int(math.floor((hi - first) / step)) + 1)]


def _draw_elements(draw: ImageDraw.ImageDraw, overlay_draw, m: _BevMap, elements, width: int) -> None:
    order = {"ped_crossing": 0, "boundary": 1, "divider": 2}  # crossings underneath
    for cat, pts, closed, _score in sorted(elements, key=lambda e: order[e[0]]):
        colour = COLOURS[cat]
        xy = m.px(pts)
        if closed and len(xy) >= 3:
            overlay_draw.polygon(xy, fill=colour + (50,))
        draw.line(xy, fill=colour, width=width, joint="curve")
        r = max(1.5, width * 0.6)
        for c, rr in (xy[0], xy[-1]) if not closed else ():
            draw.ellipse((c - r, rr - r, c + r, rr + r), fill=colour)


def _bev_panel(elements, x_range, y_range, size: int, title: str) -> Image.Image:
    m = _BevMap(x_range, y_range, size)
    f_small, f_title = _font(11), _font(13)
    left, right, top, bottom = 34, 10, 24, 34
    panel = Image.new("RGB", (left + m.w + right, top + m.h + bottom), _BG)
    plot = Image.new("RGBA", (m.w, m.h), _BG + (255,))
    overlay = Image.new("RGBA", (m.w, m.h), (0, 0, 0, 0))
    d, od = ImageDraw.Draw(plot), ImageDraw.Draw(overlay)
    for x in _grid_ticks(m.x0, m.x1):
        ((_, r),) = m.px(np.array([[x, m.y0]]))
        d.line([(0, r), (m.w, r)], fill=_AXIS if x == 0 else _GRID, width=1)
    for y in _grid_ticks(m.y0, m.y1):
        ((c, _),) = m.px(np.array([[m.x0, y]]))
        d.line([(c, 0), (c, m.h)], fill=_AXIS if y == 0 else _GRID, width=1)
    # ego car at the origin, nose up
    x0, x1, y0, y1 = EGO_BOX
    car = m.px(np.array([[x1, y1], [x1, y0], [x0, y0], [x0, y1]]))
    d.polygon(car, fill=(90, 90, 90), outline=(30, 30, 30))
    nose = m.px(np.array([[x1, 0.0], [x1 - 1.2, 0.6], [x1 - 1.2, -0.6]]))
    d.polygon(nose, fill=(250, 200, 0))
    _draw_elements(d, od, m, elements, width=max(2, int(round(m.scale * 0.3))))
    plot = Image.alpha_composite(plot, overlay).convert("RGB")
    panel.paste(plot, (left, top))
    pd = ImageDraw.Draw(panel)
    pd.rectangle((left - 1, top - 1, left + m.w, top + m.h), outline=_AXIS)
    for x in _grid_ticks(m.x0, m.x1):
        ((_, r),) = m.px(np.array([[x, m.y0]]))
        label = f"{x:g}"
        tw = pd.textlength(label, font=f_small)
        pd.text((left - 4 - tw, top + r - 6), label, fill=_TEXT, font=f_small)
    for y in _grid_ticks(m.y0, m.y1):
        ((c, _),) = m.px(np.array([[m.x0, y]]))
        label = f"{y:g}"
        tw = pd.textlength(label, font=f_small)
        pd.text((left + c - tw / 2, top + m.h + 3), label, fill=_TEXT, font=f_small)
    tw = pd.textlength("y [m]", font=f_small)
    pd.text((left + (m.w - tw) / 2, top + m.h + 17), "y [m]", fill=_TEXT, font=f_small)
    pd.text((2, 2), "x [m]", fill=_TEXT, font=f_small)
    tw = pd.textlength(title, font=f_title)
    pd.text((max(left, left + (m.w - tw) / 2), 4), title, fill=_TEXT, font=f_title)
    return panel


def _wrap(draw: ImageDraw.ImageDraw, text: str, font, width: float) -> list[str]:
    lines, cur = [], ""
    for word in text.split():
        trial = f"{cur} {word}".strip()
        if cur and draw.textlength(trial, font=font) > width:
            lines.append(cur)
            cur = word
        else:
            cur = trial
    return lines + ([cur] if cur else [])


def _header(width: int, title: str | None) -> Image.Image:
    f = _font(12)
    tmp = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    text = f"{title} | {FRAME_TITLE}" if title else FRAME_TITLE
    lines = _wrap(tmp, text, f, width - 12)
    # legend items, wrapped onto as many rows as the width needs
    items, x, row = [], 6, 0
    for cat in CLASSES:
        w = 18 + int(tmp.textlength(LABELS[cat], font=f)) + 12
        if x > 6 and x + w > width:
            x, row = 6, row + 1
        items.append((cat, x, row))
        x += w
    y_leg = 6 + 15 * len(lines) + 2
    img = Image.new("RGB", (width, y_leg + 16 * (row + 1) + 4), _BG)
    d = ImageDraw.Draw(img)
    for i, ln in enumerate(lines):
        d.text((6, 4 + 15 * i), ln, fill=_TEXT, font=f)
    for cat, x, r in items:
        y = y_leg + 16 * r
        d.rectangle((x, y + 3, x + 14, y + 9), fill=COLOURS[cat])
        d.text((x + 18, y), LABELS[cat], fill=_TEXT, font=f)
    return img


def _hstack(images: Sequence[Image.Image], gap: int = 8) -> Image.Image:
    w = sum(i.width for i in images) + gap * (len(images) - 1)
    h = max(i.height for i in images)
    out = Image.new("RGB", (w, h), _BG)
    x = 0
    for im in images:
        out.paste(im, (x, 0))
        x += im.width + gap
    return out


def _vstack(images: Sequence[Image.Image]) -> Image.Image:
    w = max(i.width for i in images)
    out = Image.new("RGB", (w, sum(i.height for i in images)), _BG)
    y = 0
    for im in images:
        out.paste(im, (0, y))
        y += im.height
    return out


def render_bev(
    prediction: Any,
    *,
    ground_truth: Any = None,
    size: int = 720,
    x_range: Sequence[float] | None = None,
    y_range: Sequence[float] | None = None,
    score_threshold: float = 0.0,
    title: str | None = None,
) -> Image.Image:
    """Bird's-eye view of a prediction (MapPrediction, GeoJSON dict or element list), forward up, left left.

    Args:
        ground_truth: GT elements (a ManifestSample, VectorElement list, ...) drawn in a second panel beside it.
        size: plot height in pixels along x; the width follows the metric aspect ratio.
        x_range, y_range: ego metres shown (default: the model's ranges if the prediction says, else the smallest
            of 60 x 30 m / 120 x 30 m holding every element).
        score_threshold: hide predicted elements below this score.
        title: prepended to the frame line of the header.
    """
    if size < 50:
        raise ValueError("size must be at least 50 pixels")
    pred = _as_elements(prediction, score_threshold)
    gt = _as_elements(ground_truth) if ground_truth is not None else None
    mx, my = _model_ranges(prediction)
    ax, ay = auto_ranges([pred] + ([gt] if gt else []))
    xr = tuple(x_range) if x_range is not None else (mx or ax)
    yr = tuple(y_range) if y_range is not None else (my or ay)
    panels = [_bev_panel(pred, xr, yr, size, "prediction")]
    if gt is not None:
        panels.append(_bev_panel(gt, xr, yr, size, "ground truth"))
    body = _hstack(panels)
    sid = getattr(prediction, "sample_id", None) or (
        prediction.get("sample_id") if isinstance(prediction, Mapping) else None
    )
    if title is None and sid:
        title = f"sample {sid}"
    return _vstack([_header(body.width, title), body])


# --- cameras -------------------------------------------------------------------------------------------------------
def densify(points: np.ndarray, step: float) -> np.ndarray:
    """Insert vertices so no segment is longer than `step` (keeps the original vertices)."""
    P = np.asarray(points, dtype=np.float64)
    if len(P) < 2 or step <= 0:
        return P
    out = [P[:1]]
    for a, b in zip(P[:-1], P[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        t = (np.arange(1, n + 1) / n)[:, None]
        out.append(a + t * (b - a))
    return np.concatenate(out)


def _clip_segment_rect(p, q, w, h):
    """Liang-Barsky clip of segment p->q to [0, w] x [0, h]; returns (t0, t1) or None."""
    t0, t1 = 0.0, 1.0
    dx, dy = q[0] - p[0], q[1] - p[1]
    for pk, qk in ((-dx, p[0]), (dx, w - p[0]), (-dy, p[1]), (dy, h - p[1])):
        if pk == 0:
            if qk < 0:
                return None
        else:
            r = qk / pk
            if pk < 0:
                t0 = max(t0, r)
            else:
                t1 = min(t1, r)
            if t0 > t1:
                return None
    return t0, t1


def project_polyline_to_image(
    points_xy_ego, ego2img, image_size, z: float = 0.0, z_near: float = 0.5, step: float | None = None
) -> list[np.ndarray]:
    """Project an ego-frame polyline into one camera; returns the visible pieces as (K, 2) pixel arrays.

    Args:
        points_xy_ego: (N, 2) ego points (lifted to height z) or (N, 3).
        ego2img: (4, 4) ego -> image matrix of the image being drawn on (`scalablemap.geometry.ego_to_image`);
            its third row gives the camera depth d.
        image_size: (W, H) of that image; pieces are clipped to [0, W] x [0, H].
        z_near: minimum camera depth in metres; parts nearer or behind the camera are cut off in 3-D, before the
            perspective division, so pixel coordinates stay bounded.
        step: optional densification step in metres (not needed for a pinhole camera: lines stay lines).

    Returns:
        list of (K >= 2, 2) float arrays of (u, v) pixels, each a connected visible piece.
    """
    P = np.asarray(points_xy_ego, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] not in (2, 3):
        raise ValueError(f"points must be (N, 2) or (N, 3), got shape {P.shape}")
    if P.shape[1] == 2:
        P = np.concatenate([P, np.full((P.shape[0], 1), float(z))], axis=1)
    if step:
        P = densify(P, step)
    if len(P) < 2:
        return []
    M = np.asarray(ego2img, dtype=np.float64)
    Hm = np.concatenate([P, np.ones((len(P), 1))], axis=1) @ M.T  # (N, 4): (u*d, v*d, d, 1)
    return _visible_pieces(Hm, float(image_size[0]), float(image_size[1]), z_near)


def _visible_pieces(Hm: np.ndarray, W_img: float, H_img: float, z_near: float) -> list[np.ndarray]:
    """Homogeneous image points (N, 4) of a polyline -> its connected pieces within depth >= z_near and the image
    rectangle, as (K, 2) pixel arrays."""
    pieces: list[list[np.ndarray]] = []
    current: list[np.ndarray] = []

    def flush():
        nonlocal current
        if len(current) >= 2:
            pieces.append(current)
        current = []

    for a, b in zip(Hm[:-1], Hm[1:]):
        da, db = a[2], b[2]
        if da < z_near and db < z_near:
            flush()
            continue
        # near-plane clip in homogeneous (linear in 3-D) coordinates, before dividing
        if da < z_near:
            a = a + (z_near - da) / (db - da) * (b - a)
        elif db < z_near:
            b = a + (z_near - da) / (db - da) * (b - a)
        pa, pb = a[:2] / a[2], b[:2] / b[2]
        clip = _clip_segment_rect(pa, pb, W_img, H_img)
        if clip is None:
            flush()
            continue
        t0, t1 = clip
        s, e = pa + t0 * (pb - pa), pa + t1 * (pb - pa)
        if current and np.allclose(current[-1], s, atol=1e-6):
            current.append(e)
        else:
            flush()
            current = [s, e]
        if t1 < 1.0 or db < z_near:  # the polyline leaves the view here
            flush()
    flush()
    return [np.array(p) for p in pieces]


def project_polyline(
    points_xy: np.ndarray, intrinsics, sensor2ego, image_size: tuple[int, int], *, z_near: float = 0.3
) -> list[np.ndarray]:
    """Visible pieces ((K, 2) pixel arrays) of a ground polyline (ego metres, z = 0) seen by one camera.

    Uses `project_polyline_to_image`: segments are clipped at camera depth >= z_near in 3-D *before* the
    perspective division (points behind the camera are never drawn and no pixel explodes near depth 0), then to
    the image rectangle (W, H).
    """
    t = sensor2ego.translation if hasattr(sensor2ego, "translation") else sensor2ego["translation"]
    q = sensor2ego.rotation if hasattr(sensor2ego, "rotation") else sensor2ego["rotation"]
    M = ego_to_image(intrinsics, t, q)
    return project_polyline_to_image(
        np.asarray(points_xy, dtype=np.float64).reshape(-1, 2), M, image_size, z=0.0, z_near=z_near
    )


def _load_image(img: Any) -> Image.Image:
    if isinstance(img, Image.Image):
        return img.convert("RGB")
    if isinstance(img, np.ndarray):
        if img.dtype != np.uint8:
            raise ValueError(f"image arrays must be uint8, got {img.dtype}")
        return Image.fromarray(img[..., :3] if img.ndim == 3 else img).convert("RGB")
    source = io.BytesIO(bytes(img)) if isinstance(img, (bytes, bytearray, memoryview)) else img
    with Image.open(source) as im:
        return im.convert("RGB")


def render_cameras(
    prediction: Any,
    images: Mapping[str, Any],
    calibration: Any,
    *,
    tile_width: int = 400,
    score_threshold: float = 0.0,
    line_width: float = 3.0,
    z_near: float = 0.3,
) -> Image.Image:
    """The elements projected into the six cameras (ground plane z = 0 of the ego frame), in the nuScenes display
    layout. `images`: camera -> path, bytes, PIL image or uint8 array; `calibration`: a Calibration (intrinsics of
    these images)."""
    calib = _coerce_calibration(calibration)
    elements = _as_elements(prediction, score_threshold)
    f = _font(14)
    rows = []
    for row in DISPLAY_GRID:
        tiles = []
        for cam in row:
            if cam not in images:
                raise ValueError(f"images: missing {cam}")
            im = _load_image(images[cam])
            W, H = im.size
            s = tile_width / W
            tile = im.resize((tile_width, max(1, int(round(H * s)))), Image.BILINEAR)
            d = ImageDraw.Draw(tile)
            cc = calib.cameras[cam]
            for cat, pts, _, _ in elements:
                for piece in project_polyline(pts, cc.intrinsics, cc.sensor2ego, (W, H), z_near=z_near):
                    d.line(
                        [(u * s, v * s) for u, v in piece.tolist()],
                        fill=COLOURS[cat],
                        width=max(1, int(round(line_width))),
                        joint="curve",
                    )
            d.rectangle((0, 0, d.textlength(cam, font=f) + 8, 20), fill=(0, 0, 0))
            d.text((4, 2), cam, fill=(255, 255, 255), font=f)
            tiles.append(tile)
        rows.append(_hstack(tiles, gap=2))
    grid = Image.new("RGB", (max(r.width for r in rows), sum(r.height for r in rows) + 2), _BG)
    grid.paste(rows[0], (0, 0))
    grid.paste(rows[1], (0, rows[0].height + 2))
    return grid


def render_figure(
    prediction: Any,
    *,
    images: Mapping[str, Any] | None = None,
    calibration: Any = None,
    ground_truth: Any = None,
    size: int | None = None,
    x_range=None,
    y_range=None,
    score_threshold: float = 0.0,
    tile_width: int = 400,
    title: str | None = None,
) -> Image.Image:
    """Cameras (when `images` and `calibration` are given) on the left, the BEV (and GT) on the right."""
    if images is None:
        return render_bev(
            prediction,
            ground_truth=ground_truth,
            size=size or 720,
            x_range=x_range,
            y_range=y_range,
            score_threshold=score_threshold,
            title=title,
        )
    if calibration is None:
        raise ValueError("drawing the cameras needs the calibration")
    cams = render_cameras(prediction, images, calibration, tile_width=tile_width, score_threshold=score_threshold)
    bev = render_bev(
        prediction,
        ground_truth=ground_truth,
        size=size or max(200, cams.height - 46),
        x_range=x_range,
        y_range=y_range,
        score_threshold=score_threshold,
        title=title,
    )
    return _hstack([cams, bev], gap=10)


def to_png(img: Image.Image) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=False)
    return buf.getvalue()


def render_bev_png(geojson_dict: Mapping, **kw) -> bytes:
    """PNG bytes of `render_bev` for a prediction FeatureCollection (the service's `Accept: image/png` answer).
    Keyword arguments are those of `render_bev`. Stable name and signature."""
    return to_png(render_bev(dict(geojson_dict), **kw))


__all__ = [
    "COLOURS",
    "DISPLAY_GRID",
    "auto_ranges",
    "densify",
    "project_polyline",
    "project_polyline_to_image",
    "render_bev",
    "render_bev_png",
    "render_cameras",
    "render_figure",
    "to_png",
]
