"""Geo-referenced output: the ego frame -> the map (global) frame -> WGS 84 longitude/latitude, and back.

Everything else in the project is in the nuScenes ego frame (x forward, y left, z up, metres, origin at the rear
axle on the ground). This module is the one place that leaves it, for RFC 7946 GeoJSON in WGS 84 (the `[geo]`
extra, pyproj; imported lazily, so the base install imports this module without it). It is the georeferencing
only; the WGS 84 document (`to_wgs84`, `from_wgs84`, `is_wgs84`) is `scalablemap.formats.geojson`'s, which imports
this module (never the other way).

A `GeoReference` is an ego pose (ego -> global: translation [x, y, z] metres, rotation quaternion [w, x, y, z], as
the calibration's and the manifest's `ego_pose` carry it) plus a `MapOrigin`, the WGS 84 position of the global
frame's origin. The global (map) frame is a local tangent plane at that origin: x east, y north, metres.

Conversion (docs/geo-and-uploads.md, "WGS 84 output"): global (x, y) -> an azimuthal equidistant projection
centred on the origin, inverted by pyproj: the distance from the origin and the bearing (clockwise from north,
atan2(x, y)) are kept. Two figures of the Earth:
- `sphere` (radius 6378137 m): the nuScenes devkit's convention (its pose export script moves along a great circle
  by that distance and bearing on that sphere, which is exactly the inverse spherical azimuthal equidistant
  projection); the default for the four nuScenes locations, so positions agree with the devkit's export.
- `wgs84` (the WGS 84 ellipsoid): the geodetically right local frame; the default for an explicit origin.
The two differ in scale, mostly north-south (the meridian radius of the ellipsoid is 0.22 % shorter than the sphere's
radius at 42.3 N, 0.67 % at the equator): measured with pyproj's geodesics over 16 bearings, at most 2.2 m per km
from the origin in Boston and 6.7 m per km in Singapore (10.8 m and 33.4 m at 5 km), and 0.13 m / 0.40 m at 60 m.
Which one the nuScenes maps were built on is not published; the devkit's is the only reference a user can check.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from scalablemap._extras import require
from scalablemap.geometry import ego_to_global, pose_matrix

EARTH_RADIUS_M = 6378137.0
"""The sphere of the nuScenes devkit's conversion (its EARTH_RADIUS_METERS: the WGS 84 equatorial radius)."""
ELLIPSOIDS = ("sphere", "wgs84")

# The reference origins of the nuScenes maps, (latitude, longitude) in degrees, as published in nuscenes-devkit
# (its python SDK's pose export script, scripts/export_poses, REFERENCE_COORDINATES; the devkit assumes each is
# the map's south-western corner and the origin of its global poses). How accurate they are: the devkit states no accuracy.
# The digits are float32 values printed as doubles (e.g. 103.78475189208984 = float32(103.784752)), so each is
# quantised to the float32 grid: 2**-17 degrees (7.6e-6 deg, 0.85 m at 1.3 N; 0.63 m of longitude at 42.3 N) for
# the longitudes, finer for the latitudes; and whether the maps' frames were built on the devkit's sphere is not
# published either. Treat the absolute position as good to about a metre or more (an unknown offset, the same for
# every sample of a location), the relative geometry as exact (see the module docstring).
NUSCENES_ORIGINS: dict[str, tuple[float, float]] = {
    "boston-seaport": (42.336849169438615, -71.05785369873047),
    "singapore-onenorth": (1.2882100868743724, 103.78475189208984),
    "singapore-hollandvillage": (1.2993652317780957, 103.78217697143555),
    "singapore-queenstown": (1.2782562240223188, 103.76741409301758),
}


class GeoError(ValueError):
    """A bad geo-referencing input; `field` names the parameter (e.g. `origin_lat`, `ego_pose`)."""

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}" if field else message)


def _require_pyproj() -> None:
    require("pyproj", extra="geo", what="WGS 84 output (--crs wgs84)")


@lru_cache(maxsize=64)
def _transformer(lat0: float, lon0: float, ellipsoid: str):
    """pyproj Transformer: projected (x east, y north, metres) -> (lon, lat) degrees; INVERSE for the way back."""
    _require_pyproj()
    import pyproj

    figure = f"+R={EARTH_RADIUS_M!r}" if ellipsoid == "sphere" else "+ellps=WGS84"
    pipeline = (
        f"+proj=pipeline +step +inv +proj=aeqd +lat_0={lat0!r} +lon_0={lon0!r} {figure} "
        "+step +proj=unitconvert +xy_in=rad +xy_out=deg"
    )
    return pyproj.Transformer.from_pipeline(pipeline)


def _finite_number(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise GeoError(field, f"expected a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class MapOrigin:
    """The WGS 84 position of the global frame's origin and the figure of the Earth the conversion uses."""

    lat: float
    lon: float
    ellipsoid: str = "wgs84"
    location: str | None = None

    def __post_init__(self):
        lat = _finite_number(self.lat, "origin_lat")
        lon = _finite_number(self.lon, "origin_lon")
        if not -90.0 < lat < 90.0:  # the projection is centred there: a pole has no east
            raise GeoError("origin_lat", f"latitude must be in (-90, 90) degrees, got {lat!r}")
        if not -180.0 <= lon <= 180.0:
            raise GeoError("origin_lon", f"longitude must be in [-180, 180] degrees, got {lon!r}")
        if self.ellipsoid not in ELLIPSOIDS:
            raise GeoError("ellipsoid", f"expected one of {list(ELLIPSOIDS)}, got {self.ellipsoid!r}")

    @classmethod
    def nuscenes(cls, location: str, ellipsoid: str = "sphere") -> MapOrigin:
        """The devkit's reference origin of a nuScenes map (`NUSCENES_ORIGINS`)."""
        if location not in NUSCENES_ORIGINS:
            raise GeoError(
                "location", f"unknown nuScenes location {location!r}; expected one of {sorted(NUSCENES_ORIGINS)}"
            )
        lat, lon = NUSCENES_ORIGINS[location]
        return cls(lat, lon, ellipsoid, location)

    def to_json(self) -> dict:
        out: dict[str, Any] = {"lat": self.lat, "lon": self.lon, "ellipsoid": self.ellipsoid}
        if self.location is not None:
            out["location"] = self.location
            out["source"] = "nuscenes-devkit reference origin (its pose export script); absolute accuracy about a metre"
        return out


def parse_origin(text: str) -> tuple[float, float]:
    """`LAT,LON` in degrees (the `--origin` option) -> (lat, lon); GeoError naming `origin` when malformed."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 2:
        raise GeoError("origin", f"expected LAT,LON in degrees, got {text!r}")
    try:
        lat, lon = float(parts[0]), float(parts[1])
    except ValueError:
        raise GeoError("origin", f"expected LAT,LON as two numbers in degrees, got {text!r}") from None
    MapOrigin(lat, lon)  # range checks
    return lat, lon


def _pose_parts(ego_pose: Any) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(translation, rotation) of a `scalablemap.schema.Pose` or its dict, validated by the schema."""
    from pydantic import ValidationError

    from scalablemap.schema import Pose

    if ego_pose is None:
        raise GeoError("ego_pose", "WGS 84 output needs the sample's ego pose (ego -> global), and it has none")
    if not isinstance(ego_pose, Pose):
        try:
            ego_pose = Pose.model_validate(ego_pose)
        except ValidationError as e:
            raise GeoError("ego_pose", f"invalid ego pose: {e.errors()[0]['msg']}") from None
    return tuple(ego_pose.translation), tuple(ego_pose.rotation)


class GeoReference:
    """Ego ground points <-> WGS 84 (lon, lat) for one sample: its ego pose and the map's origin."""

    def __init__(self, ego_pose: Any, origin: MapOrigin):
        self.translation, self.rotation = _pose_parts(ego_pose)
        self.origin = origin
        T = pose_matrix(self.translation, self.rotation)
        self._A = T[:2, :2]  # global xy = A @ ego xy + b, for ego ground points (z = 0)
        self._b = T[:2, 3]
        if abs(np.linalg.det(self._A)) < 1e-9:
            raise GeoError("ego_pose", "the ego pose's rotation puts the ground plane edge-on to the map")
        self._transformer = _transformer(origin.lat, origin.lon, origin.ellipsoid)

    # --- frames ----------------------------------------------------------------------------------------------
    def ego_to_global(self, points) -> np.ndarray:
        """(N, 2) ego ground points -> (N, 2) global x east, y north, metres."""
        return ego_to_global(np.asarray(points, dtype=np.float64).reshape(-1, 2), self.translation, self.rotation)[
            :, :2
        ]

    def global_to_ego(self, points) -> np.ndarray:
        """(N, 2) global x, y metres -> the (N, 2) ego ground points (z = 0) that map onto them."""
        g = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        return np.linalg.solve(self._A, (g - self._b).T).T

    def global_to_lonlat(self, points) -> np.ndarray:
        g = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        lon, lat = self._transformer.transform(g[:, 0], g[:, 1])
        return np.stack([np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)], axis=1)

    def lonlat_to_global(self, lonlat) -> np.ndarray:
        ll = np.asarray(lonlat, dtype=np.float64).reshape(-1, 2)
        x, y = self._transformer.transform(ll[:, 0], ll[:, 1], direction="INVERSE")
        return np.stack([np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)], axis=1)

    def ego_to_lonlat(self, points) -> np.ndarray:
        """(N, 2) ego ground points (metres) -> (N, 2) [lon, lat] degrees (RFC 7946 order)."""
        return self.global_to_lonlat(self.ego_to_global(points))

    def lonlat_to_ego(self, lonlat) -> np.ndarray:
        """(N, 2) [lon, lat] degrees -> (N, 2) ego ground points, metres."""
        return self.global_to_ego(self.lonlat_to_global(lonlat))

    # --- description -----------------------------------------------------------------------------------------
    def to_json(self) -> dict:
        """The `properties.georeference` member: enough to convert the document back (`GeoReference.from_json`)."""
        return {
            "origin": self.origin.to_json(),
            "projection": "azimuthal equidistant centred on the origin (global x east, y north, metres)",
            "ego_pose": {"translation": list(self.translation), "rotation": list(self.rotation)},
            "global_frame": "the map frame of the ego pose (ego -> global): x east, y north, metres, at the origin",
        }

    @classmethod
    def from_json(cls, doc: Any, field: str = "properties.georeference") -> GeoReference:
        if not isinstance(doc, Mapping) or not isinstance(doc.get("origin"), Mapping):
            raise GeoError(field, "expected an object with origin and ego_pose")
        o = doc["origin"]
        origin = MapOrigin(o.get("lat"), o.get("lon"), o.get("ellipsoid", "wgs84"), o.get("location"))
        return cls(doc.get("ego_pose"), origin)


def georeference(
    ego_pose: Any,
    *,
    location: str | None = None,
    origin_lat: float | None = None,
    origin_lon: float | None = None,
    ellipsoid: str | None = None,
) -> GeoReference:
    """A GeoReference from a nuScenes `location` or an explicit origin (`origin_lat`, `origin_lon`, degrees); one
    of the two, not both. `ellipsoid`: "sphere" (default for a nuScenes location, the devkit's convention) or
    "wgs84" (default for an explicit origin). Raises GeoError naming the parameter."""
    explicit = origin_lat is not None or origin_lon is not None
    if location is not None and explicit:
        raise GeoError("location", "give a nuScenes location or an origin latitude/longitude, not both")
    if location is not None:
        origin = MapOrigin.nuscenes(location, ellipsoid or "sphere")
    elif explicit:
        if origin_lat is None or origin_lon is None:
            raise GeoError("origin_lat" if origin_lat is None else "origin_lon", "an origin needs both lat and lon")
        origin = MapOrigin(origin_lat, origin_lon, ellipsoid or "wgs84")
    else:
        raise GeoError(
            "location", f"WGS 84 output needs a map origin: a nuScenes location {sorted(NUSCENES_ORIGINS)} or an origin"
        )
    return GeoReference(ego_pose, origin)


__all__ = [
    "EARTH_RADIUS_M",
    "NUSCENES_ORIGINS",
    "GeoError",
    "GeoReference",
    "MapOrigin",
    "georeference",
    "parse_origin",
]
