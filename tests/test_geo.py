"""WGS 84 output (`scalablemap.geo`, the [geo] extra): ego -> global -> longitude/latitude and back, checked
against conversions written here (the great-circle destination of the nuScenes devkit's sphere, and a local
ellipsoidal expansion), ring orientation, RFC 7946 validity, the decoder's way back, and `label --crs wgs84`."""

from __future__ import annotations

import asyncio
import json
import math

import numpy as np
import pytest

pytest.importorskip("pyproj")

from scalablemap.client import MapPrediction
from scalablemap.client.label import FAILURES_NAME, INDEX_NAME, label_manifest, output_path
from scalablemap.client.testing import StandInServer, write_synthetic_manifest
from scalablemap.formats.geojson import (
    DECIMALS,
    MEDIA_TYPE,
    decode_feature_collection,
    feature_collection,
    from_wgs84,
    is_wgs84,
    to_wgs84,
)
from scalablemap.geo import (
    EARTH_RADIUS_M,
    NUSCENES_ORIGINS,
    GeoError,
    GeoReference,
    MapOrigin,
    georeference,
    parse_origin,
)
from scalablemap.geometry import signed_area
from scalablemap.schema import Pose


def yaw_pose(tx: float, ty: float, yaw_deg: float, tz: float = 0.0) -> Pose:
    h = math.radians(yaw_deg) / 2
    return Pose(translation=(tx, ty, tz), rotation=(math.cos(h), 0.0, 0.0, math.sin(h)))


def great_circle(lat0: float, lon0: float, east: float, north: float, radius: float = EARTH_RADIUS_M):
    """The devkit's spherical convention, written out: move `hypot(east, north)` metres along the great circle
    of bearing atan2(east, north) (clockwise from north) from (lat0, lon0). Returns (lon, lat) degrees."""
    lat1, lon1 = math.radians(lat0), math.radians(lon0)
    bearing = math.atan2(east, north)
    d = math.hypot(east, north) / radius
    lat2 = math.asin(math.sin(lat1) * math.cos(d) + math.cos(lat1) * math.sin(d) * math.cos(bearing))
    lon2 = lon1 + math.atan2(
        math.sin(bearing) * math.sin(d) * math.cos(lat1), math.cos(d) - math.sin(lat1) * math.sin(lat2)
    )
    return math.degrees(lon2), math.degrees(lat2)


def metres_apart(a, b, lat: float) -> float:
    """Distance in metres between two nearby (lon, lat) positions (a flat-Earth estimate, enough at cm scale)."""
    dlat = math.radians(b[1] - a[1]) * 6.36e6
    dlon = math.radians(b[0] - a[0]) * 6.378e6 * math.cos(math.radians(lat))
    return math.hypot(dlat, dlon)


# --- conversions ---------------------------------------------------------------------------------------------------
def test_known_point_boston_matches_the_devkit_sphere_and_round_trips():
    lat0, lon0 = NUSCENES_ORIGINS["boston-seaport"]
    pose = yaw_pose(612.5, 1803.25, 30.0)
    g = georeference(pose, location="boston-seaport")
    ego = np.array([[10.0, 5.0], [-40.0, 12.5], [0.0, 0.0]])
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    expected = []
    for x, y in ego:  # ego -> global by hand: yaw 30 degrees, then the translation
        e, n = 612.5 + c * x - s * y, 1803.25 + s * x + c * y
        expected.append(great_circle(lat0, lon0, e, n))
    got = g.ego_to_lonlat(ego)
    for (lon, lat), (elon, elat) in zip(got, expected, strict=True):
        assert -71.1 < lon < -71.0 and 42.3 < lat < 42.4  # [lon, lat] order, in Boston
        assert metres_apart((lon, lat), (elon, elat), lat) < 1e-3
    back = g.lonlat_to_ego(np.round(got, DECIMALS))
    assert np.abs(back - ego).max() < 0.01  # a centimetre round trip (in fact well under a millimetre)
    assert np.abs(back - ego).max() < 1e-3


def test_explicit_origin_uses_the_ellipsoid():
    """An explicit origin converts on the WGS 84 ellipsoid: compared with the local expansion lat = lat0 + n / M,
    lon = lon0 + e / (N cos lat0) (meridian and prime-vertical radii, written here), good to ~2 mm at 100 m."""
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    lat0, lon0 = 48.137154, 11.576124
    phi = math.radians(lat0)
    M = a * (1 - e2) / (1 - e2 * math.sin(phi) ** 2) ** 1.5
    N = a / math.sqrt(1 - e2 * math.sin(phi) ** 2)
    g = georeference(yaw_pose(0.0, 0.0, 0.0), origin_lat=lat0, origin_lon=lon0)
    assert g.origin.ellipsoid == "wgs84"
    for east, north in ((80.0, -60.0), (-35.0, 90.0), (0.0, 100.0)):
        lon, lat = g.global_to_lonlat([[east, north]])[0]
        elat = lat0 + math.degrees(north / M)
        elon = lon0 + math.degrees(east / (N * math.cos(phi)))
        assert metres_apart((lon, lat), (elon, elat), lat0) < 0.005
    # the sphere would be off by decimetres here already: the two conventions are really different
    sphere = GeoReference(yaw_pose(0.0, 0.0, 0.0), MapOrigin(lat0, lon0, "sphere"))
    lon_s, lat_s = sphere.global_to_lonlat([[0.0, 100.0]])[0]
    lon_e, lat_e = g.global_to_lonlat([[0.0, 100.0]])[0]
    assert metres_apart((lon_s, lat_s), (lon_e, lat_e), lat0) > 0.1


def test_inverse_with_a_tilted_pose():
    """global_to_ego inverts ego_to_global for ground points even when the pose has roll and pitch."""
    q = np.array([0.98, 0.05, -0.03, 0.19])
    pose = Pose(translation=(1500.0, -200.0, 3.0), rotation=tuple(q / np.linalg.norm(q)))
    g = georeference(pose, location="singapore-onenorth")
    pts = np.array([[30.0, -7.5], [-55.0, 14.0], [1.0, 1.0]])
    assert np.abs(g.global_to_ego(g.ego_to_global(pts)) - pts).max() < 1e-9
    assert np.abs(g.lonlat_to_ego(g.ego_to_lonlat(pts)) - pts).max() < 1e-6


def test_parameter_errors_name_the_parameter():
    with pytest.raises(GeoError) as e:
        georeference(None, location="boston-seaport")
    assert e.value.field == "ego_pose"
    with pytest.raises(GeoError) as e:
        georeference(yaw_pose(0, 0, 0), location="mars-base")
    assert e.value.field == "location" and "boston-seaport" in str(e.value)
    with pytest.raises(GeoError) as e:
        georeference(yaw_pose(0, 0, 0), location="boston-seaport", origin_lat=1.0, origin_lon=2.0)
    assert e.value.field == "location"
    with pytest.raises(GeoError) as e:
        georeference(yaw_pose(0, 0, 0), origin_lat=91.0, origin_lon=0.0)
    assert e.value.field == "origin_lat"
    with pytest.raises(GeoError) as e:
        georeference(yaw_pose(0, 0, 0), origin_lat=10.0)
    assert e.value.field == "origin_lon"
    with pytest.raises(GeoError) as e:
        georeference(yaw_pose(0, 0, 0))
    assert e.value.field == "location"
    with pytest.raises(GeoError) as e:
        georeference({"translation": [0, 0, 0], "rotation": [0, 0, 0, 0]}, location="boston-seaport")
    assert e.value.field == "ego_pose"
    assert parse_origin(" 48.1, 11.5 ") == (48.1, 11.5)
    for bad in ("48.1", "a,b", "48,200", "1,2,3"):
        with pytest.raises(GeoError):
            parse_origin(bad)


# --- documents -----------------------------------------------------------------------------------------------------
ELEMENTS = [
    {"category": "ped_crossing", "score": 0.9, "points": [[5, -2], [5, 2], [9, 2], [9, -2], [5, -2]], "closed": True},
    {"category": "divider", "score": 0.8, "points": [[-30, 1.5], [0, 1.6], [30, 1.75]], "closed": False, "query_id": 7},
    {"category": "boundary", "score": 0.7, "points": [[0, 0], [4, 0], [4, 3], [0, 3], [0, 0]], "closed": True},
]


def _check_rfc7946(doc: dict) -> None:
    """The rules of RFC 7946 a consumer relies on, checked directly."""
    assert doc["type"] == "FeatureCollection" and "crs" not in doc  # section 4: no crs member
    assert doc["properties"]["crs"] == "OGC:CRS84"
    json.dumps(doc, allow_nan=False)
    for feat in doc["features"]:
        assert feat["type"] == "Feature" and isinstance(feat["properties"], dict)
        geom = feat["geometry"]
        rings = geom["coordinates"] if geom["type"] == "Polygon" else [geom["coordinates"]]
        for k, ring in enumerate(rings):
            for pos in ring:
                assert len(pos) == 2
                lon, lat = pos
                assert -180 <= lon <= 180 and -90 <= lat <= 90
                assert round(lon, DECIMALS) == lon and round(lat, DECIMALS) == lat
            if geom["type"] == "Polygon":
                assert len(ring) >= 4 and ring[0] == ring[-1]  # a closed linear ring
                area = signed_area(np.array(ring))
                assert area > 0 if k == 0 else area < 0  # exterior counter-clockwise, holes clockwise


@pytest.mark.parametrize("yaw", [0.0, 137.0, 251.0])
@pytest.mark.parametrize("location", sorted(NUSCENES_ORIGINS))
def test_encoder_writes_valid_rfc7946_counter_clockwise(location, yaw):
    g = georeference(yaw_pose(812.0, 1190.0, yaw), location=location)
    doc = feature_collection(ELEMENTS, model_info={"preset": "nano"}, sample_id="s1", georeference=g)
    _check_rfc7946(doc)
    assert doc["frame"]["name"] == "wgs84" and doc["sample_id"] == "s1" and doc["model"] == {"preset": "nano"}
    assert doc["properties"]["georeference"]["origin"]["location"] == location
    kinds = [f["geometry"]["type"] for f in doc["features"]]
    assert kinds == ["Polygon", "LineString", "Polygon"]
    assert doc["features"][1]["properties"]["query_id"] == 7 and doc["features"][0]["id"] == 0
    # the divider keeps its direction: its first vertex is the one 30 m behind the ego
    first = g.lonlat_to_ego([doc["features"][1]["geometry"]["coordinates"][0]])[0]
    assert np.allclose(first, [-30, 1.5], atol=1e-3)


def test_the_old_call_signature_is_unchanged():
    doc = feature_collection(ELEMENTS, model_info=None)
    assert doc["frame"]["name"] == "ego" and "properties" not in doc
    assert doc["features"][2]["geometry"]["coordinates"][0][0] == [0.0, 0.0]


def test_holes_are_wound_clockwise_and_a_clockwise_exterior_is_turned():
    g = georeference(yaw_pose(0.0, 0.0, 45.0), origin_lat=1.3, origin_lon=103.8)
    cw_outer = [[0, 0], [0, 10], [10, 10], [10, 0], [0, 0]]  # clockwise in x forward / y left
    ccw_hole = [[2, 2], [8, 2], [8, 8], [2, 8], [2, 2]]
    doc = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [cw_outer, ccw_hole]},
         "properties": {"category": "boundary", "score": 0.5}},
    ]}  # fmt: skip
    out = to_wgs84(doc, g)
    _check_rfc7946(out)


def test_decoder_converts_back_to_ego():
    g = georeference(yaw_pose(-2500.0, 400.0, 200.0), location="singapore-queenstown")
    doc = json.loads(json.dumps(feature_collection(ELEMENTS, model_info=None, sample_id="s9", georeference=g)))
    back = decode_feature_collection(doc)
    assert back.frame["name"] == "ego" and back.sample_id == "s9"
    for got, want in zip(back.elements, ELEMENTS, strict=True):
        assert got["category"] == want["category"] and got["closed"] == want["closed"]
        # the polygon may start at another vertex after re-winding; compare as sets of vertices
        assert {tuple(np.round(p, 3)) for p in got["points"]} == {tuple(map(float, p)) for p in want["points"]}
    pred = MapPrediction.from_geojson(doc)  # the client (and so render and eval) reads WGS 84 files
    assert pred.frame["name"] == "ego" and len(pred.elements) == 3
    assert from_wgs84(doc)["frame"]["name"] == "ego"


def test_one_wgs84_detection_and_no_import_cycle():
    """`formats.geojson.is_wgs84` is the one detection (the label folder's frame uses it), and `scalablemap.geo`
    (the georeferencing maths) imports nothing of `scalablemap.formats`, which owns the WGS 84 document."""
    import ast
    import inspect

    from scalablemap import geo, labelfolder

    ego = feature_collection(ELEMENTS, model_info=None, sample_id="x")
    pose = {"translation": [100.0, 200.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    wgs = to_wgs84(ego, georeference(pose, location="boston-seaport"))
    _check_rfc7946(wgs)
    assert MEDIA_TYPE == "application/geo+json"
    assert is_wgs84(wgs) and not is_wgs84(ego) and not is_wgs84([]) and not is_wgs84(None)
    assert is_wgs84({"frame": {"name": "wgs84"}}) and is_wgs84({"profile": "scalablemap-wgs84/1"})
    assert labelfolder.document_frame(wgs) == "wgs84" and labelfolder.document_frame(ego) == "ego"
    tree = ast.parse(inspect.getsource(geo))
    imported = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    imported += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert not [m for m in imported if m and m.startswith("scalablemap.formats")], imported


# --- label --crs wgs84 -------------------------------------------------------------------------------------------
def test_label_crs_wgs84_end_to_end(tmp_path):
    pose = {"translation": [1010.5, 620.25, 0.0], "rotation": [math.cos(0.3), 0.0, 0.0, math.sin(0.3)]}
    m = write_synthetic_manifest(tmp_path / "ds", 3, ego_pose=pose)
    with m.open("a", encoding="utf-8") as f:  # one more sample, without a pose
        line = json.loads(m.read_text().splitlines()[0])
        line["sample_id"] = "no-pose"
        del line["ego_pose"]
        f.write(json.dumps(line) + "\n")
    out = tmp_path / "out"
    with StandInServer() as srv:
        summary = asyncio.run(label_manifest(m, [srv.url], out, crs="wgs84", location="boston-seaport", retries=0))
        ego_out = tmp_path / "ego"
        asyncio.run(label_manifest(m, [srv.url], ego_out, retries=0))
    assert summary.ok == 3 and summary.failed == 1
    failure = json.loads((out / FAILURES_NAME).read_text())
    assert failure["sample_id"] == "no-pose" and failure["field"] == "ego_pose"
    g = GeoReference(pose, MapOrigin.nuscenes("boston-seaport"))
    for sid in ("sample-0000", "sample-0001", "sample-0002"):
        doc = json.loads(output_path(out, sid).read_text())
        _check_rfc7946(doc)
        assert doc["sample_id"] == sid
        ego = json.loads(output_path(ego_out, sid).read_text())
        assert len(doc["features"]) == len(ego["features"]) > 0
        for fw, fe in zip(doc["features"], ego["features"], strict=True):
            assert fw["properties"]["category"] == fe["properties"]["category"]
            if fe["geometry"]["type"] == "LineString":  # same vertices, same order, back in ego metres
                back = g.lonlat_to_ego(fw["geometry"]["coordinates"])
                assert np.abs(back - np.array(fe["geometry"]["coordinates"])).max() < 1e-3
    index = [json.loads(x) for x in (out / INDEX_NAME).read_text().splitlines()]
    assert {d["crs"] for d in index} == {"wgs84"}


def test_label_cli_geo_usage_errors(tmp_path, capsys):
    from scalablemap.cli import main

    m = write_synthetic_manifest(tmp_path / "ds", 1)
    base = ["label", "--manifest", str(m), "--server", "http://127.0.0.1:9", "--out", str(tmp_path / "o")]
    for extra, needle in (
        (["--crs", "wgs84"], "exactly one of --location"),
        (["--crs", "wgs84", "--origin", "95,10"], "latitude"),
        (["--location", "boston-seaport"], "need --crs wgs84"),
        (["--crs", "wgs84", "--origin", "1,2", "--location", "boston-seaport"], "exactly one"),
    ):
        assert main([*base, *extra]) == 2
        assert needle in capsys.readouterr().err
