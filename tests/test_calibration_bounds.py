"""Calibration that can be projected (issue 15 item 3), capped error lists, and finite numbers in every answer."""

from __future__ import annotations

import copy
import io
import json

import httpx
import numpy as np
import orjson
import pytest
from PIL import Image
from pydantic import ValidationError

from scalablemap.client import calibration_from_nuscenes
from scalablemap.data.synth import rig_cameras
from scalablemap.formats import geojson as G
from scalablemap.formats.problem import MAX_ERRORS, field_error, problem_bytes, problem_document, pydantic_errors
from scalablemap.geometry import CAMERA_ORDER, nuscenes_rig
from scalablemap.schema import (
    MAX_GLOBAL_TRANSLATION_M,
    MAX_RIG_TRANSLATION_M,
    Calibration,
    Pose,
    image_size_errors,
)
from scalablemap.service.parsing import image_header_size
from scalablemap.service.testing import FakePredictor, ServerThread, multipart_files, synthetic_request

RIG = nuscenes_rig()
SIZE = tuple(RIG["image_size"])


def _fields(exc: ValidationError) -> list[str]:
    return [e["field"] for e in pydantic_errors(exc.errors(include_url=False, include_input=False), "calibration")]


def _cams(**changes):
    cams = copy.deepcopy(RIG["cameras"])
    for cam, fn in changes.items():
        fn(cams[cam])
    return cams


# --- the schema: size-free rules -------------------------------------------------------------------------------------
def test_real_rig_and_synthetic_rigs_pass_both_rule_sets():
    calib = Calibration(cameras=RIG["cameras"])
    assert image_size_errors(calib, dict.fromkeys(CAMERA_ORDER, SIZE)) == []
    rng = np.random.default_rng(0)
    for size in [(1600, 900), (800, 450), (704, 256), (64, 36), (2, 2), (8192, 4608)]:
        for jitter in (False, True):
            c = Calibration(cameras=rig_cameras(rng, size, jitter=jitter))
            assert image_size_errors(c, dict.fromkeys(CAMERA_ORDER, size)) == [], (size, jitter)


@pytest.mark.parametrize(
    "row, col, value, field",
    [
        (0, 0, 1e-4, "intrinsics.0.0"),  # focal of 1e-4 px
        (1, 1, 1e300, "intrinsics.1.1"),  # intrinsics near 1e300
        (0, 2, 1e300, "intrinsics.0.2"),
        (1, 2, -1e300, "intrinsics.1.2"),
        (0, 0, -1266.0, "intrinsics.0.0"),
        (0, 1, 5000.0, "intrinsics.0.1"),  # skew larger than fx
        (1, 0, 3.0, "intrinsics.1.0"),  # not upper triangular
        (2, 0, 0.5, "intrinsics.2"),  # last row
    ],
)
def test_implausible_intrinsics_are_rejected_naming_the_entry(row, col, value, field):
    def change(c):
        c["intrinsics"][row][col] = value

    with pytest.raises(ValidationError) as e:
        Calibration(cameras=_cams(CAM_BACK=change))
    assert _fields(e.value) == [f"calibration.cameras.CAM_BACK.{field}"]


def test_rig_translation_bound_and_global_bound():
    def far(v):
        def change(c):
            c["sensor2ego"]["translation"][1] = v

        return change

    Calibration(cameras=_cams(CAM_FRONT=far(MAX_RIG_TRANSLATION_M - 0.01)))
    for v in (MAX_RIG_TRANSLATION_M + 0.01, -1000.0, 1e300):
        with pytest.raises(ValidationError) as e:
            Calibration(cameras=_cams(CAM_FRONT=far(v)))
        assert _fields(e.value) == ["calibration.cameras.CAM_FRONT.sensor2ego.translation.1"], v
    q = [1.0, 0.0, 0.0, 0.0]
    Calibration(cameras=RIG["cameras"], ego_pose={"translation": [6.4e6, -5e6, 1e4], "rotation": q})
    with pytest.raises(ValidationError) as e:
        Calibration(
            cameras=RIG["cameras"], ego_pose={"translation": [0, 2 * MAX_GLOBAL_TRANSLATION_M, 0], "rotation": q}
        )
    assert _fields(e.value) == ["calibration.ego_pose.translation.1"]
    with pytest.raises(ValidationError):
        Pose(translation=(0.0, float("nan"), 0.0), rotation=q)
    with pytest.raises(ValidationError):  # rotations: unit quaternions, as before
        Pose(translation=(0.0, 0.0, 0.0), rotation=(2.0, 0.0, 0.0, 0.0))


def test_client_rejects_the_same_calibrations_before_sending():
    recs = {
        c: {"translation": v["sensor2ego"]["translation"], "rotation": v["sensor2ego"]["rotation"]}
        | {"camera_intrinsic": v["intrinsics"]}
        for c, v in RIG["cameras"].items()
    }
    calibration_from_nuscenes(recs)
    bad = copy.deepcopy(recs)
    bad["CAM_FRONT"]["translation"] = [1e300, 0.0, 1.5]
    with pytest.raises(ValueError, match="CAM_FRONT"):
        calibration_from_nuscenes(bad)
    bad = copy.deepcopy(recs)
    bad["CAM_BACK"]["camera_intrinsic"] = [[1e-4, 0, 800], [0, 1e-4, 450], [0, 0, 1]]
    with pytest.raises(ValueError, match="CAM_BACK"):
        calibration_from_nuscenes(bad)


# --- the image-size rules ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "row, col, value",
    [(0, 0, 50.0), (0, 0, 90000.0), (1, 1, 40.0), (0, 2, 2500.0), (0, 2, -900.0), (1, 2, 1400.0), (1, 2, -500.0)],
)
def test_image_size_rules_name_the_entry(row, col, value):
    def change(c):
        c["intrinsics"][row][col] = value

    calib = Calibration(cameras=_cams(CAM_FRONT_LEFT=change))
    errs = image_size_errors(calib, dict.fromkeys(CAMERA_ORDER, SIZE))
    fields = [e["field"] for e in pydantic_errors(errs, "calibration")]
    assert fields == [f"calibration.cameras.CAM_FRONT_LEFT.intrinsics.{row}.{col}"]
    assert "1600x900" in errs[0]["msg"]
    # an unknown size is not checked
    assert image_size_errors(calib, {**dict.fromkeys(CAMERA_ORDER, SIZE), "CAM_FRONT_LEFT": None}) == []


def test_intrinsics_of_another_resolution_are_caught():
    """The rig at 1600x900 sent with 64x36 images: fx = 1266 > 50 x 64."""
    errs = image_size_errors(Calibration(cameras=RIG["cameras"]), dict.fromkeys(CAMERA_ORDER, (64, 36)))
    assert [e["loc"][1] for e in errs] == list(CAMERA_ORDER)


def _encoded(fmt, w, h, **kw):
    buf = io.BytesIO()
    Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(buf, fmt, **kw)
    return buf.getvalue()


def test_image_header_size_agrees_with_pil_and_gives_up_on_junk():
    for fmt, kw in [("JPEG", {}), ("JPEG", {"progressive": True}), ("PNG", {})]:
        for w, h in [(1600, 900), (3, 2), (37, 1001)]:
            data = _encoded(fmt, w, h, **kw)
            with Image.open(io.BytesIO(data)) as im:
                assert image_header_size(data) == im.size == (w, h)
    assert image_header_size(b"") is None
    assert image_header_size(b"hello, this is text") is None
    assert image_header_size(b"\xff\xd8" + b"\xff\xe0\x00\x02" * 100_000) is None  # many tiny segments: bounded
    assert image_header_size(b"\xff\xd8\xff\xda\x00\x08") is None
    assert image_header_size(_encoded("JPEG", 30, 20)[:3]) is None


# --- problem bodies: the first MAX_ERRORS errors plus a count -----------------------------------------------------------
def test_problem_errors_are_capped_with_a_total_and_short_lists_are_unchanged():
    few = [field_error(f"f{i}", "bad") for i in range(MAX_ERRORS)]
    doc = problem_document(422, "x", "d", "/v1/predict", few, request_id="r")
    assert list(doc) == ["type", "title", "status", "detail", "instance", "request_id", "errors"]
    expected = {
        "type": "https://scalablemap.dev/problems/x",
        "title": "Unprocessable Content",
        "status": 422,
        "detail": "d",
        "instance": "/v1/predict",
        "request_id": "r",
        "errors": few,
    }
    assert problem_bytes(422, "x", "d", "/v1/predict", few, request_id="r") == orjson.dumps(expected)
    many = [field_error(f"f{i}", "bad") for i in range(20_000)]
    doc = problem_document(422, "x", "d", "", many)
    assert doc["errors"] == many[:MAX_ERRORS] and doc["errors_total"] == 20_000
    assert list(doc)[-2:] == ["errors", "errors_total"]
    assert len(problem_bytes(422, "x", "d", "", many)) < 4096


# --- GeoJSON: every number finite ----------------------------------------------------------------------------------------
def _el(points, score=0.5, closed=False):
    return {"category": "divider", "score": score, "points": points, "closed": closed, "query_id": 0}


def test_non_finite_elements_are_dropped_and_counted():
    good = [_el([[0.0, 0.0], [1.0, 1.0]], 0.9), _el([[2.0, 0.0], [3.0, 1.0]], 0.8)]
    doc = G.feature_collection(good, model_info=None)
    assert "dropped_non_finite" not in doc
    bad = [
        _el([[0.0, 0.0], [float("nan"), 1.0]], 0.95),
        good[0],
        _el([[0.0, 0.0], [1.0, 1.0]], float("inf")),
        _el([[1e307, 0.0], [1.0, 1.0]], 0.85),  # overflows when rounded to millimetres
        good[1],
    ]
    pose = Pose(translation=(100.0, 200.0, 0.0), rotation=(1.0, 0.0, 0.0, 0.0))
    doc = G.feature_collection(bad, model_info=None, ego_pose=pose)
    assert doc["dropped_non_finite"] == 3
    assert doc["features"] == G.feature_collection(good, model_info=None)["features"]
    assert [f["id"] for f in doc["global_features"]] == [0, 1]
    text = G.dumps(doc).decode()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-finite {c} in the body"))
    assert "null" not in text.replace('"model":null', "").replace('"sample_id":null', "")


def test_global_overflow_drops_the_element_from_both_lists():
    pose = Pose(translation=(9e6, 0.0, 0.0), rotation=(1.0, 0.0, 0.0, 0.0))
    doc = G.feature_collection([_el([[1.7e308, 0.0], [1.0, 1.0]])], model_info=None, ego_pose=pose)
    assert doc["features"] == [] and doc["global_features"] == [] and doc["dropped_non_finite"] == 1


# --- the service ---------------------------------------------------------------------------------------------------------
class _NaNPredictor(FakePredictor):
    def _elements(self, p, thr, cap):
        out = super()._elements(p, thr, cap)
        if out:
            out[0] = {**out[0], "points": np.array([[0.0, 0.0], [np.nan, 1.0]])}
        return out


@pytest.fixture(scope="module")
def client():
    fake = _NaNPredictor()
    with ServerThread(predictor_factory=lambda s: fake, max_batch_size=2, max_wait_ms=2) as st:
        with httpx.Client(base_url=st.url, timeout=20) as c:
            yield c


@pytest.fixture(scope="module")
def sample():
    return synthetic_request(size=(320, 180), ego_pose={"translation": [100.0, 200.0, 0.5], "rotation": [1, 0, 0, 0]})


def _post(client, images, calib):
    return client.post("/v1/predict", files=multipart_files(images, calib), params={"timing": "false"})


def _with(calib: bytes, fn) -> bytes:
    d = json.loads(calib)
    fn(d)
    return json.dumps(d).encode()


def _problem_fields(r, status=422):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    return [e["field"] for e in r.json()["errors"]]


def test_service_rejects_absurd_calibration_and_answers_only_finite_numbers(client, sample):
    images, calib = sample
    r = _post(client, images, calib)
    assert r.status_code == 200, r.text
    doc = json.loads(r.text, parse_constant=lambda c: pytest.fail(f"non-finite {c} in the body"))
    assert doc["dropped_non_finite"] == 1  # the fake's NaN element
    for f in doc["features"] + doc["global_features"]:
        assert np.isfinite(np.asarray(f["geometry"]["coordinates"], dtype=np.float64)).all()

    def far(d):
        d["cameras"]["CAM_FRONT"]["sensor2ego"]["translation"][0] = 1e300

    assert _problem_fields(_post(client, images, _with(calib, far))) == [
        "calibration.cameras.CAM_FRONT.sensor2ego.translation.0"
    ]

    def tiny_focal(d):
        d["cameras"]["CAM_BACK"]["intrinsics"][0][0] = 1e-4

    assert _problem_fields(_post(client, images, _with(calib, tiny_focal))) == [
        "calibration.cameras.CAM_BACK.intrinsics.0.0"
    ]

    def full_size_intrinsics(d):  # 1600x900 intrinsics sent with 320x180 images: principal point far outside
        d["cameras"]["CAM_FRONT_RIGHT"]["intrinsics"] = RIG["cameras"]["CAM_FRONT_RIGHT"]["intrinsics"]

    r = _post(client, images, _with(calib, full_size_intrinsics))
    assert _problem_fields(r) == ["calibration.cameras.CAM_FRONT_RIGHT.intrinsics.0.2"]
    assert "320x180" in r.json()["errors"][0]["message"]
    assert _post(client, images, calib).status_code == 200


def test_many_unknown_calibration_keys_give_a_small_capped_body(client, sample):
    images, calib = sample

    def junk(d):
        for i in range(20_000):
            d[f"k{i}"] = 0

    big = _with(calib, junk)
    assert len(big) < 256 * 1024
    r = _post(client, images, big)
    assert _problem_fields(r) == [f"calibration.k{i}" for i in range(MAX_ERRORS)]
    assert r.json()["errors_total"] == 20_000 and len(r.content) < 8192
    assert _post(client, images, calib).status_code == 200
