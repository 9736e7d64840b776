"""The map tools' files: built maps, town truths and change sets (read, validate, write).

All three are RFC 7946 FeatureCollections (geometry in WGS 84 [longitude, latitude] degrees) that open in QGIS or
geojson.io as they are. Each feature also carries `map_geometry`, the same geometry in the map frame (x east,
y north, metres, at the document's origin), and the document carries `map_frame` with that origin:
- a map (`profile` "scalablemap-map/1", written by `scalablemap map build`); beside it `<name>.map-frame.geojson`
  holds the same features in map metres only;
- a town truth (`profile` "scalablemap-town/1", written by `scalablemap synth --town`);
- a change set (`profile` "scalablemap-changes/1", written by `synth --town-edits` and `map diff`).
Dividers are LineStrings, boundaries LineStrings (closed rings repeat their first position and say
`closed: true`), pedestrian crossings Polygons. Every problem is a `MapInputError` naming the file and field.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scalablemap.formats.mapworld import (
    CHANGES_PROFILE,
    IDENTITY_POSE,
    LONLAT_DECIMALS,
    MAP_PROFILE,
    METRE_DECIMALS,
    TOWN_PROFILE,
    map_frame_member,
)
from scalablemap.geometry import CLASSES, orient_ring
from scalablemap.maps.frames import MapInputError


@dataclass
class MapFeature:
    """One element of a map, a town or a change set, in the map frame."""

    category: str
    points: np.ndarray  # (P, 2) map metres; closed rings repeat the first point
    closed: bool
    properties: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)  # other foreign members of the feature (e.g. prior_map_geometry)

    @property
    def element_id(self) -> str | None:
        return self.properties.get("element_id")


@dataclass
class MapDocument:
    profile: str
    origin: dict  # {"lat", "lon", "ellipsoid"}
    features: list[MapFeature]
    members: dict = field(default_factory=dict)  # other top-level members (town, map, ...)
    path: str = "<memory>"


class Projection:
    """Map frame metres <-> WGS 84 (lon, lat) at an origin (scalablemap.geo's projection; the [geo] extra)."""

    def __init__(self, origin: dict):
        from scalablemap.geo import GeoReference, MapOrigin

        o = MapOrigin(float(origin["lat"]), float(origin["lon"]), origin.get("ellipsoid", "wgs84"))
        self.origin = {"lat": o.lat, "lon": o.lon, "ellipsoid": o.ellipsoid}
        self._ref = GeoReference(IDENTITY_POSE, o)

    def to_lonlat(self, points: np.ndarray) -> np.ndarray:
        return self._ref.global_to_lonlat(points)

    def to_map(self, lonlat: np.ndarray) -> np.ndarray:
        return self._ref.lonlat_to_global(lonlat)


def same_origin(a: dict, b: dict, tol_deg: float = 1e-7) -> bool:
    return abs(float(a["lat"]) - float(b["lat"])) <= tol_deg and abs(float(a["lon"]) - float(b["lon"])) <= tol_deg


def geometry(points: np.ndarray, closed: bool, category: str, decimals: int | None) -> dict:
    p = np.asarray(points, dtype=np.float64)
    if decimals is not None:
        p = np.round(p, decimals) + 0.0
    if category == "ped_crossing" and closed and len(p) >= 4:
        return {"type": "Polygon", "coordinates": [orient_ring(p, clockwise=False).tolist()]}
    return {"type": "LineString", "coordinates": p.tolist()}


def _feature_json(f: MapFeature, proj: Projection | None, fid: Any) -> dict:
    metres = geometry(f.points, f.closed, f.category, METRE_DECIMALS)
    if proj is None:
        geom = metres
    else:
        ll = proj.to_lonlat(f.points)
        geom = geometry(ll, f.closed, f.category, LONLAT_DECIMALS)
        if geom["type"] == "Polygon":  # the same ring order in both: orient in metres, convert vertex by vertex
            ring = np.asarray(metres["coordinates"][0], dtype=np.float64)
            geom = {"type": "Polygon", "coordinates": [np.round(proj.to_lonlat(ring), LONLAT_DECIMALS).tolist()]}
    props = {"category": f.category, "closed": bool(f.closed), **f.properties}
    out = {"type": "Feature", "id": fid, "geometry": geom, "properties": props}
    if proj is not None:
        out["map_geometry"] = metres
    out.update(f.extra)
    return out


def document_json(doc: MapDocument, *, map_frame_only: bool = False) -> dict:
    proj = None if map_frame_only else Projection(doc.origin)
    feats = [
        _feature_json(f, proj, f.element_id if f.element_id is not None else i) for i, f in enumerate(doc.features)
    ]
    out: dict[str, Any] = {"type": "FeatureCollection", "profile": doc.profile}
    if map_frame_only:
        out["crs_note"] = "NOT WGS 84: positions are map-frame metres (x east, y north) at map_frame.origin"
    out["map_frame"] = map_frame_member(doc.origin)
    out.update(doc.members)
    out["features"] = feats
    return out


def write_document(path: Path | str, doc: MapDocument, *, map_frame_only: bool = False) -> None:
    """Write the document atomically (`write_atomic`): the old file stays whole until the new one is."""
    data = json.dumps(document_json(doc, map_frame_only=map_frame_only), ensure_ascii=False, allow_nan=False)
    write_atomic(Path(path), (data + "\n").encode("utf-8"))


def temp_name(path: Path) -> Path:
    return path.parent / f".{path.name}.{os.getpid()}.tmp"


def write_atomic(path: Path, data: bytes) -> None:
    """`data` to a temporary file beside `path` (fsync'ed), then renamed over it: a reader, or a crash at any
    moment, sees the old file or the new one, never a part. The temporary file is removed on any error; one
    left by a SIGKILL is removed by the next `remove_stale_temps` of that path."""
    from scalablemap.maps.faults import fault_point

    tmp = temp_name(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        fault_point("write")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def remove_stale_temps(path: Path) -> int:
    """Remove the temporary files an interrupted writer of `path` left (`.<name>.<pid>.tmp`); how many."""
    path = Path(path)
    pat = re.compile(r"^\." + re.escape(path.name) + r"\.\d+\.tmp$")
    n = 0
    if path.parent.is_dir():
        for entry in os.scandir(path.parent):
            if pat.match(entry.name) and entry.is_file(follow_symlinks=False):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(entry.path)
                    n += 1
    return n


def map_frame_path(path: Path | str) -> Path:
    """`town-map.geojson` -> `town-map.map-frame.geojson` (the map-frame copy beside a map)."""
    p = Path(path)
    stem = p.name[: -len(".geojson")] if p.name.endswith(".geojson") else p.name
    return p.with_name(stem + ".map-frame.geojson")


# --- reading ---------------------------------------------------------------------------------------------------
def _points(geom: Any, where: str) -> tuple[np.ndarray, str]:
    if not isinstance(geom, dict) or geom.get("type") not in ("LineString", "Polygon"):
        raise MapInputError(where, "expected a LineString or Polygon geometry")
    coords = geom.get("coordinates")
    if geom["type"] == "Polygon":
        if not isinstance(coords, list) or not coords:
            raise MapInputError(where, "a Polygon needs a ring")
        coords = coords[0]
    try:
        p = np.asarray(coords, dtype=np.float64)[:, :2]
    except (TypeError, ValueError, IndexError):
        raise MapInputError(where, "coordinates must be a list of [x, y] positions") from None
    if len(p) < 2 or not np.isfinite(p).all():
        raise MapInputError(where, "coordinates need at least two finite positions")
    return p, geom["type"]


def _read_feature(ft: Any, i: int, proj_fn, where: str) -> MapFeature:
    w = f"{where} features[{i}]"
    if not isinstance(ft, dict) or not isinstance(ft.get("properties"), dict):
        raise MapInputError(w, "expected a Feature with properties")
    props = dict(ft["properties"])
    cat = props.pop("category", None)
    if cat not in CLASSES:
        raise MapInputError(f"{w}.properties.category", f"expected one of {list(CLASSES)}, got {cat!r}")
    if "map_geometry" in ft:
        pts, gtype = _points(ft["map_geometry"], f"{w}.map_geometry")
    else:
        pts, gtype = _points(ft.get("geometry"), f"{w}.geometry")
        pts = proj_fn()(pts)
    closed = bool(props.pop("closed", gtype == "Polygon")) or gtype == "Polygon"
    if closed and not np.array_equal(pts[0], pts[-1]):
        pts = np.concatenate([pts, pts[:1]])
    if props.get("element_id") is None and isinstance(ft.get("id"), (str, int)):
        props["element_id"] = str(ft["id"])
    extra = {k: v for k, v in ft.items() if k not in ("type", "id", "geometry", "properties", "map_geometry")}
    return MapFeature(cat, pts, closed, props, extra)


def read_document(path: Path | str, profiles: tuple[str, ...], what: str) -> MapDocument:
    """Read a map, town or change file whose `profile` is one of `profiles`; errors say what was expected."""
    path = Path(path)
    try:
        doc = json.loads(path.read_bytes())
    except OSError as e:
        raise MapInputError(path, f"cannot read {what}: {e.strerror or e}") from None
    except ValueError as e:
        raise MapInputError(path, f"not JSON ({e}); expected {what}") from None
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection" or not isinstance(doc.get("features"), list):
        raise MapInputError(path, f"not a GeoJSON FeatureCollection; expected {what}")
    if doc.get("profile") not in profiles:
        raise MapInputError(path, f"profile {doc.get('profile')!r} is not {what} (expected {' or '.join(profiles)})")
    frame = doc.get("map_frame")
    if not isinstance(frame, dict) or not isinstance(frame.get("origin"), dict):
        raise MapInputError(f"{path} map_frame.origin", f"missing: {what} must record its map origin")
    origin = frame["origin"]
    if not all(isinstance(origin.get(k), (int, float)) for k in ("lat", "lon")):
        raise MapInputError(f"{path} map_frame.origin", "expected {lat, lon} in degrees")
    cache: dict = {}

    def proj_fn():
        if "p" not in cache:
            cache["p"] = Projection(origin).to_map
        return cache["p"]

    feats = [_read_feature(ft, i, proj_fn, str(path)) for i, ft in enumerate(doc["features"])]
    members = {k: v for k, v in doc.items() if k not in ("type", "profile", "map_frame", "features", "crs_note")}
    return MapDocument(doc["profile"], dict(origin), feats, members, str(path))


def read_map(path: Path | str) -> MapDocument:
    """A map written by `map build` (or a town truth, which is a map of the truth)."""
    return read_document(path, (MAP_PROFILE, TOWN_PROFILE), "a map (from `scalablemap map build` or a town.geojson)")


def read_town(path: Path | str) -> MapDocument:
    return read_document(path, (TOWN_PROFILE,), "a town truth (town.geojson from `scalablemap synth --town`)")


def read_changes(path: Path | str) -> MapDocument:
    return read_document(path, (CHANGES_PROFILE,), "a change set (changes.geojson)")
