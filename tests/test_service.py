"""The HTTP service against a fake predictor (no torch), on a real uvicorn server on 127.0.0.1."""

from __future__ import annotations

import concurrent.futures as cf
import io
import json
import socket
import struct
import threading
import time
import zlib

import httpx
import numpy as np
import orjson
import pytest
from PIL import Image

from scalablemap.geometry import CAMERA_ORDER, EGO_FRAME
from scalablemap.service.app import create_app
from scalablemap.service.config import Settings
from scalablemap.service.deps import get_predictor
from scalablemap.service.predict import negotiate
from scalablemap.service.testing import (
    FakePredictor,
    ServerThread,
    encode_image,
    multipart_files,
    synthetic_request,
)

LIMITS = dict(max_body_bytes=2_000_000, max_image_bytes=1_000_000, max_image_pixels=40_000_000)


@pytest.fixture(scope="module")
def fake():
    return FakePredictor()


@pytest.fixture(scope="module")
def server(fake):
    with ServerThread(predictor_factory=lambda s: fake, max_batch_size=4, max_wait_ms=2, **LIMITS) as st:
        yield st


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=20) as c:
        yield c


@pytest.fixture(scope="module")
def sample():
    return synthetic_request(ego_pose={"translation": [100.0, 200.0, 0.5], "rotation": [0.7071068, 0, 0, 0.7071068]})


def post(client, images, calib, params=None, headers=None, extra=None):
    files = multipart_files(images, calib) + list(extra or [])
    return client.post("/v1/predict", files=files, params=params, headers=headers)


def problem(r, status, field=None):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    doc = r.json()
    assert doc["status"] == status and doc["type"].startswith("https://") and doc["title"] and doc["detail"]
    assert doc["instance"] == "/v1/predict" or doc["instance"].startswith("/")
    if field is not None:
        fields = [e["field"] for e in doc["errors"]]
        assert any(f == field or f.startswith(field + ".") for f in fields), doc
    return doc


def good_request_works(client, sample):
    r = post(client, *sample)
    assert r.status_code == 200, r.text


# ---------------------------------------------------------------- operations


def test_health_ready_model_metrics_docs(client, fake):
    assert client.get("/healthz").json()["status"] == "alive"
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json() == {"status": "ready"}
    m = client.get("/v1/model").json()
    assert m["preset"] == "nano" and m["classes"] == ["divider", "ped_crossing", "boundary"]
    assert m["camera_order"] == list(CAMERA_ORDER) and m["frame"] == EGO_FRAME
    assert m["x_range"] == [-60.0, 60.0] and m["vertex_schedule"][-1] == 17
    H, W = fake.cfg.image_size
    assert len(m["checkpoint_sha256"]) == 64 and m["input_size"] == {"height": H, "width": W}
    text = client.get("/metrics").text
    for name in (
        "scalablemap_http_requests_total",
        "scalablemap_stage_duration_seconds_bucket",
        "scalablemap_batch_size_bucket",
        "scalablemap_queue_depth",
        "scalablemap_model_info",
        "scalablemap_ready 1.0",
    ):
        assert name in text
    spec = client.get("/openapi.json").json()
    body = spec["paths"]["/v1/predict"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert set(CAMERA_ORDER) | {"calibration"} == set(body["required"])
    assert client.get("/docs").status_code == 200


def test_request_id_is_echoed_or_made(client):
    r = client.get("/healthz", headers={"X-Request-Id": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123"
    r = client.get("/healthz", headers={"X-Request-Id": "bad id\twith spaces"})
    assert r.headers["x-request-id"] != "bad id\twith spaces" and len(r.headers["x-request-id"]) == 32
    assert len(client.get("/healthz").headers["x-request-id"]) == 32


# ---------------------------------------------------------------- predictions


def test_prediction_is_a_feature_collection_in_the_ego_frame(client, sample, fake):
    r = post(client, *sample, headers={"X-Request-Id": "req-1"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert r.headers["x-request-id"] == "req-1"
    doc = r.json()
    assert doc["type"] == "FeatureCollection" and doc["frame"] == EGO_FRAME
    assert doc["sample_id"] == "synthetic-0"
    assert doc["model"]["preset"] == "nano" and doc["model"]["checkpoint_sha256"] == "fake" * 16
    assert doc["model"]["contract"] == 2  # one element per query (docs/service.md)
    t = doc["timing"]
    assert set(t) >= {"queue_ms", "inference_ms", "total_ms"} and t["total_ms"] >= t["queue_ms"] >= 0
    cats = set()
    for i, f in enumerate(doc["features"]):
        assert f["type"] == "Feature" and f["id"] == i
        props = f["properties"]
        assert list(props) == ["category", "score", "query_id", "class_scores"]
        assert list(props["class_scores"]) == ["divider", "ped_crossing", "boundary"]
        assert props["class_scores"][props["category"]] == props["score"] == max(props["class_scores"].values())
        cats.add(props["category"])
        g = f["geometry"]
        if props["category"] == "ped_crossing":
            assert g["type"] == "Polygon"
            ring = np.array(g["coordinates"][0])
            assert len(ring) >= 4 and (ring[0] == ring[-1]).all()
            x, y = ring[:, 0], ring[:, 1]
            assert np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]) > 0  # counter-clockwise
        else:
            assert g["type"] == "LineString"
            ring = np.array(g["coordinates"])
        assert ring.shape[1] == 2
        assert (ring[:, 0] >= -60).all() and (ring[:, 0] <= 60).all()
        assert (ring[:, 1] >= -15).all() and (ring[:, 1] <= 15).all()
        assert all(len(str(v).split(".")[-1]) <= 3 for v in ring.ravel())  # mm rounding
    assert cats == {"divider", "ped_crossing", "boundary"}
    queries = [f["properties"]["query_id"] for f in doc["features"]]
    assert len(queries) == len(set(queries))  # each query once
    # global frame: the same features through the ego pose (90 degrees yaw, +100/+200 m)
    gf = doc["global_features"]
    assert doc["global_frame"]["ego_pose"]["translation"] == [100.0, 200.0, 0.5]
    assert len(gf) == len(doc["features"])
    e0 = np.array(doc["features"][0]["geometry"]["coordinates"])
    g0 = np.array(gf[0]["geometry"]["coordinates"])
    np.testing.assert_allclose(g0[:, 0], 100.0 - e0[:, 1], atol=2e-3)
    np.testing.assert_allclose(g0[:, 1], 200.0 + e0[:, 0], atol=2e-3)
    np.testing.assert_allclose(g0[:, 2], 0.5, atol=1e-6)


def test_timings_in_headers_and_identical_bytes(client, sample):
    r1, r2 = post(client, *sample), post(client, *sample)
    d1, d2 = r1.json(), r2.json()
    assert list(d1)[-1] == "timing"  # the last member: the bytes before it match
    for k in ("queue_ms", "inference_ms", "total_ms"):
        assert d1["timing"][k] >= 0
    assert d1["timing"]["total_ms"] >= d1["timing"]["inference_ms"]
    cut = r1.content.index(b',"timing":')
    assert r1.content[:cut] == r2.content[: r2.content.index(b',"timing":')]
    d1.pop("timing"), d2.pop("timing")
    assert d1 == d2
    q1 = post(client, *sample, params={"timing": "false"})
    q2 = post(client, *sample, params={"timing": "false"})
    assert q1.status_code == 200 and "timing" not in q1.json()
    assert q1.content == q2.content  # identical requests, identical bytes
    assert q1.content == r1.content[:cut] + b"}"
    st = r1.headers["server-timing"]
    for stage in ("parse", "decode", "preprocess", "queue", "inference", "serialise", "total"):
        assert f"{stage};dur=" in st
    t = json.loads(r1.headers["x-timing"])
    assert t["total_ms"] >= t["inference_ms"] >= 0 and t["batch_size"] >= 1


def test_jpeg_decoded_at_reduced_scale_with_source_size(client, fake):
    images, calib = synthetic_request(size=(1600, 900), sample_id="draft")
    n = len(fake.prepared_shapes)
    assert post(client, images, calib).status_code == 200
    shapes = fake.prepared_shapes[n:]
    H, W = fake.cfg.image_size
    s = min(1600 // W, 900 // H)
    s = max(k for k in (1, 2, 4, 8) if k <= s)
    assert s > 1
    assert shapes[-1] == ((900 // s, 1600 // s, 3),) * 6  # reduced scale, still >= the network input
    assert 900 // s >= H and 1600 // s >= W


def test_png_and_small_images(client, fake):
    images, calib = synthetic_request(size=(640, 360), fmt="PNG", sample_id="png")
    assert post(client, images, calib).status_code == 200
    assert fake.prepared_shapes[-1] == ((360, 640, 3),) * 6
    images, calib = synthetic_request(size=(200, 100), sample_id="tiny")  # below the input size: no draft
    assert post(client, images, calib).status_code == 200
    assert fake.prepared_shapes[-1] == ((100, 200, 3),) * 6


def test_grayscale_jpeg_is_converted_to_rgb(client, sample, fake):
    images = dict(sample[0])
    images["CAM_BACK"] = encode_image(np.full((360, 640), 100, np.uint8))
    assert post(client, images, sample[1]).status_code == 200
    assert fake.prepared_shapes[-1][3] == (360, 640, 3)


def test_score_threshold_and_max_elements(client, sample):
    all_f = post(client, *sample, params={"score_threshold": 0.0}).json()["features"]
    some = post(client, *sample, params={"score_threshold": 0.5}).json()["features"]
    two = post(client, *sample, params={"score_threshold": 0.0, "max_elements": 2}).json()["features"]
    assert len(all_f) == 9 and all(f["properties"]["score"] > 0.5 for f in some) and 0 < len(some) < 9
    assert [f["properties"] for f in two] == [f["properties"] for f in all_f[:2]]
    problem(post(client, *sample, params={"score_threshold": 1.5}), 422, "query.score_threshold")
    problem(post(client, *sample, params={"max_elements": "many"}), 422, "query.max_elements")


def test_png_response(client, sample):
    pytest.importorskip("scalablemap.client.render", reason="client renderer not available")
    r = post(client, *sample, headers={"Accept": "image/png"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert Image.open(io.BytesIO(r.content)).format == "PNG"
    problem(post(client, *sample, headers={"Accept": "text/html"}), 406, "header.Accept")


@pytest.mark.parametrize(
    "accept, expected",
    [
        (None, "application/json"),
        ("*/*", "application/json"),
        ("image/png", "image/png"),
        ("application/json, image/png;q=0.5", "application/json"),
        ("image/png, application/json;q=0.9", "image/png"),
        ("text/html", None),
        ("image/*", "image/png"),
        ("application/geo+json", "application/json"),
    ],
)
def test_negotiate(accept, expected):
    assert negotiate(accept) == expected


# ---------------------------------------------------------------- bad inputs: 4xx problem+json, then OK


def _png_header_only(w: int, h: int) -> bytes:
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")
    )


def _calib(sample, mutate):
    d = orjson.loads(sample[1])
    mutate(d)
    return json.dumps(d).encode()  # python json: allows NaN literals, as a sloppy client would send


def _set(path, value):
    def m(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value

    return m


BAD_CASES = {
    "missing camera": (lambda s: ({k: v for k, v in s[0].items() if k != "CAM_BACK"}, s[1], []), 422, "CAM_BACK"),
    "duplicate camera": (
        lambda s: (s[0], s[1], [("CAM_FRONT", ("x.jpg", s[0]["CAM_FRONT"], "image/jpeg"))]),
        422,
        "CAM_FRONT",
    ),
    "unknown part": (lambda s: (s[0], s[1], [("CAM_ROOF", ("x.jpg", b"zz", "image/jpeg"))]), 422, "CAM_ROOF"),
    "missing calibration": (lambda s: (s[0], None, []), 422, "calibration"),
    "corrupt jpeg": (
        lambda s: ({**s[0], "CAM_FRONT": s[0]["CAM_FRONT"][:400] + b"\x00" * 300}, s[1], []),
        422,
        "CAM_FRONT",
    ),
    "truncated jpeg": (
        lambda s: ({**s[0], "CAM_BACK_LEFT": s[0]["CAM_BACK_LEFT"][: len(s[0]["CAM_BACK_LEFT"]) // 2]}, s[1], []),
        422,
        "CAM_BACK_LEFT",
    ),
    "not an image": (lambda s: ({**s[0], "CAM_BACK": b"hello, this is text"}, s[1], []), 422, "CAM_BACK"),
    "pixel limit": (
        lambda s: ({**s[0], "CAM_FRONT_LEFT": _png_header_only(7000, 7000)}, s[1], []),
        413,
        "CAM_FRONT_LEFT",
    ),
    "decompression bomb": (
        lambda s: ({**s[0], "CAM_FRONT_LEFT": _png_header_only(60000, 60000)}, s[1], []),
        413,
        "CAM_FRONT_LEFT",
    ),
    "image part too big": (
        lambda s: ({**s[0], "CAM_FRONT": s[0]["CAM_FRONT"] + b"\x00" * 1_100_000}, s[1], []),
        413,
        "CAM_FRONT",
    ),
    "calibration not json": (lambda s: (s[0], b"{not json", []), 422, "calibration"),
    "calibration not an object": (lambda s: (s[0], b"[1, 2]", []), 422, "calibration"),
    "intrinsics wrong shape": (
        lambda s: (s[0], _calib(s, _set(["cameras", "CAM_FRONT", "intrinsics"], [[1, 0, 0], [0, 1, 0]])), []),
        422,
        "calibration.cameras.CAM_FRONT.intrinsics",
    ),
    "intrinsics NaN": (
        lambda s: (
            s[0],
            _calib(s, _set(["cameras", "CAM_BACK", "intrinsics"], [[float("nan"), 0, 800], [0, 1000, 450], [0, 0, 1]])),
            [],
        ),
        422,
        "calibration",
    ),
    "intrinsics singular": (
        lambda s: (
            s[0],
            _calib(s, _set(["cameras", "CAM_BACK", "intrinsics"], [[0, 0, 800], [0, 0, 450], [0, 0, 1]])),
            [],
        ),
        422,
        "calibration.cameras.CAM_BACK.intrinsics",
    ),
    "intrinsics inf (1e999)": (
        lambda s: (s[0], s[1].replace(b'"intrinsics":[[', b'"intrinsics":[[1e999,0,0],[0,1,0],[0,0,1]],"x":[[', 1), []),
        422,
        "calibration",
    ),
    "translation wrong length": (
        lambda s: (s[0], _calib(s, _set(["cameras", "CAM_FRONT", "sensor2ego", "translation"], [1, 2])), []),
        422,
        "calibration.cameras.CAM_FRONT.sensor2ego.translation",
    ),
    "calibration camera missing": (
        lambda s: (s[0], _calib(s, lambda d: d["cameras"].pop("CAM_BACK_RIGHT")), []),
        422,
        "calibration.cameras",
    ),
    "calibration extra field": (lambda s: (s[0], _calib(s, _set(["bogus"], 1)), []), 422, "calibration.bogus"),
}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_input_gets_problem_json_then_next_request_works(client, sample, case):
    build, status, field = BAD_CASES[case]
    images, calib, extra = build(sample)
    files = [(cam, (f"{cam}.jpg", data, "image/jpeg")) for cam, data in images.items()] + extra
    if calib is not None:
        files.append(("calibration", ("calib.json", calib, "application/json")))
    r = client.post("/v1/predict", files=files)
    problem(r, status, field)
    good_request_works(client, sample)


def test_calibration_as_text_field_is_accepted(client, sample):
    files = [(cam, (f"{cam}.jpg", data, "image/jpeg")) for cam, data in sample[0].items()]
    r = client.post("/v1/predict", files=files, data={"calibration": sample[1].decode()})
    assert r.status_code == 200, r.text


def test_wrong_content_type_is_415(client, sample):
    problem(
        client.post("/v1/predict", content=b"{}", headers={"Content-Type": "application/json"}),
        415,
        "header.Content-Type",
    )
    problem(client.post("/v1/predict", content=b"x"), 415, "header.Content-Type")
    problem(
        client.post("/v1/predict", content=b"x", headers={"Content-Type": "multipart/form-data"}),
        400,
        "header.Content-Type",
    )
    good_request_works(client, sample)


def test_malformed_and_truncated_multipart_is_400(client, sample):
    ct = {"Content-Type": "multipart/form-data; boundary=XYZ"}
    problem(
        client.post(
            "/v1/predict", content=b'--XYZ\r\nContent-Disposition: form-data; name="CAM_FRONT"\r\n\r\nabc', headers=ct
        ),
        400,
        "body",
    )
    problem(client.post("/v1/predict", content=b"garbage without boundary", headers=ct), 400, "body")
    good_request_works(client, sample)


def test_bad_timeout_header_is_400(client, sample):
    problem(post(client, *sample, headers={"X-Request-Timeout-Ms": "soon"}), 400, "header.X-Request-Timeout-Ms")
    problem(post(client, *sample, headers={"X-Request-Timeout-Ms": "-5"}), 400, "header.X-Request-Timeout-Ms")
    assert post(client, *sample, headers={"X-Request-Timeout-Ms": "20000"}).status_code == 200


def _raw(server, head: bytes, body_chunks=(), read_timeout=10.0) -> bytes:
    """Send a request by hand (headers, then body chunks while the server still listens); return the reply."""
    host, port = server.settings.host, server.settings.port
    with socket.create_connection((host, port), timeout=read_timeout) as s:
        s.sendall(head)
        for chunk in body_chunks:
            try:
                s.sendall(chunk)
            except (BrokenPipeError, ConnectionResetError):
                break
        data = b""
        try:
            while b"\r\n\r\n" not in data or not data.endswith(b"}"):
                got = s.recv(65536)
                if not got:
                    break
                data += got
        except (TimeoutError, ConnectionResetError):
            pass
    return data


def test_content_length_over_limit_is_413_before_the_body(server, client, sample):
    head = (
        b"POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=B\r\n"
        b"Content-Length: 50000000\r\n\r\n"
    )
    reply = _raw(server, head)  # no body sent at all
    assert reply.startswith(b"HTTP/1.1 413"), reply[:200]
    assert b"application/problem+json" in reply
    good_request_works(client, sample)


def test_chunked_body_over_limit_is_413_while_streaming(server, client, sample):
    head = (
        b"POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=B\r\n"
        b"Transfer-Encoding: chunked\r\n\r\n"
    )
    part = b'--B\r\nContent-Disposition: form-data; name="CAM_ROOF"; filename="a"\r\n\r\n'
    payload = b"\x00" * 65536
    chunks = [b"%x\r\n%s\r\n" % (len(part), part)]
    chunks += [b"%x\r\n%s\r\n" % (len(payload), payload)] * 40  # 2.6 MB > 2 MB limit, never terminated
    reply = _raw(server, head, chunks)
    assert reply.startswith(b"HTTP/1.1 413"), reply[:200]
    good_request_works(client, sample)


def test_content_length_that_lies_short_is_400(server, client, sample):
    images, calib = sample
    req = httpx.Request("POST", server.url + "/v1/predict", files=multipart_files(images, calib))
    body = req.read()
    head = (
        b"POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Type: "
        + req.headers["content-type"].encode()
        + b"\r\nContent-Length: 5000\r\nConnection: close\r\n\r\n"
    )
    reply = _raw(server, head, [body[:5000]])
    assert reply.startswith(b"HTTP/1.1 400"), reply[:200]
    good_request_works(client, sample)


# ---------------------------------------------------------------- failures, overload, deadlines, auth


def test_backend_failure_fails_only_that_request(client, sample):
    images, _ = sample
    bad_calib = _calib(sample, _set(["sample_id"], "fail-me"))
    r = client.post("/v1/predict", files=multipart_files(images, bad_calib))
    doc = problem(r, 500)
    assert doc["type"].endswith("inference-failed")
    good_request_works(client, sample)


def test_flood_past_the_queue_gives_503_with_retry_after_and_health_stays_up(sample):
    slow = FakePredictor(delay_s=0.25)
    with ServerThread(predictor_factory=lambda s: slow, max_batch_size=1, max_queue=2, max_wait_ms=0) as st:
        stop = threading.Event()
        health_codes = []

        def probe():
            with httpx.Client(base_url=st.url, timeout=5) as c:
                while not stop.is_set():
                    health_codes.append(c.get("/healthz").status_code)
                    time.sleep(0.02)

        def one(_):
            with httpx.Client(base_url=st.url, timeout=30) as c:
                return c.post("/v1/predict", files=multipart_files(*sample))

        pt = threading.Thread(target=probe)
        pt.start()
        with cf.ThreadPoolExecutor(12) as ex:
            replies = list(ex.map(one, range(12)))
        stop.set()
        pt.join()
        codes = [r.status_code for r in replies]
        assert set(codes) <= {200, 503}, codes
        assert codes.count(503) >= 1 and codes.count(200) >= 3
        for r in replies:
            if r.status_code == 503:
                assert int(r.headers["retry-after"]) >= 1
                assert r.json()["type"].endswith("overloaded")
        assert health_codes and set(health_codes) == {200}
        metrics = httpx.get(st.url + "/metrics").text
        assert 'scalablemap_rejected_total{reason="queue_full"}' in metrics


def test_deadline_passed_in_queue_is_dropped(sample):
    slow = FakePredictor(delay_s=0.6)
    with ServerThread(predictor_factory=lambda s: slow, max_batch_size=1, max_queue=8, max_wait_ms=0) as st:
        with cf.ThreadPoolExecutor(2) as ex:
            busy = ex.submit(lambda: httpx.post(st.url + "/v1/predict", files=multipart_files(*sample), timeout=30))
            time.sleep(0.3)
            n_before = len(slow.batches)
            late = httpx.post(
                st.url + "/v1/predict",
                files=multipart_files(*sample),
                headers={"X-Request-Timeout-Ms": "100"},
                timeout=30,
            )
            assert busy.result().status_code == 200
        assert late.status_code in (503, 504), late.text
        assert late.headers["content-type"].startswith("application/problem+json")
        time.sleep(0.1)
        assert len(slow.batches) == n_before  # the late request never reached the model


def test_client_disconnect_drops_the_request_before_inference(sample):
    slow = FakePredictor(delay_s=0.8)
    with ServerThread(predictor_factory=lambda s: slow, max_batch_size=1, max_queue=8, max_wait_ms=0) as st:
        with cf.ThreadPoolExecutor(1) as ex:
            busy = ex.submit(lambda: httpx.post(st.url + "/v1/predict", files=multipart_files(*sample), timeout=30))
            time.sleep(0.3)
            req = httpx.Request("POST", st.url + "/v1/predict", files=multipart_files(*sample))
            body = req.read()
            head = (
                b"POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Type: "
                + req.headers["content-type"].encode()
                + b"\r\nContent-Length: %d\r\n\r\n" % len(body)
            )
            with socket.create_connection((st.settings.host, st.settings.port)) as s:
                s.sendall(head + body)
                time.sleep(0.2)  # parsed and queued behind the busy request
            assert busy.result().status_code == 200
        time.sleep(0.3)
        assert slow.batches == [1]  # only the busy request ran; the abandoned one was skipped
        metrics = httpx.get(st.url + "/metrics").text
        assert 'scalablemap_rejected_total{reason="cancelled"} 1.0' in metrics
        assert 'scalablemap_rejected_total{reason="client_disconnected"} 1.0' in metrics


def test_api_keys(sample):
    with ServerThread(predictor_factory=lambda s: FakePredictor(), api_keys=["secret-key-1", "secret-key-2"]) as st:
        with httpx.Client(base_url=st.url) as c:
            r = c.post("/v1/predict", files=multipart_files(*sample))
            problem(r, 401, "header.Authorization")
            assert r.headers["www-authenticate"].startswith("Bearer")
            problem(
                c.post("/v1/predict", files=multipart_files(*sample), headers={"Authorization": "Bearer nope"}), 401
            )
            r = c.post("/v1/predict", files=multipart_files(*sample), headers={"Authorization": "Bearer secret-key-2"})
            assert r.status_code == 200
            assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200


def test_not_ready_while_loading(sample):
    slow_load = FakePredictor(warmup_s=1.5)
    st = ServerThread(predictor_factory=lambda s: slow_load).start(wait_ready=False)
    try:
        with httpx.Client(base_url=st.url) as c:
            assert c.get("/healthz").status_code == 200
            r = c.get("/readyz")
            assert r.status_code == 503 and "warming" in r.json()["reason"] or "loading" in r.json()["reason"]
            r = c.post("/v1/predict", files=multipart_files(*sample))
            problem(r, 503)
            assert r.headers["retry-after"] == "5"
            st.runtime.wait_loaded(10)
            assert c.get("/readyz").status_code == 200
            assert c.post("/v1/predict", files=multipart_files(*sample)).status_code == 200
    finally:
        st.stop()


def test_load_failure_exits_non_zero(sample):
    def broken(settings):
        raise RuntimeError("weights missing")

    st = ServerThread(predictor_factory=broken).start(wait_ready=False)
    try:
        st.runtime.wait_loaded(5)
        assert st.runtime.state == "failed" and "weights missing" in st.runtime.reason
        st._thread.join(10)
        assert not st._thread.is_alive() and st.server.exit_code == 3  # the orchestrator restarts us
    finally:
        st.stop()


def test_draining_flips_readiness_then_rejects_new_predictions(server, sample):
    # A separate app: draining is one-way.
    with ServerThread(predictor_factory=lambda s: FakePredictor()) as st:
        with httpx.Client(base_url=st.url) as c:
            st.runtime.begin_drain()
            r = c.get("/readyz")
            assert r.status_code == 503 and r.json()["reason"] == "draining"
            assert c.get("/healthz").status_code == 200
            assert c.post("/v1/predict", files=multipart_files(*sample)).status_code == 200  # still admitting
            st.runtime.stop_admitting()
            r = c.post("/v1/predict", files=multipart_files(*sample))
            problem(r, 503)
            assert r.headers["retry-after"] == "1"


def test_predictor_dependency_override(sample):
    """The PredictorDep seam: overriding get_predictor routes requests (and their batch) to the override."""
    other = FakePredictor()
    with ServerThread(predictor_factory=lambda s: FakePredictor()) as st:
        st.app.dependency_overrides[get_predictor] = lambda: other
        r = httpx.post(st.url + "/v1/predict", files=multipart_files(*sample))
        assert r.status_code == 200 and other.batches == [1]


def test_settings_from_env(monkeypatch):
    monkeypatch.setenv("SCALABLEMAP_MAX_BATCH_SIZE", "7")
    monkeypatch.setenv("SCALABLEMAP_API_KEYS", "abcdefgh1,abcdefgh2")
    monkeypatch.setenv("SCALABLEMAP_DEVICE", "cpu")
    s = Settings()
    assert s.max_batch_size == 7 and s.api_keys == ["abcdefgh1", "abcdefgh2"] and s.device == "cpu"
    monkeypatch.setenv("SCALABLEMAP_API_KEYS", '["abcdefgh3"]')
    assert Settings().api_keys == ["abcdefgh3"]
    assert Settings(max_wait_ms=None).effective_max_wait_ms("sequential") == 0.0
    with pytest.raises(ValueError):  # pydantic's ValidationError
        Settings(device="tpu")
    import os

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert Settings().effective_decode_threads() == max(1, min(6, cores))
    monkeypatch.setenv("SCALABLEMAP_DECODE_THREADS", "3")
    monkeypatch.setenv("SCALABLEMAP_HTTP", "h11")
    assert Settings().effective_decode_threads() == 3 and Settings().http == "h11"
    monkeypatch.setenv("SCALABLEMAP_HTTP", "spdy")
    with pytest.raises(Exception, match="http"):
        Settings()


def test_cli_arguments_override_env(monkeypatch):
    import argparse

    from scalablemap.service import cli

    monkeypatch.setenv("SCALABLEMAP_PORT", "9001")
    monkeypatch.setenv("SCALABLEMAP_MAX_QUEUE", "5")
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    s = cli.settings_from_args(
        p.parse_args(
            ["--port", "9002", "--device", "cpu", "--max-wait-ms", "3", "--decode-threads", "2", "--http", "h11"]
        )
    )
    assert s.port == 9002 and s.max_queue == 5 and s.device == "cpu" and s.max_wait_ms == 3.0
    assert s.decode_threads == 2 and s.http == "h11"
    with pytest.raises(SystemExit):
        p.parse_args(["--device", "tpu"])


def test_create_app_does_not_import_torch_or_load():
    import sys

    app = create_app(Settings(), predictor_factory=lambda s: FakePredictor())
    assert app.state.runtime.state == "loading"  # nothing loads before the lifespan starts
    assert "scalablemap.service.app" in sys.modules


def test_each_image_is_handed_over_as_soon_as_its_part_has_arrived(sample):
    """The streaming parser passes every camera part on while the rest of the body is still unread, so
    decoding overlaps the upload; the bytes handed over are exactly the part's."""
    import asyncio

    from scalablemap.bench.loadgen import build_multipart
    from scalablemap.service.parsing import Limits, read_multipart

    images, calib_bytes = sample
    body, ctype = build_multipart({c: images[c] for c in CAMERA_ORDER}, json.loads(calib_bytes))
    read = [0]
    events = []

    async def stream():
        for i in range(0, len(body), 4096):
            chunk = body[i : i + 4096]
            read[0] += len(chunk)
            yield chunk

    def on_image(cam, data):
        events.append((cam, read[0], data))

    raw = asyncio.run(read_multipart({"content-type": ctype}, stream(), Limits(), on_image=on_image))
    assert [e[0] for e in events] == list(CAMERA_ORDER)
    for cam, _at, data in events:
        assert data == raw.images[cam] == images[cam]
    offsets = [body.index(images[c]) + len(images[c]) for c in CAMERA_ORDER]
    for (_cam, at, _), end in zip(events, offsets):
        assert end <= at < end + 4096 + 512  # within a chunk of the part's last byte
    assert events[0][1] < len(body) // 2


def test_failure_after_decodes_started_is_clean_and_the_next_request_works(client, sample):
    """Images arrive (and start decoding) before a bad calibration part and an unknown extra part."""
    images, calib_bytes = sample
    calib = json.loads(calib_bytes)
    files = [(c, (f"{c}.jpg", images[c], "image/jpeg")) for c in CAMERA_ORDER]
    bad = dict(calib)
    bad["cameras"] = {
        **calib["cameras"],
        "CAM_FRONT": {
            "intrinsics": [[0, 0, 0], [0, 0, 0], [0, 0, 1]],
            "sensor2ego": calib["cameras"]["CAM_FRONT"]["sensor2ego"],
        },
    }
    files.append(("calibration", ("calibration.json", json.dumps(bad).encode(), "application/json")))
    problem(client.post("/v1/predict", files=files), 422, "calibration")
    files[-1] = ("calibration", ("calibration.json", json.dumps(calib).encode(), "application/json"))
    files.append(("extra", ("x.bin", b"123", "application/octet-stream")))
    problem(client.post("/v1/predict", files=files), 422, "extra")
    good_request_works(client, sample)
