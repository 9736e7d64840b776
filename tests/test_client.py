"""scalablemap.client against httpx.MockTransport: wire format, retry policy, failover, errors, typed results."""

from __future__ import annotations

import email.parser
import email.policy
import email.utils
import io
import json
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
from PIL import Image

import scalablemap.client as smc
from scalablemap.client import (
    APIConnectionError,
    APIResponseValidationError,
    APIStatusError,
    APITimeoutError,
    AsyncMapClient,
    AuthenticationError,
    BadRequestError,
    InternalServerError,
    InvalidInputError,
    MapClient,
    MapClientError,
    MapPrediction,
    PayloadTooLargeError,
    RateLimitError,
    ServiceUnavailableError,
    UnprocessableEntityError,
    UnsupportedMediaTypeError,
    _retry,
    calibration_from_manifest,
    calibration_from_nuscenes,
    resize_calibration,
)
from scalablemap.client import _constants as C
from scalablemap.client._base import encode_image
from scalablemap.client._types import parse_timing_headers
from scalablemap.client.testing import fake_prediction
from scalablemap.geometry import CAMERA_ORDER, nuscenes_rig


# --- fixtures ------------------------------------------------------------------------------------------------------
def _records():
    rig = nuscenes_rig()
    return {
        c: {
            "translation": v["sensor2ego"]["translation"],
            "rotation": v["sensor2ego"]["rotation"],
            "camera_intrinsic": v["intrinsics"],
            "token": "x",
        }
        for c, v in rig["cameras"].items()
    }


@pytest.fixture
def calib():
    return calibration_from_nuscenes(_records())


@pytest.fixture
def images():
    return {c: np.full((18, 32, 3), 10 * i, np.uint8) for i, c in enumerate(CAMERA_ORDER)}


def _parts(request: httpx.Request) -> dict:
    body = request.read()
    msg = email.parser.BytesParser(policy=email.policy.HTTP).parsebytes(
        b"Content-Type: " + request.headers["content-type"].encode() + b"\r\n\r\n" + body
    )
    return {
        p.get_param("name", header="content-disposition"): (
            p.get_filename(),
            p.get_content_type(),
            p.get_payload(decode=True),
        )
        for p in msg.iter_parts()
    }


def _ok(request: httpx.Request, **headers) -> httpx.Response:
    sid = json.loads(_parts(request)["calibration"][2]).get("sample_id")
    return httpx.Response(200, json=fake_prediction(sid), headers=headers)


class Recorder:
    """A MockTransport handler answering from a script of statuses / exceptions, recording requests."""

    def __init__(self, script=(), default=_ok):
        self.script = list(script)
        self.default = default
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        step = self.script.pop(0) if self.script else None
        if step is None:
            return self.default(request)
        if isinstance(step, Exception):
            raise step
        if callable(step):
            return step(request)
        status, headers = step if isinstance(step, tuple) else (step, {})
        body = {
            "type": "about:blank",
            "title": "t",
            "status": status,
            "detail": f"d{status}",
            "errors": [{"loc": ["body", "CAM_FRONT"], "msg": "bad"}],
        }
        return httpx.Response(status, json=body, headers={"content-type": "application/problem+json", **headers})


def _client(handler, urls=("http://a",), **kw) -> MapClient:
    c = MapClient(list(urls), transport=httpx.MockTransport(handler), **kw)
    c.sleeps = []
    c._sleep = c.sleeps.append  # record instead of sleeping
    return c


# --- packaging -----------------------------------------------------------------------------------------------------
def test_all_is_complete_and_importable():
    assert sorted(smc.__all__) == sorted(set(smc.__all__))
    for name in smc.__all__:
        assert hasattr(smc, name), name
    public = {n for n, v in vars(smc).items() if not n.startswith("_") and not isinstance(v, type(sys))}
    assert public == set(smc.__all__)
    assert smc.Calibration is __import__("scalablemap.schema", fromlist=["Calibration"]).Calibration


def test_import_does_not_pull_torch_or_fastapi():
    code = (
        "import sys, scalablemap.client, scalablemap.client.label, scalablemap.client.render, "
        "scalablemap.client.render_cli; "
        "bad = [m for m in ('torch', 'fastapi', 'scalablemap.model', 'scalablemap.service', 'matplotlib') "
        "if m in sys.modules]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# --- retry policy tables -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "status, retry",
    [
        (400, False),
        (401, False),
        (403, False),
        (404, False),
        (409, False),
        (413, False),
        (415, False),
        (422, False),
        (429, True),
        (500, False),
        (502, False),
        (503, True),
        (504, False),
    ],
)
def test_should_retry_table(status, retry):
    assert _retry.should_retry_status(httpx.Response(status).status_code) is retry


NOW = 1_700_000_000.0


@pytest.mark.parametrize(
    "headers, expected",
    [
        ({}, None),
        ({"retry-after": "3"}, 3.0),
        ({"retry-after": "0.25"}, 0.25),
        ({"retry-after": " 7 "}, 7.0),
        ({"retry-after-ms": "1500"}, 1.5),
        ({"retry-after-ms": "250", "retry-after": "9"}, 0.25),
        ({"retry-after": email.utils.formatdate(NOW + 12, usegmt=True)}, 12.0),
        ({"retry-after": email.utils.formatdate(NOW - 5, usegmt=True)}, -5.0),
        ({"retry-after": "soon"}, None),
        ({"retry-after": ""}, None),
    ],
)
def test_parse_retry_after_table(headers, expected):
    got = _retry.parse_retry_after(httpx.Headers(headers), now=NOW)
    assert got == (None if expected is None else pytest.approx(expected, abs=1e-6))


@pytest.mark.parametrize("retries_done", range(8))
@pytest.mark.parametrize("rand", [0.0, 0.5, 1.0])
def test_backoff_bounds(retries_done, rand):
    d = _retry.retry_delay(retries_done, rand=rand)
    nominal = min(C.INITIAL_RETRY_DELAY * 2**retries_done, C.MAX_RETRY_DELAY)
    assert nominal * (1 - C.RETRY_JITTER) - 1e-9 <= d <= nominal + 1e-9
    assert d == pytest.approx(nominal * (1 - C.RETRY_JITTER * rand))
    assert d <= C.MAX_RETRY_DELAY


@pytest.mark.parametrize(
    "headers, expected",
    [
        ({"retry-after": "2"}, 2.0),  # honoured
        ({"retry-after": str(C.MAX_RETRY_AFTER)}, C.MAX_RETRY_AFTER),
        ({"retry-after": str(C.MAX_RETRY_AFTER + 1)}, "backoff"),  # too long: backoff instead
        ({"retry-after": "0"}, "backoff"),
        ({"retry-after": "-3"}, "backoff"),
        ({"retry-after": email.utils.formatdate(NOW + 4, usegmt=True)}, 4.0),
        ({"retry-after": "garbage"}, "backoff"),
    ],
)
def test_calculate_retry_timeout_honours_retry_after(headers, expected):
    got = _retry.retry_delay(1, httpx.Headers(headers), rand=0.0, now=NOW)
    assert got == pytest.approx(C.INITIAL_RETRY_DELAY * 2 if expected == "backoff" else expected, abs=1e-6)


@pytest.mark.parametrize(
    "status, cls",
    [
        (400, BadRequestError),
        (401, AuthenticationError),
        (403, AuthenticationError),
        (404, APIStatusError),
        (413, PayloadTooLargeError),
        (415, UnsupportedMediaTypeError),
        (422, UnprocessableEntityError),
        (429, RateLimitError),
        (500, InternalServerError),
        (502, InternalServerError),
        (503, ServiceUnavailableError),
    ],
)
def test_status_errors_are_typed_and_carry_problem(status, cls, calib, images):
    rec = Recorder([(status, {"x-request-id": "srv-id"})] * 10)
    with _client(rec, max_retries=2) as c:
        with pytest.raises(cls) as ei:
            c.predict(images, calib)
    e = ei.value
    assert type(e) is cls and isinstance(e, APIStatusError) and isinstance(e, MapClientError)
    assert e.status_code == status
    assert e.problem["detail"] == f"d{status}" and e.errors == [{"loc": ["body", "CAM_FRONT"], "msg": "bad"}]
    assert e.request_id == "srv-id"
    assert len(rec.requests) == (3 if status in (429, 503) else 1)  # 4xx other than 429: no retry


def test_exception_tree():
    assert issubclass(APITimeoutError, APIConnectionError)
    for cls in (APIConnectionError, APIStatusError, APIResponseValidationError, InvalidInputError):
        assert issubclass(cls, MapClientError)
    assert issubclass(InvalidInputError, ValueError)
    for cls in (
        BadRequestError,
        AuthenticationError,
        PayloadTooLargeError,
        UnsupportedMediaTypeError,
        UnprocessableEntityError,
        RateLimitError,
        ServiceUnavailableError,
        InternalServerError,
    ):
        assert issubclass(cls, APIStatusError)


# --- the request -------------------------------------------------------------------------------------------------
def test_predict_wire_format(calib, images):
    rec = Recorder(
        default=lambda r: _ok(
            r,
            **{
                "server-timing": "parse;dur=1.5, inference;dur=20.25",
                "x-timing": '{"parse_ms": 1.5, "queue_ms": 3.0, "batch_size": 2}',
            },
        )
    )
    with _client(rec, ["http://a:8000/prefix/"], api_key="sekret") as c:
        pred = c.predict(images, calib, score_threshold=0.4, max_elements=7, sample_id="s/1", timeout=12.5)
    (req,) = rec.requests
    assert req.method == "POST" and req.url.path == "/prefix/v1/predict"
    assert dict(req.url.params) == {"score_threshold": "0.4", "max_elements": "7"}
    assert req.headers["authorization"] == "Bearer sekret"
    assert len(req.headers["x-request-id"]) == 32
    assert req.headers["x-request-timeout-ms"] == "12500"
    assert req.extensions["timeout"]["read"] == 12.5
    parts = _parts(req)
    assert set(parts) == set(CAMERA_ORDER) | {"calibration"}
    for cam in CAMERA_ORDER:
        fname, ctype, data = parts[cam]
        assert fname == f"{cam}.jpg" and ctype == "image/jpeg" and data[:3] == b"\xff\xd8\xff"
        assert Image.open(io.BytesIO(data)).size == (32, 18)
    sent = smc.Calibration.model_validate_json(parts["calibration"][2])
    assert sent.sample_id == "s/1"
    assert np.allclose(sent.ego2img_array(), calib.ego2img_array(), atol=1e-9)
    # the answer
    assert isinstance(pred, MapPrediction)
    assert pred.sample_id == "s/1" and pred.server == "http://a:8000/prefix"
    assert pred.request_id == req.headers["x-request-id"]
    assert pred.frame["axes"] == {"x": "forward", "y": "left", "z": "up"}
    assert pred.timings == {"parse": 1.5, "inference": 20.25, "parse_ms": 1.5, "queue_ms": 3.0, "batch_size": 2.0}
    cats = [e.category for e in pred.elements]
    assert cats.count("divider") == 3 and cats.count("ped_crossing") == 1
    pc = next(e for e in pred.elements if e.category == "ped_crossing")
    assert pc.closed and pc.points[0] == pc.points[-1] and pc.query_id == 4


def test_images_of_every_kind(tmp_path, calib):
    arr = np.zeros((9, 16, 3), np.uint8)
    p = tmp_path / "a.png"
    Image.fromarray(arr).save(p)
    jpg = io.BytesIO()
    Image.fromarray(arr).save(jpg, format="JPEG")
    webp = io.BytesIO()
    Image.fromarray(arr).save(webp, format="WEBP")
    assert encode_image(str(p))[1] == "image/png"
    assert encode_image(p)[0] == p.read_bytes()  # files are sent as they are
    assert encode_image(jpg.getvalue())[0] == jpg.getvalue()
    assert encode_image(webp.getvalue())[1] == "image/jpeg"  # re-encoded
    assert encode_image(Image.fromarray(arr))[1] == "image/jpeg"
    assert encode_image(arr, image_format="png")[1] == "image/png"
    assert encode_image(np.zeros((9, 16, 4), np.uint8))[1] == "image/jpeg"
    data, _ = encode_image(np.zeros((9, 16), np.uint8), image_format="png")
    assert Image.open(io.BytesIO(data)).size == (16, 9)
    for bad in (
        np.zeros((9, 16, 3), np.float32),
        np.zeros((9, 16, 2), np.uint8),
        b"not an image",
        b"",
        3.0,
        tmp_path / "missing.jpg",
    ):
        with pytest.raises(InvalidInputError):
            encode_image(bad)


def test_png_option_and_quality(calib, images):
    rec = Recorder()
    with _client(rec, image_format="png") as c:
        c.predict(images, calib)
    assert all(_parts(rec.requests[0])[cam][1] == "image/png" for cam in CAMERA_ORDER)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda im, cal: ({k: v for k, v in im.items() if k != "CAM_BACK"}, cal), "missing cameras"),
        (lambda im, cal: ({**im, "CAM_TOP": im["CAM_BACK"]}, cal), "unknown cameras"),
        (lambda im, cal: (im, {"cameras": {}}), "invalid calibration"),
        (lambda im, cal: (im, "calib.json"), "calibration must be"),
    ],
)
def test_invalid_inputs_fail_before_sending(mutate, match, calib, images):
    rec = Recorder()
    im, cal = mutate(images, calib)
    with _client(rec) as c, pytest.raises(InvalidInputError, match=match):
        c.predict(im, cal)
    assert rec.requests == []


@pytest.mark.parametrize(
    "kw",
    [
        {"score_threshold": 1.5},
        {"score_threshold": -0.1},
        {"max_elements": -1},
        {"max_elements": True},
        {"timeout": 0},
        {"sample_id": ""},
    ],
)
def test_invalid_options(kw, calib, images):
    with _client(Recorder()) as c, pytest.raises(InvalidInputError):
        c.predict(images, calib, **kw)


@pytest.mark.parametrize("urls", [[], ["ftp://a"], ["not a url"], [""]])
def test_invalid_base_urls(urls):
    with pytest.raises(InvalidInputError):
        MapClient(urls)


# --- retries and failover ------------------------------------------------------------------------------------------
def test_retries_keep_request_id_and_honour_retry_after(calib, images):
    rec = Recorder([(503, {"retry-after": "2"}), (429, {"retry-after-ms": "300"}), (503, {})])
    with _client(rec, max_retries=3) as c:
        pred = c.predict(images, calib, sample_id="x")
    assert pred.sample_id == "x" and len(rec.requests) == 4
    ids = {r.headers["x-request-id"] for r in rec.requests}
    assert len(ids) == 1 and pred.request_id in ids
    assert [r.headers.get("x-retry-count") for r in rec.requests] == [None, "1", "2", "3"]
    assert c.sleeps[:2] == [2.0, 0.3]
    assert C.INITIAL_RETRY_DELAY * 4 * (1 - C.RETRY_JITTER) <= c.sleeps[2] <= C.INITIAL_RETRY_DELAY * 4


def test_each_call_gets_its_own_request_id(calib, images):
    rec = Recorder()
    with _client(rec) as c:
        c.predict(images, calib)
        c.predict(images, calib)
    assert rec.requests[0].headers["x-request-id"] != rec.requests[1].headers["x-request-id"]


def test_retries_exhausted_raises_last_status(calib, images):
    rec = Recorder([503] * 10)
    with _client(rec, max_retries=2) as c, pytest.raises(ServiceUnavailableError):
        c.predict(images, calib)
    assert len(rec.requests) == 3 and len(c.sleeps) == 2


def test_per_call_max_retries_zero(calib, images):
    rec = Recorder([503, 503])
    with _client(rec, max_retries=5) as c, pytest.raises(ServiceUnavailableError):
        c.predict(images, calib, max_retries=0)
    assert len(rec.requests) == 1


def test_failover_to_next_server_on_connection_error(calib, images):
    def handler(request):
        if request.url.host == "down":
            raise httpx.ConnectError("refused", request=request)
        return _ok(request)

    rec = Recorder(default=handler)
    with _client(rec, ["http://down", "http://up"], max_retries=2) as c:
        preds = [c.predict(images, calib, sample_id=f"s{i}") for i in range(4)]
    assert all(p.server == "http://up" for p in preds)
    hosts = [r.url.host for r in rec.requests]
    assert hosts[:2] == ["down", "up"]
    assert hosts.count("down") == 1  # cooling down afterwards: not tried again
    assert c.sleeps == [0.0]  # failover is immediate


def test_round_robin_over_healthy_servers(calib, images):
    rec = Recorder()
    with _client(rec, ["http://a", "http://b", "http://c"]) as c:
        for _ in range(6):
            c.predict(images, calib)
    assert [r.url.host for r in rec.requests] == ["a", "b", "c", "a", "b", "c"]


def test_all_servers_down_backs_off_then_raises(calib, images):
    def handler(request):
        raise httpx.ConnectError("refused", request=request)

    with _client(Recorder(default=handler), ["http://a", "http://b"], max_retries=3) as c:
        with pytest.raises(APIConnectionError) as ei:
            c.predict(images, calib)
    assert not isinstance(ei.value, APITimeoutError)
    assert "4 tries" in str(ei.value)
    assert c.sleeps[0] == 0.0 and all(s > 0 for s in c.sleeps[1:])


def test_read_timeouts_retry_then_raise_timeout_error(calib, images):
    def handler(request):
        raise httpx.ReadTimeout("slow", request=request)

    rec = Recorder(default=handler)
    with _client(rec, max_retries=1) as c, pytest.raises(APITimeoutError):
        c.predict(images, calib)
    assert len(rec.requests) == 2


def test_timeout_then_success(calib, images):
    rec = Recorder([httpx.ReadTimeout("slow")])
    with _client(rec) as c:
        assert c.predict(images, calib).elements


def test_server_recovers_after_cooldown(calib, images, monkeypatch):
    c = _client(Recorder(), ["http://a", "http://b"])
    a, b = c._servers
    c._server_failed(a, now=100.0)
    assert c._pick_server(now=100.5) is b and c._pick_server(now=100.6) is b
    assert c._pick_server(now=100.0 + C.SERVER_COOLDOWN + 0.1) in (a, b)
    c._server_failed(a, now=200.0)  # consecutive failure: longer cooldown
    assert a.down_until == pytest.approx(200.0 + 2 * C.SERVER_COOLDOWN)
    c._server_failed(b, now=200.0)
    assert c._pick_server(now=200.1) is b  # all down: the one recovering first


# --- response validation -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "response",
    [
        httpx.Response(200, content=b"<html>"),
        httpx.Response(200, json={"type": "Feature"}),
        httpx.Response(
            200,
            json={
                "type": "FeatureCollection",
                "features": [{"type": "Feature", "properties": {}, "geometry": {"type": "Point"}}],
            },
        ),
        httpx.Response(
            200,
            json={
                "type": "FeatureCollection",
                "features": [
                    {
                        "type": "Feature",
                        "geometry": {"type": "LineString", "coordinates": [[0, 0], [1, 1]]},
                        "properties": {"category": "tree", "score": 1},
                    }
                ],
            },
        ),
        httpx.Response(200, json={**fake_prediction("other-sample")}),
    ],
)
def test_invalid_responses_raise_validation_error(response, calib, images):
    with _client(Recorder(default=lambda r: response)) as c, pytest.raises(APIResponseValidationError):
        c.predict(images, calib, sample_id="mine")


def test_health_ready_model_info():
    def handler(request):
        if request.url.path == "/healthz":
            return httpx.Response(200, json={"status": "alive"})
        if request.url.path == "/readyz":
            return httpx.Response(503, json={"status": "not_ready"}, headers={"retry-after": "5"})
        return httpx.Response(
            200,
            json={
                "preset": "nano",
                "checkpoint_sha256": "ab",
                "x_range": [-60, 60],
                "y_range": [-15, 15],
                "service": {"max_batch_size": 8},
            },
        )

    rec = Recorder(default=handler)
    with _client(rec) as c:
        assert c.health()["status"] == "alive"
        assert c.ready() is False
        info = c.model_info()
    assert len(rec.requests) == 3  # no retry of a 503 readiness answer
    assert info.preset == "nano" and info.x_range == (-60.0, 60.0) and info.service == {"max_batch_size": 8}


# --- async client --------------------------------------------------------------------------------------------------
async def test_async_client_retries_and_failover(calib, images):
    def handler(request):
        if request.url.host == "down":
            raise httpx.ConnectError("refused", request=request)
        if request.method == "GET":
            return httpx.Response(200, json={"status": "ready"})
        return _ok(request)

    rec = Recorder([None, (503, {"retry-after": "0.01"})], default=handler)
    async with AsyncMapClient(["http://down", "http://up"], transport=httpx.MockTransport(rec)) as c:
        sleeps = []

        async def fake_sleep(s):
            sleeps.append(s)

        c._sleep = fake_sleep
        pred = await c.predict(images, calib, sample_id="a1")
        assert await c.ready() is True
    assert pred.server == "http://up" and pred.sample_id == "a1"
    assert [r.url.host for r in rec.requests[:3]] == ["down", "up", "up"]
    assert sleeps == [0.0, 0.01]


async def test_async_status_error(calib, images):
    rec = Recorder([422])
    async with AsyncMapClient("http://a", transport=httpx.MockTransport(rec)) as c:
        with pytest.raises(UnprocessableEntityError) as ei:
            await c.predict(images, calib)
    assert ei.value.errors and len(rec.requests) == 1


# --- typed results -------------------------------------------------------------------------------------------------
SERVICE_DOC = {
    "type": "FeatureCollection",
    "profile": "scalablemap-ego/1",
    "frame": {"name": "ego", "axes": {"x": "forward", "y": "left", "z": "up"}, "units": "metres"},
    "model": {"preset": "nano", "checkpoint_sha256": "ab" * 32, "version": "0.1.0"},
    "sample_id": "s1",
    "features": [
        {
            "type": "Feature",
            "id": 0,
            "geometry": {"type": "Polygon", "coordinates": [[[10, -2], [14, -2], [14, 2], [10, 2], [10, -2]]]},
            "properties": {"category": "ped_crossing", "score": 0.9, "query_id": 12},
        },
        {
            "type": "Feature",
            "id": 1,
            "geometry": {"type": "LineString", "coordinates": [[-30, 1.5, 0], [30, 1.5, 0]]},
            "properties": {"class": 0, "score": 0.5, "query_id": 3, "direction": "forward"},
        },
    ],
}


def test_prediction_geojson_round_trip():
    pred = MapPrediction.from_geojson(json.dumps(SERVICE_DOC))
    assert [e.category for e in pred.elements] == ["ped_crossing", "divider"]
    assert pred.elements[1].points == [(-30.0, 1.5), (30.0, 1.5)] and not pred.elements[1].closed
    assert pred.model_info.checkpoint_sha256 == "ab" * 32
    doc = pred.to_geojson()
    assert doc["profile"] == "scalablemap-ego/1" and doc["sample_id"] == "s1" and doc["frame"] == SERVICE_DOC["frame"]
    assert doc["features"][0]["geometry"] == SERVICE_DOC["features"][0]["geometry"]
    assert doc["features"][0]["id"] == 0
    assert doc["features"][1]["properties"]["direction"] == "forward"
    again = MapPrediction.from_geojson(doc)
    assert again.elements == pred.elements
    assert json.loads(pred.to_json()) == doc
    assert [e.category for e in pred.filter(0.6).elements] == ["ped_crossing"]


@pytest.mark.parametrize(
    "headers, expected",
    [
        ({}, {}),
        ({"server-timing": 'parse;dur=1.25, inference;dur=10;desc="gpu", cache'}, {"parse": 1.25, "inference": 10.0}),
        ({"x-timing": '{"parse_ms": 1, "note": "x"}'}, {"parse_ms": 1.0}),
        ({"x-timing": "decode=2.5ms, infer=7"}, {"decode": 2.5, "infer": 7.0}),
        ({"x-timing": "{broken"}, {}),
        ({"server-timing": "a;dur=1", "x-timing": '{"a": 2}'}, {"a": 2.0}),
    ],
)
def test_parse_timing_headers(headers, expected):
    assert parse_timing_headers(httpx.Headers(headers)) == expected


# --- calibration constructors --------------------------------------------------------------------------------------
def test_calibration_from_nuscenes_and_manifest():
    pose = {"translation": [600.0, 1600.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0], "token": "p"}
    cal = calibration_from_nuscenes(_records(), ego_pose=pose, sample_id="tok")
    assert list(cal.cameras) == list(CAMERA_ORDER) and cal.sample_id == "tok"
    assert cal.ego_pose.translation == (600.0, 1600.0, 0.0)
    # ego (10, 0, 0) -> the documented CAM_FRONT pixel of the n015 rig
    uvd = cal.ego2img_array()[0] @ np.array([10.0, 0.0, 0.0, 1.0])
    assert uvd[0] / uvd[2] == pytest.approx(825.70, abs=0.05) and uvd[1] / uvd[2] == pytest.approx(714.71, abs=0.05)
    line = {
        "sample_id": "m1",
        "images": {c: f"{c}.jpg" for c in CAMERA_ORDER},
        "cameras": {c: cal.cameras[c].model_dump() for c in CAMERA_ORDER},
        "ego_pose": pose | {},
    }
    line["ego_pose"].pop("token")
    mc = calibration_from_manifest(line)
    assert mc.sample_id == "m1" and np.allclose(mc.ego2img_array(), cal.ego2img_array(), atol=1e-9)
    half = resize_calibration(cal, 0.5)
    assert half.cameras["CAM_FRONT"].intrinsics[0][2] == pytest.approx(cal.cameras["CAM_FRONT"].intrinsics[0][2] / 2)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda r: r.pop("CAM_BACK"), "missing camera"),
        (lambda r: r["CAM_FRONT"].pop("camera_intrinsic"), "CAM_FRONT"),
        (lambda r: r["CAM_FRONT"].update(rotation=[0, 0, 0, 0]), "CAM_FRONT"),
        (lambda r: r["CAM_BACK"].update(camera_intrinsic=[[0, 0, 0], [0, 0, 0], [0, 0, 1]]), "CAM_BACK"),
        (lambda r: r["CAM_BACK"].pop("translation"), "CAM_BACK"),
    ],
)
def test_calibration_from_nuscenes_errors(mutate, match):
    recs = _records()
    mutate(recs)
    with pytest.raises(ValueError, match=match):
        calibration_from_nuscenes(recs)


def test_sync_client_is_thread_safe_for_round_robin(calib, images):
    import concurrent.futures

    rec = Recorder()
    with _client(rec, ["http://a", "http://b"]) as c:
        with concurrent.futures.ThreadPoolExecutor(4) as ex:
            list(ex.map(lambda i: c.predict(images, calib, sample_id=f"t{i}"), range(8)))
    hosts = [r.url.host for r in rec.requests]
    assert hosts.count("a") == hosts.count("b") == 4


def test_real_sleep_is_bounded():
    c = MapClient("http://a", transport=httpx.MockTransport(lambda r: httpx.Response(200)))
    t = time.perf_counter()
    c._sleep(0.0)
    assert time.perf_counter() - t < 0.05


def test_both_clients_share_one_constructor_and_refuse_the_other_kind_of_http_client():
    import inspect

    sync_sig, async_sig = inspect.signature(smc.MapClient), inspect.signature(smc.AsyncMapClient)
    names = list(sync_sig.parameters)
    assert names == list(async_sig.parameters) and names[0] == "base_url"
    assert {"api_key", "light_uploads", "upload_size", "transport", "http_client"} <= set(names)
    assert all(p.kind is p.KEYWORD_ONLY for p in list(sync_sig.parameters.values())[1:])
    with pytest.raises(smc.InvalidInputError, match="http_client must be an httpx.Client for MapClient"):
        smc.MapClient("http://127.0.0.1:9", http_client=httpx.AsyncClient())
    with pytest.raises(smc.InvalidInputError, match="httpx.AsyncClient for AsyncMapClient"):
        smc.AsyncMapClient("http://127.0.0.1:9", http_client=httpx.Client())
    with pytest.raises(smc.InvalidInputError, match="jpeg_quality"):  # the checks run for either client
        smc.AsyncMapClient("http://127.0.0.1:9", jpeg_quality=0)
    own = httpx.Client()
    with smc.MapClient("http://127.0.0.1:9", http_client=own, max_retries=0):
        pass
    assert not own.is_closed  # the caller's client stays the caller's to close
    own.close()
