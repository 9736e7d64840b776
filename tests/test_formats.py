"""The wire formats' one owner each (`scalablemap.formats`): manifest, GeoJSON profile, problem+json."""

import json
import subprocess
import sys

import httpx
import numpy as np
import pytest

from scalablemap.formats import geojson as G
from scalablemap.formats import manifest as M
from scalablemap.formats import problem as P
from scalablemap.geometry import CAMERA_ORDER, EGO_FRAME, nuscenes_rig, signed_area
from scalablemap.schema import Pose


def _line(sid="s0", **kw):
    doc = {
        "sample_id": sid,
        "images": {c: f"img/{c}/{sid}.jpg" for c in CAMERA_ORDER},
        "cameras": nuscenes_rig()["cameras"],
        "vectors": [{"category": "divider", "points": [[0, 0], [10, 0]]}],
    }
    doc.update(kw)
    return doc


# --- manifest ------------------------------------------------------------------------------------------------------
def test_manifest_error_text_names_file_line_and_field():
    e = M.ManifestError("d/manifest.jsonl", 3, "cameras.CAM_FRONT.intrinsics", "bad", sample_id="x")
    assert str(e) == "d/manifest.jsonl line 3, field cameras.CAM_FRONT.intrinsics: bad"
    assert (e.path, e.line_no, e.field, e.message, e.reason, e.sample_id) == (
        "d/manifest.jsonl",
        3,
        "cameras.CAM_FRONT.intrinsics",
        "bad",
        "bad",
        "x",
    )
    assert str(M.ManifestError("m.jsonl", 2, None, "invalid JSON")) == "m.jsonl line 2: invalid JSON"
    assert str(M.ManifestError("dataset.json", None, "x_range", "bad")) == "dataset.json, field x_range: bad"
    assert isinstance(e, ValueError)


def test_one_manifest_error_type_everywhere():
    from scalablemap.client import _manifest as client_manifest
    from scalablemap.data import manifest as data_manifest

    assert client_manifest.ManifestError is data_manifest.ManifestError is M.ManifestError
    assert client_manifest.read_manifest is data_manifest.read_manifest is M.read_manifest
    assert data_manifest.write_manifest is M.write_manifest


def test_iter_lines_keeps_going_and_read_stops_at_the_first_error(tmp_path):
    bad_cam = _line("b")
    bad_cam["cameras"] = dict(bad_cam["cameras"])
    bad_cam["cameras"]["CAM_FRONT"] = {**bad_cam["cameras"]["CAM_FRONT"], "intrinsics": "nope"}
    p = tmp_path / "manifest.jsonl"
    p.write_bytes(
        b"\n".join(
            [
                json.dumps(_line("a")).encode(),
                b"",
                b"{oops",
                json.dumps(bad_cam).encode(),
                b"\xff\xfe",
                json.dumps(_line("c")).encode(),
            ]
        )
        + b"\n"
    )
    got = list(M.iter_manifest_lines(tmp_path))  # a folder means its manifest.jsonl
    assert [ml.line_no for ml in got] == [1, 3, 4, 5, 6]
    assert got[0].sample.sample_id == "a" and got[-1].sample.sample_id == "c"
    assert "invalid JSON" in got[1].error.message and got[1].error.field is None
    assert got[2].error.field == "cameras.CAM_FRONT.intrinsics" and got[2].error.sample_id == "b"
    assert f"{p} line 4, field cameras.CAM_FRONT.intrinsics: " in str(got[2].error)
    assert "not UTF-8" in got[3].error.message
    with pytest.raises(M.ManifestError) as e:
        list(M.read_manifest(p))
    assert e.value.line_no == 3
    assert M.count_manifest_lines(p) == 5


def test_read_manifest_missing_file_and_duplicates(tmp_path):
    with pytest.raises(M.ManifestError, match="manifest file not found"):
        list(M.read_manifest(tmp_path))
    assert M.write_manifest(tmp_path, [_line("a"), _line("a")]) == 2
    assert not list(tmp_path.glob("*.tmp"))  # written atomically
    with pytest.raises(M.ManifestError) as e:
        list(M.read_manifest(tmp_path))
    assert (e.value.line_no, e.value.field) == (2, "sample_id") and "first on line 1" in e.value.message
    assert [ml.sample.sample_id for ml in M.iter_manifest_lines(tmp_path)] == ["a", "a"]  # no id check here


def test_write_parse_find_round_trip(tmp_path):
    p = tmp_path / "manifest.jsonl"
    M.write_manifest(p, [_line("a"), _line("b/ü")])
    assert M.parse_manifest_line(p.read_text().splitlines()[1], p, 2).sample_id == "b/ü"
    assert M.find_sample(p, sample_id="b/ü").sample_id == "b/ü"
    assert M.find_sample(p, line_no=1).sample_id == "a"
    with pytest.raises(KeyError):
        M.find_sample(p, sample_id="zz")
    with pytest.raises(ValueError):
        M.find_sample(p)
    assert M.field_path(("vectors", 1, "points", 0)) == "vectors[1].points[0]"


# --- GeoJSON profile -----------------------------------------------------------------------------------------------
CW_SQUARE = [[0.0, 0.0], [0.0, 4.0], [4.0, 4.0], [4.0, 0.0]]  # clockwise seen from above (x forward, y left)


def _elements():
    return [
        {
            "category": "divider",
            "score": 0.91234567,
            "points": np.array([[-10.00049, -0.0001], [10.0, 1.0]]),
            "closed": False,
            "query_id": 7,
        },
        {"category": "ped_crossing", "score": 0.5, "points": np.array(CW_SQUARE), "closed": True, "query_id": 2},
        {"category": "boundary", "score": 0.25, "points": [[0.0, 0.0], [1.0, 1.0]], "closed": True, "query_id": 0},
    ]


def test_encode_profile_rules():
    doc = G.feature_collection(_elements(), model_info={"preset": "nano"}, sample_id="s")
    assert list(doc) == ["type", "profile", "frame", "model", "sample_id", "features"]
    assert doc["profile"] == G.GEOJSON_PROFILE and doc["frame"] == EGO_FRAME
    f0, f1, f2 = doc["features"]
    assert [f["id"] for f in doc["features"]] == [0, 1, 2]  # rank
    assert f0["geometry"] == {"type": "LineString", "coordinates": [[-10.0, 0.0], [10.0, 1.0]]}  # mm, no -0.0
    assert f0["properties"] == {"category": "divider", "score": 0.912346, "query_id": 7}
    ring = f1["geometry"]["coordinates"][0]
    assert f1["geometry"]["type"] == "Polygon" and ring[0] == ring[-1] and len(ring) == 5
    assert signed_area(np.array(ring)) > 0  # counter-clockwise exterior (RFC 7946)
    assert f2["geometry"]["type"] == "LineString"  # too few points for a ring
    assert "-0.0" not in G.dumps(doc).decode()


def test_global_frame_members():
    pose = Pose(translation=(100.0, 200.0, 0.5), rotation=(0.7071067811865476, 0.0, 0.0, 0.7071067811865476))
    doc = G.feature_collection(_elements(), model_info=None, ego_pose=pose)
    assert list(doc)[-2:] == ["global_frame", "global_features"]
    assert doc["global_frame"]["name"] == "global" and doc["global_frame"]["ego_pose"]["translation"] == [100, 200, 0.5]
    g = np.array(doc["global_features"][0]["geometry"]["coordinates"])
    e = np.array(doc["features"][0]["geometry"]["coordinates"])
    np.testing.assert_allclose(g[:, :2], np.stack([100.0 - e[:, 1], 200.0 + e[:, 0]], axis=1), atol=2e-3)
    np.testing.assert_allclose(g[:, 2], 0.5)


def test_decode_round_trip_and_conventions():
    doc = json.loads(json.dumps(G.feature_collection(_elements(), model_info={"m": 1}, sample_id="s")))
    doc["features"][0]["properties"]["direction"] = "forward"
    doc["timing"] = {"total_ms": 1.0}
    d = G.decode_feature_collection(doc)
    assert d.sample_id == "s" and d.model == {"m": 1} and d.frame == EGO_FRAME
    assert list(d.members) == ["profile", "timing"]
    e0, e1, e2 = d.elements
    assert e0["points"] == [[-10.0, 0.0], [10.0, 1.0]] and e0["query_id"] == 7 and e0["id"] == 0
    assert e0["properties"] == {"direction": "forward"} and e0["closed"] is False
    assert e1["closed"] is True and e1["points"][0] == e1["points"][-1]
    assert e2["closed"] is False  # the service sends no `closed` property: a 2-point ring stays a line
    # a closed LineString repeats its first point; a class index and a z are accepted
    line = {
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": [[0, 0, 1], [1, 0, 1], [1, 1, 1]]},
        "properties": {"class": 1, "score": 1, "closed": True},
    }
    el = G.decode_feature(line, 0)
    assert el["category"] == "ped_crossing" and el["points"] == [[0, 0], [1, 0], [1, 1], [0, 0]]


def _fc(**feature):
    f = {
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": [[0, 0], [1, 1]]},
        "properties": {"category": "divider", "score": 0.5},
    }
    f.update(feature)
    return {"type": "FeatureCollection", "features": [f]}


@pytest.mark.parametrize(
    "doc, field",
    [
        ([], ""),
        ({"type": "Feature", "features": []}, "type"),
        ({"frame": {"name": "global"}, "features": []}, "frame.name"),
        ({"type": "FeatureCollection"}, "features"),
        (_fc(type="Point"), "features[0].type"),
        (
            _fc(geometry={"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 1]]]}),
            "features[0].geometry.coordinates[0]",
        ),
        (
            _fc(geometry={"type": "LineString", "coordinates": [[0, 0], [True, 1]]}),
            "features[0].geometry.coordinates[1]",
        ),
        (
            _fc(geometry={"type": "LineString", "coordinates": [[0, 0], [float("nan"), 1]]}),
            "features[0].geometry.coordinates[1]",
        ),
        (_fc(properties={"category": "tree", "score": 0.5}), "features[0].properties.category"),
        (_fc(properties={"class": 3, "score": 0.5}), "features[0].properties.class"),
        (_fc(properties={"category": "divider"}), "features[0].properties.score"),
        (_fc(properties={"category": "divider", "score": 1.5}), "features[0].properties.score"),
        (_fc(properties={"category": "divider", "score": 1, "closed": "yes"}), "features[0].properties.closed"),
        (_fc(properties={"category": "divider", "score": 1, "query_id": "3"}), "features[0].properties.query_id"),
    ],
)
def test_decode_errors_name_the_field(doc, field):
    with pytest.raises(G.GeoJSONError) as e:
        G.decode_feature_collection(doc)
    assert e.value.field == field
    assert str(e.value).startswith(f"{field}: " if field else e.value.message)


def test_client_evaluation_and_stand_in_share_the_codec():
    from scalablemap.client import MapPrediction
    from scalablemap.client.testing import _fake_elements, fake_prediction
    from scalablemap.evaluation.predictions import parse_prediction_line

    doc = fake_prediction("abc")
    assert doc == G.feature_collection(_fake_elements("abc"), model_info=doc["model"], sample_id="abc")
    pred = MapPrediction.from_geojson(json.dumps(doc))
    sid, els = parse_prediction_line(json.dumps(doc))
    assert sid == "abc"
    assert [(e.category, e.score, [list(p) for p in e.points], e.closed) for e in pred.elements] == [
        (e["category"], e["score"], e["points"], e["closed"]) for e in els
    ]
    # the client writes the same profile back (Polygon rings counter-clockwise, ids kept)
    again = pred.to_geojson()
    assert [f["geometry"] for f in again["features"]] == [f["geometry"] for f in doc["features"]]
    assert [f["id"] for f in again["features"]] == list(range(len(doc["features"])))
    with pytest.raises(ValueError, match=r"features\[0\]\.properties\.score"):
        MapPrediction.from_geojson(_fc(properties={"category": "divider", "score": 2}))


# --- problem+json --------------------------------------------------------------------------------------------------
def test_problem_document_and_parse():
    doc = P.problem_document(
        422, "invalid-parts", "d", "/v1/predict", [P.field_error("CAM_FRONT", "missing")], request_id="r1"
    )
    assert list(doc) == ["type", "title", "status", "detail", "instance", "request_id", "errors"]
    assert doc["type"] == P.PROBLEM_TYPE_BASE + "invalid-parts" and doc["title"] == "Unprocessable Content"
    assert "request_id" not in P.problem_document(404, "not-found", "x")
    assert P.parse_problem(P.problem_bytes(422, "invalid-parts", "d", errors=doc["errors"]))["errors"] == [
        {"field": "CAM_FRONT", "message": "missing"}
    ]
    assert P.parse_problem(b"") == {} and P.parse_problem(b"<html>") == {"detail": "<html>"}
    assert P.parse_problem(b"[1]") == {"detail": [1]}
    assert P.problem_errors({"errors": {"field": "a"}}) == [{"field": "a"}] and P.problem_errors({}) == []
    assert P.pydantic_errors([{"loc": ("cameras", "CAM_BACK"), "msg": "Value error, bad"}], prefix="calibration") == [
        {"field": "calibration.cameras.CAM_BACK", "message": "bad"}
    ]


def test_stand_in_answers_errors_in_the_service_shape():
    from scalablemap.client.testing import StandInServer

    with StandInServer() as srv:
        files = {"CAM_FRONT": ("f.jpg", b"not an image", "image/jpeg"), "extra": ("x", b"1", "text/plain")}
        r = httpx.post(srv.url + "/v1/predict", files=files, headers={"X-Request-Id": "rq"})
        assert r.status_code == 422 and r.headers["content-type"] == P.PROBLEM_MEDIA_TYPE
        doc = r.json()
        assert list(doc) == ["type", "title", "status", "detail", "instance", "request_id", "errors"]
        assert doc["type"] == P.PROBLEM_TYPE_BASE + "invalid-parts" and doc["request_id"] == "rq"
        assert all(set(e) == {"field", "message"} for e in doc["errors"])
        fields = [e["field"] for e in doc["errors"]]
        assert "CAM_BACK" in fields and "calibration" in fields and "extra" in fields
        r = httpx.get(srv.url + "/nope")
        assert r.status_code == 404 and r.json()["type"].endswith("/not-found") and r.json()["errors"] == []


def test_formats_are_torch_and_framework_free():
    code = (
        "import sys, scalablemap.formats.manifest, scalablemap.formats.geojson, scalablemap.formats.problem; "
        "print(sorted(m for m in ('torch', 'fastapi', 'starlette', 'orjson', 'PIL') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_class_scores_and_the_answer_contract_round_trip():
    """Each element's `class_scores` is written after its query id, rounded as its score, and read back as one
    of the element's other properties; a document's answer contract is its `model.contract`, else 1."""
    from scalablemap.formats import geojson as G

    el = {"category": "boundary", "score": 0.30000004, "points": [[0.0, 0.0], [1.0, 0.5]], "closed": False,
          "query_id": 4, "class_scores": {"divider": 0.2000001, "ped_crossing": 0.01, "boundary": 0.30000004}}  # fmt: skip
    doc = G.feature_collection([el], model_info={"preset": "nano", "contract": G.ANSWER_CONTRACT})
    props = doc["features"][0]["properties"]
    assert list(props) == ["category", "score", "query_id", "class_scores"]
    assert props["class_scores"] == {"divider": 0.2, "ped_crossing": 0.01, "boundary": 0.3} and props["score"] == 0.3
    decoded = G.decode_feature_collection(json.loads(G.dumps(doc))).elements[0]
    assert decoded["properties"]["class_scores"] == props["class_scores"]
    assert G.answer_contract(doc) == 2
    assert G.answer_contract({"model": {"preset": "nano"}}) == G.answer_contract({}) == 1
    assert G.answer_contract({"model": {"contract": True}}) == 1
