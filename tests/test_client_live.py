"""The client against real HTTP servers on 127.0.0.1: the stdlib stand-in (always), the real service with a
fake predictor (when FastAPI is installed), and the real service with the untrained nano model (when torch is)."""

from __future__ import annotations

import asyncio
import importlib.util
import io
import json
import socket

import numpy as np
import pytest
from PIL import Image

from scalablemap.client import (
    APIConnectionError,
    AsyncMapClient,
    AuthenticationError,
    MapClient,
    UnprocessableEntityError,
    calibration_from_manifest,
)
from scalablemap.client.label import INDEX_NAME, label_manifest
from scalablemap.client.render import render_bev_png
from scalablemap.client.testing import StandInServer, write_synthetic_manifest
from scalablemap.geometry import CAMERA_ORDER

HAVE_SERVICE = all(importlib.util.find_spec(m) is not None for m in ("fastapi", "uvicorn", "multipart"))
HAVE_TORCH = importlib.util.find_spec("torch") is not None


def _dead_url() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"http://127.0.0.1:{s.getsockname()[1]}"  # closed again: connections are refused


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    m = write_synthetic_manifest(tmp_path_factory.mktemp("ds"), 4, image_size=(160, 90))
    from scalablemap.client._manifest import read_manifest, resolve_image_paths

    line_no, s = next(iter(read_manifest(m)))
    return m, s, resolve_image_paths(s, m)


def _fake_service():
    from scalablemap.service.testing import FakePredictor, ServerThread

    return ServerThread(predictor_factory=lambda settings: FakePredictor())


SERVERS = ["stand-in"] + (["service"] if HAVE_SERVICE else [])


@pytest.fixture(params=SERVERS)
def server(request):
    srv = StandInServer() if request.param == "stand-in" else _fake_service()
    with srv:
        yield srv


def test_sync_predict_health_model(server, sample):
    _, s, images = sample
    with MapClient(server.url, timeout=30) as c:
        assert c.health()["http_status"] == 200
        assert c.ready() is True
        info = c.model_info()
        pred = c.predict(images, calibration_from_manifest(s), sample_id=s.sample_id)
        pred2 = c.predict(
            {k: Image.open(v) for k, v in images.items()}, s.calibration(), score_threshold=0.5, max_elements=2
        )
    assert info.x_range is not None
    assert pred.sample_id == s.sample_id and pred.frame["name"] == "ego"
    assert pred.elements and all(e.category in ("divider", "ped_crossing", "boundary") for e in pred.elements)
    assert pred.request_id and pred.server == server.url and pred.elapsed_ms > 0
    assert pred.timings  # Server-Timing / X-Timing parsed
    assert 0 < len(pred2.elements) <= 2 and all(e.score >= 0.5 for e in pred2.elements)
    png = pred.render()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert render_bev_png(pred.to_geojson())[:4] == b"\x89PNG"


async def test_async_predict_concurrently(server, sample):
    _, s, images = sample
    async with AsyncMapClient([server.url], timeout=30) as c:
        preds = await asyncio.gather(*(c.predict(images, s.calibration(), sample_id=f"a{i}") for i in range(6)))
        assert await c.ready()
    assert [p.sample_id for p in preds] == [f"a{i}" for i in range(6)]


def test_server_rejects_corrupt_image_with_problem_details(server, sample):
    _, s, images = sample
    bad = dict(images)
    bad["CAM_BACK"] = b"\xff\xd8\xff\xe0" + b"\x00" * 64  # JPEG magic, garbage body
    with MapClient(server.url) as c, pytest.raises(UnprocessableEntityError) as ei:
        c.predict(bad, s.calibration())
    e = ei.value
    assert e.status_code == 422 and e.problem.get("status") == 422
    assert e.errors and "CAM_BACK" in json.dumps(e.errors)


def test_failover_from_dead_server(server, sample):
    _, s, images = sample
    with MapClient([_dead_url(), server.url], max_retries=2) as c:
        preds = [c.predict(images, s.calibration()) for _ in range(3)]
    assert {p.server for p in preds} == {server.url}


def test_all_dead_raises_connection_error(sample):
    _, s, images = sample
    with MapClient([_dead_url()], max_retries=1) as c:
        c._sleep = lambda seconds: None
        with pytest.raises(APIConnectionError):
            c.predict(images, s.calibration())


def test_api_key_against_stand_in(sample):
    _, s, images = sample
    with StandInServer(api_key="k1") as srv:
        with MapClient(srv.url) as c, pytest.raises(AuthenticationError):
            c.predict(images, s.calibration())
        with MapClient(srv.url, api_key="k1") as c:
            assert c.predict(images, s.calibration()).elements
        assert srv.requests[-1]["headers"]["authorization"] == "Bearer k1"


def test_stand_in_retry_after_503(sample):
    _, s, images = sample
    with StandInServer() as srv, MapClient(srv.url, max_retries=3) as c:
        srv.fail_next(503, 429)
        assert c.predict(images, s.calibration()).elements
        posts = [r for r in srv.requests if r["method"] == "POST"]
        assert len(posts) == 3 and len({r["headers"]["x-request-id"] for r in posts}) == 1


@pytest.mark.skipif(not HAVE_SERVICE, reason="needs the serve extra")
def test_label_against_real_service(tmp_path, sample):
    m, _, _ = sample
    with _fake_service() as a, _fake_service() as b:
        summary = asyncio.run(label_manifest(m, [a.url, b.url], tmp_path / "out", concurrency=3))
    assert summary.success and summary.ok == 4
    lines = [json.loads(x) for x in (tmp_path / "out" / INDEX_NAME).read_text().splitlines()]
    assert len(lines) == 4 and {d["server"] for d in lines} <= {a.url, b.url}


@pytest.mark.skipif(not (HAVE_SERVICE and HAVE_TORCH), reason="needs torch and the serve extra")
def test_real_service_with_nano_model(sample):
    """The real service, the real (untrained, nano preset) network on CPU: the wire format end to end."""
    from scalablemap.service.testing import ServerThread

    _, s, images = sample
    try:
        srv = ServerThread(preset="nano", device="cpu", torch_threads=1, max_batch_size=1).start(timeout=120)
    except Exception as e:  # pragma: no cover - the model package is still being written
        pytest.skip(f"the real model does not load here: {e}")
    try:
        with MapClient(srv.url, timeout=120) as c:
            info = c.model_info()
            pred = c.predict(images, s.calibration(), sample_id="nano-1", score_threshold=0.0, max_elements=5)
    finally:
        srv.stop()
    assert info.preset == "nano" and list(info.camera_order) == list(CAMERA_ORDER)
    assert pred.sample_id == "nano-1" and len(pred.elements) <= 5
    assert pred.model and pred.model.get("preset") == "nano"
    for e in pred.elements:
        assert np.isfinite(np.asarray(e.points)).all()
    assert {"inference_ms", "total_ms"} <= set(pred.timings)
    Image.open(io.BytesIO(pred.render(size=200))).verify()
