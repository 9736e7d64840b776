"""Pictures of predictions with PIL only (no matplotlib): a bird's-eye view and the six camera images.

The drawing code lives in the torch-free core, `scalablemap.render` (the service draws its `Accept: image/png`
answers with it too, without importing the client); this module re-exports it under its public client name.
Every coordinate is in the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear axle on the
ground).

- `render_bev(prediction, ground_truth=None, ...) -> PIL.Image` (prediction and ground truth side by side);
- `render_cameras(prediction, images, calibration) -> PIL.Image`: the elements on the ground plane of each camera;
- `render_figure(...)`: cameras and BEV in one picture;
- `render_bev_png(geojson_dict, **kw) -> bytes`: what the service returns for `Accept: image/png` (stable).
"""

from __future__ import annotations

from scalablemap.render import (
    COLOURS,
    DISPLAY_GRID,
    auto_ranges,
    project_polyline,
    render_bev,
    render_bev_png,
    render_cameras,
    render_figure,
    to_png,
)

__all__ = [
    "COLOURS",
    "DISPLAY_GRID",
    "auto_ranges",
    "project_polyline",
    "render_bev",
    "render_bev_png",
    "render_cameras",
    "render_figure",
    "to_png",
]
