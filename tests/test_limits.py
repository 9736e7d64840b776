"""The request limits of docs/security.md that tests/test_service.py does not cover: the calibration part's size,
the largest image side, and the largest deadline a client may ask for. Each is set low on a live server (with
the fake predictor) and the answer must be the documented problem+json, after which a valid request still works."""

from __future__ import annotations

import json

import httpx
import pytest

from scalablemap.service.testing import FakePredictor, ServerThread, multipart_files, synthetic_request


@pytest.fixture(scope="module")
def client():
    with (
        ServerThread(
            predictor_factory=lambda s: FakePredictor(),
            max_calibration_bytes=4096,
            max_image_side=1000,
            max_request_timeout_ms=5000,
        ) as st,
        httpx.Client(base_url=st.url, timeout=20) as c,
    ):
        yield c


def _post(client, images, calib, headers=None):
    return client.post("/v1/predict", files=multipart_files(images, calib), headers=headers)


def _problem(r, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    return r.json()


def _still_serves(client):
    images, calib = synthetic_request(size=(800, 450))
    assert _post(client, images, calib).status_code == 200


def test_calibration_part_over_its_limit_is_413(client):
    images, calib = synthetic_request(size=(800, 450))
    doc = json.loads(calib)
    doc["padding"] = "x" * 5000  # over 4096 bytes in all
    body = _problem(_post(client, images, json.dumps(doc).encode()), 413)
    assert "calibration" in json.dumps(body)
    _still_serves(client)


def test_image_side_over_its_limit_is_413(client):
    images, calib = synthetic_request(size=(1200, 450))  # 1200 > max_image_side 1000
    body = _problem(_post(client, images, calib), 413)
    assert any(cam in json.dumps(body) for cam in images)
    _still_serves(client)


def test_deadline_over_the_maximum_is_400(client):
    images, calib = synthetic_request(size=(800, 450))
    body = _problem(_post(client, images, calib, headers={"X-Request-Timeout-Ms": "6000"}), 400)
    assert any(e["field"] == "header.X-Request-Timeout-Ms" for e in body["errors"])
    assert _post(client, images, calib, headers={"X-Request-Timeout-Ms": "4000"}).status_code == 200
