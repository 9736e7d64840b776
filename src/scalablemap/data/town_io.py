"""The files of a town dataset: town.geojson (profile `scalablemap-town/1`), changes.geojson
(`scalablemap-changes/1`), truth-poses.jsonl and the manifest lines of the frames. Their profiles, the map-frame
member, the decimals and the names are `scalablemap.formats.mapworld`'s (the maps package reads them from there).

GeoJSON here is RFC 7946: geometry in WGS 84 [longitude, latitude] degrees; each feature also carries its
geometry in the town's map frame (x east, y north, metres, at the origin) in the foreign member `map_geometry`.
The map frame <-> WGS 84 conversion is `scalablemap.geo`'s azimuthal equidistant projection centred on the
origin, WGS 84 ellipsoid (pyproj, the `[geo]` extra).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from scalablemap.formats.mapworld import (
    IDENTITY_POSE,
    LONLAT_DECIMALS,
    MAP_FRAME_DESCRIPTION,
    METRE_DECIMALS,
    TOWN_PROFILE,
    map_frame_member,
)
from scalablemap.geo import GeoReference, MapOrigin


def town_member(town, origin: MapOrigin, drives: int, frames: int, pose_noise, edits_seed) -> dict:
    """The `town` object of dataset.json and of the GeoJSON files."""
    return {
        "seed": int(town.plan.seed),
        "edits_seed": None if edits_seed is None else int(edits_seed),
        "drives": int(drives),
        "frames": int(frames),
        "origin": {"lat": origin.lat, "lon": origin.lon, "ellipsoid": origin.ellipsoid},
        "bounds": [float(v) for v in town.bounds],
        "area_km2": round(town.area_km2, 6),
        "pose_noise": None if pose_noise is None else [float(pose_noise[0]), float(pose_noise[1])],
        "map_frame": MAP_FRAME_DESCRIPTION,
    }


def _coords(geom) -> list[np.ndarray]:
    if geom.geom_type == "Polygon":
        return [np.asarray(geom.exterior.coords)[:, :2]]
    return [np.asarray(geom.coords)[:, :2]]


def geometry_pair(geom, georef: GeoReference) -> tuple[dict, dict]:
    """(WGS 84 geometry, map geometry) of a LineString or a one-ring Polygon (rings keep first == last)."""
    rings = _coords(geom)
    ll = [np.round(georef.global_to_lonlat(r), LONLAT_DECIMALS) + 0.0 for r in rings]
    mp = [np.round(r, METRE_DECIMALS) + 0.0 for r in rings]
    for a, b in ((ll, rings), (mp, rings)):
        for r, src in zip(a, b):
            if np.array_equal(src[0], src[-1]):
                r[-1] = r[0]
    if geom.geom_type == "Polygon":
        return (
            {"type": "Polygon", "coordinates": [ll[0].tolist()]},
            {"type": "Polygon", "coordinates": [mp[0].tolist()]},
        )
    return (
        {"type": "LineString", "coordinates": ll[0].tolist()},
        {"type": "LineString", "coordinates": mp[0].tolist()},
    )


def element_feature(e, georef: GeoReference) -> dict:
    geo, mp = geometry_pair(e.geom, georef)
    return {
        "type": "Feature",
        "id": e.element_id,
        "geometry": geo,
        "properties": {
            "category": e.category,
            "element_id": e.element_id,
            "closed": bool(e.closed),
            "style": e.style if e.category == "divider" else None,
        },
        "map_geometry": mp,
    }


def georef_for(origin: MapOrigin) -> GeoReference:
    """Map frame == the global frame of the ego poses: an identity ego pose at the origin."""
    return GeoReference(IDENTITY_POSE, origin)


def town_document(town, origin: MapOrigin, town_obj: dict) -> dict:
    """The town's truth as an RFC 7946 FeatureCollection (profile scalablemap-town/1)."""
    georef = georef_for(origin)
    return {
        "type": "FeatureCollection",
        "profile": TOWN_PROFILE,
        "map_frame": map_frame_member(origin),
        "town": town_obj,
        "features": [element_feature(e, georef) for e in town.elements],
    }


def write_json(path: Path, doc: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, separators=(",", ":")) + "\n", encoding="utf-8")
    tmp.replace(path)


def truth_pose_line(sample_id: str, drive_id: str, timestamp: int, translation, rotation) -> str:
    from scalablemap.schema import Pose

    # through the schema's Pose, like the manifest's ego_pose (it normalises the quaternion): equal poses, equal text
    pose = Pose.model_validate(
        {"translation": [float(v) for v in translation], "rotation": [float(v) for v in rotation]}
    )
    rec = {"sample_id": sample_id, "drive_id": drive_id, "timestamp": int(timestamp), "ego_pose": pose.model_dump()}
    return json.dumps(rec, separators=(",", ":"))


__all__ = [
    "element_feature",
    "geometry_pair",
    "georef_for",
    "town_document",
    "town_member",
    "truth_pose_line",
    "write_json",
]
