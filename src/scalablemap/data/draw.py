"""Torch-free projection of ego-frame ground polylines into camera images, with correct near-plane clipping.

Shared by the synthetic-data previews and the client's renderer. Input points are in the nuScenes ego frame
(x forward, y left, z up, metres, origin at the rear axle on the ground); `ego2img` is a 4x4 ego -> image matrix
(scalablemap.geometry.ego_to_image) whose third row yields the camera depth d. A point is drawn only where
d >= z_near: segments are clipped in 3-D *before* the perspective division, so nothing behind (or too close
to) a camera ever reaches the image, and pixel coordinates stay bounded.
"""

from __future__ import annotations

import numpy as np

CLASS_COLORS = {
    "divider": (255, 140, 0),
    "ped_crossing": (0, 120, 255),
    "boundary": (230, 20, 60),
}


def _as_xyz(points_xy, z) -> np.ndarray:
    P = np.asarray(points_xy, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] not in (2, 3):
        raise ValueError(f"points must be (N, 2) or (N, 3), got shape {P.shape}")
    if P.shape[1] == 2:
        P = np.concatenate([P, np.full((P.shape[0], 1), float(z))], axis=1)
    return P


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


def project_polyline_to_image(points_xy_ego, ego2img, image_size, z: float = 0.0, z_near: float = 0.5,
                              step: float | None = None) -> list[np.ndarray]:
    """Project an ego-frame polyline into one camera; returns the visible pieces as (K, 2) pixel arrays.

    Args:
        points_xy_ego: (N, 2) ego points (lifted to height z) or (N, 3).
        ego2img: (4, 4) ego -> image matrix of the image being drawn on.
        image_size: (W, H) of that image; pieces are clipped to [0, W] x [0, H].
        z_near: minimum camera depth in metres; parts nearer or behind the camera are cut off.
        step: optional densification step in metres (not needed for a pinhole camera: lines stay lines).

    Returns:
        list of (K >= 2, 2) float arrays of (u, v) pixels, each a connected visible piece.
    """
    P = _as_xyz(points_xy_ego, z)
    if step:
        P = densify(P, step)
    if len(P) < 2:
        return []
    M = np.asarray(ego2img, dtype=np.float64)
    H = np.concatenate([P, np.ones((len(P), 1))], axis=1) @ M.T  # (N, 4): (u*d, v*d, d, 1)
    W_img, H_img = float(image_size[0]), float(image_size[1])
    pieces: list[list[np.ndarray]] = []
    current: list[np.ndarray] = []

    def flush():
        nonlocal current
        if len(current) >= 2:
            pieces.append(current)
        current = []

    for a, b in zip(H[:-1], H[1:]):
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


def project_points_to_image(points_xyz, ego2img, z_near: float = 0.5):
    """(N, 3) ego points -> (uv (N, 2), depth (N,), visible (N,) with depth >= z_near)."""
    P = np.asarray(points_xyz, dtype=np.float64)
    H = np.concatenate([P, np.ones((len(P), 1))], axis=1) @ np.asarray(ego2img, dtype=np.float64).T
    d = H[:, 2]
    vis = d >= z_near
    uv = H[:, :2] / np.where(vis, d, 1.0)[:, None]
    return uv, d, vis


def clip_polygon_near(points_cam: np.ndarray, z_near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a (N, 3) camera-frame polygon to z >= z_near (before projecting)."""
    out = []
    n = len(points_cam)
    for i in range(n):
        a, b = points_cam[i], points_cam[(i + 1) % n]
        ina, inb = a[2] >= z_near, b[2] >= z_near
        if ina:
            out.append(a)
        if ina != inb:
            t = (z_near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


def ego_to_pixel_bev(points_xy, x_range, y_range, size_wh) -> np.ndarray:
    """Ego (x, y) -> pixel (col, row) of a top-down BEV picture (forward up, left on the left) of size (W, H)."""
    P = np.asarray(points_xy, dtype=np.float64)
    W, H = size_wh
    col = (y_range[1] - P[:, 1]) / (y_range[1] - y_range[0]) * W
    row = (x_range[1] - P[:, 0]) / (x_range[1] - x_range[0]) * H
    return np.stack([col, row], axis=1)


def draw_vectors_on_camera(image, vectors, ego2img, width: int = 3, z_near: float = 0.5):
    """Draw ego-frame vectors (dicts with category/points) on a PIL image in place, near-plane clipped."""
    from PIL import ImageDraw

    draw = ImageDraw.Draw(image)
    for v in vectors:
        color = CLASS_COLORS.get(v["category"], (255, 255, 255))
        for piece in project_polyline_to_image(v["points"], ego2img, image.size, z_near=z_near):
            draw.line([tuple(p) for p in piece], fill=color, width=width)
    return image


def draw_vectors_on_bev(image, vectors, x_range, y_range, width: int = 2):
    """Draw ego-frame vectors on a top-down PIL image covering x_range/y_range (forward up)."""
    from PIL import ImageDraw

    draw = ImageDraw.Draw(image)
    for v in vectors:
        color = CLASS_COLORS.get(v["category"], (255, 255, 255))
        px = ego_to_pixel_bev(v["points"], x_range, y_range, image.size)
        draw.line([tuple(p) for p in px], fill=color, width=width)
        draw.ellipse([px[0][0] - 2, px[0][1] - 2, px[0][0] + 2, px[0][1] + 2], fill=color)
    return image


__all__ = [
    "CLASS_COLORS",
    "clip_polygon_near",
    "densify",
    "draw_vectors_on_bev",
    "draw_vectors_on_camera",
    "ego_to_pixel_bev",
    "project_points_to_image",
    "project_polyline_to_image",
]
