"""Fleet-scale labeling on Ray Data (`scalablemap label --engine ray`, the optional [ray] extra).

`scalablemap.fleet.engine` is the driver (manifest, windows, the output folder), `scalablemap.fleet.stages` the
stages that run in Ray workers (read and decode on CPU, predict in actors), `scalablemap.fleet.cli` the
command's arguments. Importing this package imports neither ray nor torch; the engine does. Output: the HTTP
labeler's folder layout, in the nuScenes ego frame (x forward, y left, z up, metres). See docs/fleet.md.
"""
