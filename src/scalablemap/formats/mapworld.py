"""The map world's files, one owner each: a town truth, a built map, a change set and the truth poses.

`scalablemap.data` writes a town (town.geojson, changes.geojson, truth-poses.jsonl); `scalablemap.maps` reads
them, writes built maps and change sets, and reads those back. Both take the names below from here, so that a
change of a format is one edit and the writer and the reader cannot drift apart (tests/test_town_maps_roundtrip.py
writes a town and reads it back through the maps package).

All three documents are RFC 7946 FeatureCollections: geometry in WGS 84 [longitude, latitude] degrees, and each
feature's same geometry in the map frame (x east, y north, metres at the document's origin; the azimuthal
equidistant projection centred on the origin, WGS 84 ellipsoid, `scalablemap.geo`) in the foreign member
`map_geometry`. The document's `map_frame` member (`map_frame_member`) says which frame and origin that is.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

TOWN_PROFILE = "scalablemap-town/1"  # a town's truth (`scalablemap synth --town`)
MAP_PROFILE = "scalablemap-map/1"  # a built map (`scalablemap map build`)
CHANGES_PROFILE = "scalablemap-changes/1"  # a change set (`synth --town-edits`, `map diff`)
TRUTH_POSES_NAME = "truth-poses.jsonl"  # beside a town's manifest: the frames' true poses

MAP_FRAME_DESCRIPTION = "x east, y north, metres, at the origin"
MAP_PROJECTION = "azimuthal equidistant centred on the origin, WGS 84 ellipsoid"
IDENTITY_POSE = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}

# Written precision: 1e-9 degree is about 0.1 mm on the ground, and so is 1e-4 m; both copies of a geometry
# (WGS 84 and map metres) are written to the same 0.1 mm.
LONLAT_DECIMALS = 9
METRE_DECIMALS = 4

# Matching distances recorded in the files they produce (two meanings, two names):
ELEMENT_MATCH_M = 1.0  # a map element is the same element as a truth or prior one: mean distance within this
CHANGE_MATCH_M = 2.0  # a reported change is a known change of its kind and category: mean distance within this


# The frame window: the ego-frame box a label file's elements can lie in, the range of the model that predicted
# them. A label file records it in its `model` member (`x_range`, `y_range`, ego metres, as /v1/model says); a
# file written before it was recorded is read with ASSUMED_WINDOW, the long range of the nano preset
# (x -60..60 m, y -15..15 m), and the map build's summary says how many frames that was.
ASSUMED_WINDOW: tuple[tuple[float, float], tuple[float, float]] = ((-60.0, 60.0), (-15.0, 15.0))


def label_window(doc: Mapping[str, Any]) -> tuple[tuple[float, float], tuple[float, float], bool]:
    """(x_range, y_range, recorded) of a label document: its `model` member's ranges (recorded True), else
    ASSUMED_WINDOW (recorded False). A range that is there but malformed is a ValueError naming the member."""
    model = doc.get("model")
    if not isinstance(model, Mapping) or ("x_range" not in model and "y_range" not in model):
        return (*ASSUMED_WINDOW, False)
    out = []
    for key in ("x_range", "y_range"):
        v = model.get(key)
        ok = isinstance(v, (list, tuple)) and len(v) == 2
        ok = ok and all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in v)
        if not (ok and v[0] < v[1]):
            raise ValueError(f"model.{key}: expected [min, max] in ego metres with min < max, got {v!r}")
        out.append((float(v[0]), float(v[1])))
    return out[0], out[1], True


def window_member(x_range, y_range) -> dict:
    """The ranges as a label file's `model` member records them (lists of floats, ego metres)."""
    return {"x_range": [float(v) for v in x_range], "y_range": [float(v) for v in y_range]}


def map_frame_member(origin: Mapping[str, Any] | Any) -> dict:
    """The `map_frame` member of a town, map or change set, at `origin` ({lat, lon, ellipsoid} or a
    `scalablemap.geo.MapOrigin`)."""
    if not isinstance(origin, Mapping):
        origin = {"lat": origin.lat, "lon": origin.lon, "ellipsoid": origin.ellipsoid}
    return {
        "name": "map",
        "description": MAP_FRAME_DESCRIPTION,
        "units": "metres",
        "origin": {"lat": origin["lat"], "lon": origin["lon"], "ellipsoid": origin.get("ellipsoid", "wgs84")},
        "projection": MAP_PROJECTION,
    }


def yaw_quaternion(yaw: float) -> list[float]:
    """[w, x, y, z] of a rotation by `yaw` radians about z: the rotation of a ground vehicle's pose in the
    manifest's `ego_pose` and in truth-poses.jsonl."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


__all__ = [
    "ASSUMED_WINDOW",
    "CHANGES_PROFILE",
    "CHANGE_MATCH_M",
    "ELEMENT_MATCH_M",
    "IDENTITY_POSE",
    "LONLAT_DECIMALS",
    "MAP_FRAME_DESCRIPTION",
    "MAP_PROFILE",
    "MAP_PROJECTION",
    "METRE_DECIMALS",
    "TOWN_PROFILE",
    "TRUTH_POSES_NAME",
    "label_window",
    "map_frame_member",
    "window_member",
    "yaw_quaternion",
]
