"""A town written by `scalablemap.data` reads back through `scalablemap.maps` (the two sides of the map world's
files, whose formats both take from `scalablemap.formats.mapworld`).

A small edited town (300 x 250 m) is written as the data package writes it (town.geojson, town-prior.geojson and
changes.geojson); the maps package reads each back, and its own writer writes the town again: the profile, the
map-frame member and every element agree, in map metres to the written 0.1 mm and in WGS 84 to about that.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from scalablemap.data.town import draw_plan, realise
from scalablemap.data.town_edits import changes_document, edit_town
from scalablemap.data.town_io import town_document, write_json
from scalablemap.formats import mapworld
from scalablemap.geo import MapOrigin
from scalablemap.maps.mapfile import read_changes, read_map, read_town, write_document

pytest.importorskip("pyproj")

ORIGIN = MapOrigin(42.3365, -71.0577)
HALF_UNIT = 0.5 * 10.0**-mapworld.METRE_DECIMALS  # the rounding of a written map-metre coordinate


def _coords(geom) -> np.ndarray:
    return np.asarray(geom.exterior.coords if geom.geom_type == "Polygon" else geom.coords)[:, :2]


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("town")
    plan = draw_plan(3, (300.0, 250.0))
    prior = realise(plan)
    town, changes = edit_town(plan, 4)
    obj = {"seed": 3, "edits_seed": 4}
    write_json(out / "town.geojson", town_document(town, ORIGIN, obj))
    write_json(out / "town-prior.geojson", town_document(prior, ORIGIN, obj))
    write_json(out / "changes.geojson", changes_document(changes, ORIGIN, obj))
    return out, town, changes


def test_the_town_reads_back_element_by_element(written):
    out, town, _ = written
    doc = read_town(out / "town.geojson")
    assert doc.profile == mapworld.TOWN_PROFILE
    assert doc.origin == {"lat": ORIGIN.lat, "lon": ORIGIN.lon, "ellipsoid": "wgs84"}
    truth = {e.element_id: e for e in town.elements}
    assert len(doc.features) == len(truth) and {f.element_id for f in doc.features} == set(truth)
    assert {f.category for f in doc.features} == {"divider", "ped_crossing", "boundary"}
    for f in doc.features:
        e = truth[f.element_id]
        assert (f.category, f.closed) == (e.category, e.closed), f.element_id
        np.testing.assert_allclose(f.points, _coords(e.geom), rtol=0, atol=HALF_UNIT * 1.001, err_msg=f.element_id)
    # a town is also a map the map tools accept (map eval --map town.geojson)
    assert len(read_map(out / "town-prior.geojson").features) > 0


def test_the_maps_writer_writes_the_same_town(written, tmp_path):
    out, _, _ = written
    doc = read_town(out / "town.geojson")
    write_document(tmp_path / "again.geojson", doc)
    a = json.loads((out / "town.geojson").read_text())
    b = json.loads((tmp_path / "again.geojson").read_text())
    assert b["profile"] == a["profile"] == mapworld.TOWN_PROFILE
    assert b["map_frame"] == a["map_frame"] == mapworld.map_frame_member(ORIGIN)
    assert b["town"] == a["town"]
    assert len(a["features"]) == len(b["features"])
    for fa, fb in zip(a["features"], b["features"]):
        assert fb["id"] == fa["id"] and fb["properties"] == fa["properties"], fa["id"]
        assert fb["map_geometry"] == fa["map_geometry"], fa["id"]  # metres: the same numbers, the same ring order
        assert fb["geometry"]["type"] == fa["geometry"]["type"], fa["id"]
        ga, gb = (np.asarray(f["geometry"]["coordinates"]).reshape(-1, 2) for f in (fa, fb))
        # degrees: from the rounded metres here, from the exact ones there (1e-9 degree is about 0.1 mm)
        np.testing.assert_allclose(gb, ga, rtol=0, atol=2e-9, err_msg=fa["id"])


def test_the_changes_read_back_with_their_prior_positions(written):
    out, _, changes = written
    doc = read_changes(out / "changes.geojson")
    assert doc.profile == mapworld.CHANGES_PROFILE and len(doc.features) == len(changes) > 0
    kinds = {f.properties["change"] for f in doc.features}
    assert kinds <= {"added", "removed", "moved"} and len(kinds) >= 2, kinds
    for f, c in zip(doc.features, changes):
        assert (f.properties["change"], f.category, f.properties["element_id"]) == (
            c["change"],
            c["category"],
            c["element_id"],
        )
        np.testing.assert_allclose(f.points, _coords(c["geom"]), rtol=0, atol=HALF_UNIT * 1.001)
        if c["change"] == "moved":
            prior = np.asarray(f.extra["prior_map_geometry"]["coordinates"]).reshape(-1, 2)
            np.testing.assert_allclose(prior, _coords(c["prior_geom"]), rtol=0, atol=HALF_UNIT * 1.001)


def test_truth_poses_turn_by_the_yaw_they_record():
    from scalablemap.geometry import quat_to_rot

    for yaw in (0.0, 0.7, -2.5, np.pi):
        R = quat_to_rot(np.asarray(mapworld.yaw_quaternion(yaw)))
        np.testing.assert_allclose(R[:2, :2], [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]], atol=1e-12)
        np.testing.assert_allclose(R[2], [0.0, 0.0, 1.0], atol=1e-12)
