"""Torch-free projection of ego-frame ground polylines into camera images, with correct near-plane clipping.

Shared by the synthetic-data previews and the client's renderer. Input points are in the nuScenes ego frame
(x forward, y left, z up, metres, origin at the rear axle on the ground); `ego2img` is a 4x4 ego -> image matrix
(scalablemap.geometry.ego_to_image) whose third row yields the camera depth d. A point is drawn only where
d >= z_near: segments are clipped in 3-D *before* the perspective division, so nothing behind (or too close
to) a camera ever reaches the image, and pixel coordinates stay bounded.
"""

from __future__ import annotations

import numpy as np

# polyline densification and projection into a camera image have one owner, the core renderer
from scalablemap.render import densify, project_polyline_to_image

CLASS_COLORS = {
    "divider": (255, 140, 0),
    "ped_crossing": (0, 120, 255),
    "boundary": (230, 20, 60),
}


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
