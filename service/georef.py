"""WGS 84 answers for /v1/predict: `crs=wgs84` with `location=` (a nuScenes map) or `origin_lat=`/`origin_lon=`.

The conversion is `scalablemap.formats.geojson.to_wgs84` through a `scalablemap.geo.GeoReference` (ego -> global
by the calibration's `ego_pose`, global -> longitude/latitude about the map origin); this module checks the query parameters before the body is read, checks that the
calibration carries an ego pose before inference, and converts the finished ego-frame document. Every mistake
is a 422 naming its field (`query.location`, `query.origin_lat`, `calibration.ego_pose`, ...). The answer is
RFC 7946 GeoJSON served as `application/geo+json`; the default (`crs=ego`) is unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from scalablemap import geo

from .errors import ProblemError, field_error

Crs = Literal["ego", "wgs84"]
Location = Literal["boston-seaport", "singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown"]
assert set(Location.__args__) == set(geo.NUSCENES_ORIGINS), "keep Location in step with scalablemap.geo"

_IDENTITY_POSE = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
_QUERY_FIELDS = {"crs", "location", "origin_lat", "origin_lon", "ellipsoid"}


def _problem(e: geo.GeoError, prefix: str = "query") -> ProblemError:
    where = f"{prefix}.{e.field}" if e.field in _QUERY_FIELDS else f"calibration.{e.field}"
    return ProblemError(422, "validation-error", f"invalid {where}: {e.message}", [field_error(where, e.message)])


@dataclass(frozen=True)
class GeoRequest:
    """A validated WGS 84 request: the map origin, waiting for the sample's ego pose."""

    location: str | None
    origin_lat: float | None
    origin_lon: float | None

    def reference(self, ego_pose: Any) -> geo.GeoReference:
        """The sample's GeoReference; a missing or unusable pose is a 422 on `calibration.ego_pose`."""
        if ego_pose is None:
            msg = "crs=wgs84 needs the sample's ego pose (ego -> global) in the calibration"
            raise ProblemError(422, "validation-error", msg, [field_error("calibration.ego_pose", msg)])
        try:
            return geo.georeference(
                ego_pose, location=self.location, origin_lat=self.origin_lat, origin_lon=self.origin_lon
            )
        except geo.GeoError as e:
            raise _problem(e) from None


def geo_request(
    crs: str, location: str | None, origin_lat: float | None, origin_lon: float | None
) -> GeoRequest | None:
    """None for ego answers; a GeoRequest for `crs=wgs84`. Inconsistent parameters are a 422 before the body."""
    if crs == "ego":
        params = (("location", location), ("origin_lat", origin_lat), ("origin_lon", origin_lon))
        given = [name for name, value in params if value is not None]
        if given:
            msg = f"{', '.join(given)} only apply with crs=wgs84"
            raise ProblemError(422, "validation-error", msg, [field_error(f"query.{given[0]}", msg)])
        return None
    req = GeoRequest(location, origin_lat, origin_lon)
    try:
        geo.georeference(_IDENTITY_POSE, location=location, origin_lat=origin_lat, origin_lon=origin_lon)
    except geo.GeoError as e:
        raise _problem(e) from None
    except ModuleNotFoundError as e:  # pyproj missing: a deployment without the conversion
        msg = f"WGS 84 output is not available on this server ({e}); ask for crs=ego"
        raise ProblemError(422, "validation-error", msg, [field_error("query.crs", msg)]) from None
    return req


__all__ = ["Crs", "GeoRequest", "Location", "geo_request"]
