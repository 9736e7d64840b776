"""/v1/predict with crs=wgs84: RFC 7946 longitude/latitude answers (application/geo+json), every mistake a 422.

Against a fake predictor (no torch) on a real uvicorn server. The conversion is checked against the ego answer
of the same request: converting the WGS 84 answer back with the georeference it records gives the ego
coordinates to the millimetre, and the answer's numbers sit where an independent spherical formula puts them.
"""

from __future__ import annotations

import math

import httpx
import numpy as np
import pytest

from scalablemap import geo
from scalablemap.formats.geojson import from_wgs84
from scalablemap.service.testing import FakePredictor, ServerThread, multipart_files, synthetic_request

POSE = {"translation": [600.0, 1600.0, 0.0], "rotation": [math.cos(0.3), 0.0, 0.0, math.sin(0.3)]}  # yaw 0.6 rad


@pytest.fixture(scope="module")
def client():
    fake = FakePredictor()
    with ServerThread(predictor_factory=lambda s: fake, max_batch_size=2, max_wait_ms=2) as st:
        with httpx.Client(base_url=st.url, timeout=20) as c:
            yield c


def post(client, sample, params):
    return client.post("/v1/predict", files=multipart_files(*sample), params=params)


def problem(r, field):
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    fields = [e["field"] for e in r.json()["errors"]]
    assert field in fields, r.json()


def _spherical_destination(lat0, lon0, east, north):
    """The devkit's convention: a great circle from the origin, distance and bearing of (east, north) metres."""
    R = geo.EARTH_RADIUS_M
    d = math.hypot(east, north) / R
    brg = math.atan2(east, north)
    p0, l0 = math.radians(lat0), math.radians(lon0)
    p = math.asin(math.sin(p0) * math.cos(d) + math.cos(p0) * math.sin(d) * math.cos(brg))
    lam = l0 + math.atan2(math.sin(brg) * math.sin(d) * math.cos(p0), math.cos(d) - math.sin(p0) * math.sin(p))
    return math.degrees(lam), math.degrees(p)


def test_wgs84_answer_is_rfc7946_and_matches_the_ego_answer(client):
    sample = synthetic_request(ego_pose=POSE)
    ego = post(client, sample, {"timing": "false"})
    assert ego.status_code == 200 and ego.headers["content-type"] == "application/json"
    r = post(client, sample, {"timing": "false", "crs": "wgs84", "location": "boston-seaport"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/geo+json"
    doc, ego_doc = r.json(), ego.json()
    assert doc["type"] == "FeatureCollection" and "crs" not in doc
    assert doc["properties"]["crs"] and doc["properties"]["georeference"]
    assert len(doc["features"]) == len(ego_doc["features"]) > 0
    lat0, lon0 = geo.NUSCENES_ORIGINS["boston-seaport"]
    yaw = 0.6
    for f, e in zip(doc["features"], ego_doc["features"], strict=True):
        assert f["properties"]["category"] == e["properties"]["category"]
        assert f["geometry"]["type"] == e["geometry"]["type"]
        coords = f["geometry"]["coordinates"]
        ego_coords = e["geometry"]["coordinates"]
        if f["geometry"]["type"] == "Polygon":
            ring = np.array(coords[0])
            x, y = ring[:, 0], ring[:, 1]
            assert np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]) > 0  # counter-clockwise in lon/lat too
            coords, ego_coords = coords[0], ego_coords[0]
        for (lon, lat), (ex, ey) in zip(coords, ego_coords, strict=True):
            assert -180 <= lon <= 180 and -90 <= lat <= 90
            east = POSE["translation"][0] + math.cos(yaw) * ex - math.sin(yaw) * ey
            north = POSE["translation"][1] + math.sin(yaw) * ex + math.cos(yaw) * ey
            want_lon, want_lat = _spherical_destination(lat0, lon0, east, north)
            assert abs(lon - want_lon) * 111_000 * math.cos(math.radians(lat0)) < 0.01  # centimetre
            assert abs(lat - want_lat) * 111_000 < 0.01
    back = from_wgs84(doc)
    for f, e in zip(back["features"], ego_doc["features"], strict=True):
        np.testing.assert_allclose(
            np.array(f["geometry"]["coordinates"], dtype=object).tolist(), e["geometry"]["coordinates"], atol=2e-3
        )


def test_explicit_origin(client):
    r = post(client, synthetic_request(ego_pose=POSE), {"crs": "wgs84", "origin_lat": 48.1, "origin_lon": 11.5})
    assert r.status_code == 200 and r.headers["content-type"] == "application/geo+json"
    lon, lat = r.json()["features"][0]["geometry"]["coordinates"][0][:2]
    assert abs(lat - 48.1) < 0.05 and abs(lon - 11.5) < 0.05


@pytest.mark.parametrize(
    "params, field",
    [
        ({"crs": "wgs84"}, "query.location"),
        ({"crs": "wgs84", "location": "boston-seaport", "origin_lat": 1.0, "origin_lon": 2.0}, "query.location"),
        ({"crs": "wgs84", "origin_lat": 1.0}, "query.origin_lon"),
        ({"crs": "wgs84", "location": "atlantis"}, "query.location"),
        ({"crs": "wgs84", "origin_lat": 91.0, "origin_lon": 0.0}, "query.origin_lat"),
        ({"crs": "mercator"}, "query.crs"),
        ({"location": "boston-seaport"}, "query.location"),
    ],
)
def test_bad_parameters_are_422_naming_the_field(client, params, field):
    problem(post(client, synthetic_request(ego_pose=POSE), params), field)


def test_missing_pose_is_422_and_the_server_goes_on(client):
    problem(
        post(client, synthetic_request(), {"crs": "wgs84", "location": "singapore-onenorth"}), "calibration.ego_pose"
    )
    assert post(client, synthetic_request(), {}).status_code == 200


def test_png_answer_ignores_crs(client):
    r = client.post(
        "/v1/predict",
        files=multipart_files(*synthetic_request(ego_pose=POSE)),
        params={"crs": "wgs84", "location": "boston-seaport"},
        headers={"Accept": "image/png"},
    )
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"


def test_openapi_documents_the_geo_answer(client):
    op = client.get("/openapi.json").json()["paths"]["/v1/predict"]["post"]
    assert "application/geo+json" in op["responses"]["200"]["content"]
    names = {p["name"] for p in op["parameters"]}
    assert {"crs", "location", "origin_lat", "origin_lon"} <= names
