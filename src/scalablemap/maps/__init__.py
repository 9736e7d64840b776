"""From per-frame labels to one map per area (torch-free core layer).

Frames: per-frame labels are in the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear
axle on the ground); the map lives in the map frame of the ego poses (x east, y north, metres, at a geographic
origin) and is written as RFC 7946 GeoJSON (WGS 84 [lon, lat] degrees) with a map-frame copy beside it.

- `scalablemap.maps.frames`: label folders (+ manifest) -> `Frame`s with poses and elements.
- `scalablemap.maps.mapfile`: the map, town and change files (read, validate, write).
- `scalablemap.maps.align`: drive-to-drive alignment under pose noise.
- `scalablemap.maps.grid`: tiled evidence grids (memory bounded by area, not by frames).
- `scalablemap.maps.extract`: polylines and polygons from the evidence.
- `scalablemap.maps.build`: the map builder (`scalablemap map build`).
- `scalablemap.maps.evaluate`: map-level evaluation (`scalablemap map eval`).
- `scalablemap.maps.diff`: change detection against a prior map (`scalablemap map diff`).
"""
