"""Light uploads: the client downscales each image to the served model's input size and scales the intrinsics it
sends to match. The projection stays exact (a dot drawn at a 3D point's projection is found at the scaled
projection), the client sends the size GET /v1/model names, and against the real service with the shipped
checkpoint the light path's predictions agree with the full-resolution path's."""

from __future__ import annotations

import asyncio
import importlib.util
import io
import json
import math

import httpx
import numpy as np
import pytest
from PIL import Image

from scalablemap.client import AsyncMapClient, MapClient
from scalablemap.client._base import downscale_image, scale_intrinsics, scaled_calibration
from scalablemap.client.testing import _parse_multipart, fake_prediction
from scalablemap.geometry import CAMERA_ORDER, ego_to_image, nuscenes_rig, project_points
from scalablemap.schema import Calibration

HAVE_SERVICE = all(importlib.util.find_spec(m) is not None for m in ("fastapi", "uvicorn", "multipart", "torch"))


def _rig_calibration(size=(1600, 900)) -> Calibration:
    rig = nuscenes_rig()
    sx, sy = size[0] / rig["image_size"][0], size[1] / rig["image_size"][1]
    cams = {}
    for cam in CAMERA_ORDER:
        K = np.asarray(rig["cameras"][cam]["intrinsics"], dtype=np.float64)
        cams[cam] = {"intrinsics": scale_intrinsics(K, sx, sy), "sensor2ego": rig["cameras"][cam]["sensor2ego"]}
    return Calibration.model_validate({"cameras": cams})


def _project(calib: Calibration, cam: str, xyz) -> np.ndarray:
    c = calib.cameras[cam]
    M = ego_to_image(c.intrinsics, c.sensor2ego.translation, c.sensor2ego.rotation)
    uv, _, valid = project_points(M, np.asarray([xyz], dtype=np.float64))
    assert bool(np.asarray(valid).all())
    return np.asarray(uv, dtype=np.float64).reshape(-1, 2)[0]


def test_scaled_intrinsics_project_to_the_scaled_pixel():
    """K' = diag(sx, sy, 1) K moves every projection from (u, v) to (sx u, sy v), and the service's own
    per-axis rescaling (Calibration.ego2img_array(scales)) of the original K is the same matrix."""
    calib = _rig_calibration()
    sx, sy = 384 / 1600, 200 / 900  # per axis, deliberately different
    light = scaled_calibration(calib, dict.fromkeys(CAMERA_ORDER, (sx, sy)))
    points = [(12.0, 0.5, 0.0), (-9.0, 3.0, 1.2), (4.0, 9.0, 0.0), (4.0, -9.0, 0.3)]
    seen = 0
    for i, cam in enumerate(CAMERA_ORDER):
        for p in points:
            try:
                uv = _project(calib, cam, p)
            except AssertionError:  # behind this camera
                continue
            seen += 1
            np.testing.assert_allclose(_project(light, cam, p), [sx * uv[0], sy * uv[1]], rtol=0, atol=1e-9)
        np.testing.assert_allclose(light.ego2img_array()[i], calib.ego2img_array([(sx, sy)] * 6)[i], atol=1e-9)
    assert seen >= 6
    K = scale_intrinsics([[1000.0, 2.0, 800.0], [0.0, 1100.0, 450.0], [0.0, 0.0, 1.0]], 0.5, 0.25)
    assert K == ((500.0, 1.0, 400.0), (0.0, 275.0, 112.5), (0.0, 0.0, 1.0))


def _dot_image(size, centre, sigma=10.0) -> np.ndarray:
    """A grey image with a Gaussian dot at continuous pixel position `centre` (pixel i spans [i, i + 1))."""
    W, H = size
    u = np.arange(W) + 0.5
    v = np.arange(H) + 0.5
    g = np.exp(-((u[None, :] - centre[0]) ** 2 + (v[:, None] - centre[1]) ** 2) / (2 * sigma**2))
    arr = (20 + 230 * g).astype(np.uint8)
    return np.repeat(arr[..., None], 3, axis=2)


def _centroid(img: Image.Image) -> np.ndarray:
    a = np.asarray(img.convert("L"), dtype=np.float64)
    w = np.clip(a - 40.0, 0, None)  # the dot above the background
    v, u = np.mgrid[0 : a.shape[0], 0 : a.shape[1]]
    return np.array([((u + 0.5) * w).sum() / w.sum(), ((v + 0.5) * w).sum() / w.sum()])


@pytest.mark.parametrize("fmt", ["JPEG", "PNG", "array"])
@pytest.mark.parametrize("target", [(216, 384), (200, 384)])
def test_a_dot_at_a_projection_lands_at_the_scaled_projection(fmt, target):
    """1599x899 (not divisible by the reduction factor 4, the ceil rule matters) with a dot at the projection of
    a 3D point; after the client's downscale the dot is at the projection with the scaled intrinsics."""
    size = (1599, 899)
    calib = _rig_calibration(size)
    cam = "CAM_FRONT"
    uv = _project(calib, cam, (20.0, 2.5, 0.5))
    arr = _dot_image(size, uv)
    if fmt == "array":
        image = arr
    else:
        buf = io.BytesIO()
        Image.fromarray(arr).save(buf, format=fmt, **({"quality": 98} if fmt == "JPEG" else {}))
        image = buf.getvalue()
    light = downscale_image(image, target, image_format="png")
    assert light.size == (target[1], target[0]) and light.content_type == "image/png"
    sx, sy = light.scale
    assert math.isclose(sx, 384 / 1600) and math.isclose(sy, target[0] / 900)  # the ceil(W / 4) * 4 grid
    small = Image.open(io.BytesIO(light.data))
    assert small.size == light.size
    scaled = scaled_calibration(calib, {cam: light.scale})
    expect = _project(scaled, cam, (20.0, 2.5, 0.5))
    got = _centroid(small)
    assert np.abs(got - expect).max() < 0.1, (got, expect)  # a tenth of a (small) pixel
    # the convention matters: a half-pixel slip (centres at i instead of i + 0.5) would be caught
    assert np.abs(got - (expect - 0.5 * (1 - np.array([sx, sy])))).max() > 0.2


def test_small_images_are_sent_unchanged():
    arr = np.full((90, 160, 3), 99, np.uint8)
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG", quality=90)
    light = downscale_image(buf.getvalue(), (216, 384))
    assert light.scale == (1.0, 1.0) and light.data == buf.getvalue() and light.size == (160, 90)
    pil = Image.fromarray(np.zeros((900, 1600, 3), np.uint8))
    downscale_image(pil, (216, 384))
    pil.load()  # a caller's PIL image is left open


# --- the client ------------------------------------------------------------------------------------------------
def _images(size=(1600, 900)):
    out = {}
    for k, cam in enumerate(CAMERA_ORDER):
        buf = io.BytesIO()
        Image.fromarray(_dot_image(size, (400 + 100 * k, 300))).save(buf, format="JPEG", quality=92)
        out[cam] = buf.getvalue()
    return out


class _Recorder:
    """An httpx MockTransport handler: /v1/model answers `info` (or `model_status`), /v1/predict records the
    image sizes and the calibration sent and answers the stand-in's fake map."""

    def __init__(self, info=None, model_status=200):
        self.info = info if info is not None else {"preset": "nano", "input_size": {"height": 216, "width": 384}}
        self.model_status = model_status
        self.model_calls = 0
        self.sent = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        if request.url.path == "/v1/model":
            self.model_calls += 1
            return httpx.Response(self.model_status, json=self.info)
        parts = _parse_multipart(request.headers["content-type"], request.read())
        calib = json.loads(parts.pop("calibration")[1])
        sizes = {cam: Image.open(io.BytesIO(data)).size for cam, (_, data) in parts.items()}
        self.sent.append({"sizes": sizes, "calibration": calib, "bytes": sum(len(d) for _, d in parts.values())})
        return httpx.Response(200, json=fake_prediction(calib.get("sample_id")))


def test_client_sends_the_model_input_size_and_scaled_intrinsics():
    rec = _Recorder()
    calib = _rig_calibration()
    images = _images()
    with MapClient("http://srv:8000", transport=httpx.MockTransport(rec), light_uploads=True) as c:
        c.predict(images, calib, sample_id="a")
        c.predict(images, calib, sample_id="b")
        assert c.upload_size == (216, 384)
    with MapClient("http://srv:8000", transport=httpx.MockTransport(rec)) as c:
        c.predict(images, calib, sample_id="full")
    assert rec.model_calls == 1  # asked once per client; the full-resolution client never asks
    light, full = rec.sent[0], rec.sent[2]
    assert set(light["sizes"].values()) == {(384, 216)} and set(full["sizes"].values()) == {(1600, 900)}
    assert light["bytes"] < full["bytes"] / 5
    for cam in CAMERA_ORDER:
        K = np.asarray(light["calibration"]["cameras"][cam]["intrinsics"])
        np.testing.assert_allclose(K, np.asarray(scale_intrinsics(calib.cameras[cam].intrinsics, 0.24, 0.24)))
        assert full["calibration"]["cameras"][cam]["intrinsics"] == [list(r) for r in calib.cameras[cam].intrinsics]


def test_client_falls_back_to_full_resolution():
    calib = _rig_calibration()
    images = _images()
    silent = _Recorder(info={"preset": "stand-in"})  # no input_size: full resolution, never asked again
    with MapClient("http://srv:8000", transport=httpx.MockTransport(silent), light_uploads=True) as c:
        c.predict(images, calib)
        c.predict(images, calib)
    assert silent.model_calls == 1 and {s for x in silent.sent for s in x["sizes"].values()} == {(1600, 900)}
    failing = _Recorder(model_status=500)  # lookup failed: full resolution now, asked again after a while
    with MapClient("http://srv:8000", transport=httpx.MockTransport(failing), light_uploads=True) as c:
        c.predict(images, calib)
        c.predict(images, calib)
        assert failing.model_calls == 1
        c._upload_size_retry_at = 0.0  # the retry interval has passed
        failing.model_status = 200
        c.predict(images, calib)
    assert failing.model_calls == 2 and set(failing.sent[-1]["sizes"].values()) == {(384, 216)}
    explicit = _Recorder()
    with MapClient("http://srv:8000", transport=httpx.MockTransport(explicit), upload_size=(100, 200)) as c:
        c.predict(images, calib)
    assert explicit.model_calls == 0 and set(explicit.sent[0]["sizes"].values()) == {(200, 100)}


def test_async_client_asks_once_for_concurrent_calls():
    rec = _Recorder()
    calib = _rig_calibration()
    images = _images()

    async def go():
        async with AsyncMapClient("http://srv:8000", transport=httpx.MockTransport(rec), light_uploads=True) as c:
            await asyncio.gather(*(c.predict(images, calib, sample_id=f"s{i}") for i in range(4)))

    asyncio.run(go())
    assert rec.model_calls == 1 and len(rec.sent) == 4
    assert {s for x in rec.sent for s in x["sizes"].values()} == {(384, 216)}


# --- against the real service -----------------------------------------------------------------------------------
AGREEMENT_TOLERANCE_M = 0.5
"""Mean chamfer distance allowed between matched elements of the light and full paths, metres (the benchmark
measures about 0.1 m over 20 held-out samples, docs/benchmarks.md); the evaluation's tightest threshold is 0.5 m."""


@pytest.mark.skipif(not HAVE_SERVICE, reason="needs torch and the serve extra")
def test_light_and_full_uploads_agree_on_the_real_service(tmp_path):
    from scalablemap.bench.serve_bench import _match_distance, make_sample
    from scalablemap.formats.manifest import read_manifest
    from scalablemap.service.testing import ServerThread

    data = make_sample(tmp_path / "sample", seed=90210)  # a held-out synthetic scene, 1600x900 JPEGs
    _, s = next(read_manifest(data / "manifest.jsonl"))
    images = {cam: data / rel for cam, rel in s.images.items()}
    srv = ServerThread(device="cpu", torch_threads=1, max_batch_size=1).start(timeout=300)
    try:
        with MapClient(srv.url, timeout=300) as full, MapClient(srv.url, timeout=300, light_uploads=True) as light:
            pf = full.predict(images, s.calibration(), score_threshold=0.3)
            pl = light.predict(images, s.calibration(), score_threshold=0.3)
            assert light.upload_size == tuple(full.model_info().input_size[k] for k in ("height", "width"))
    finally:
        srv.stop()
    assert pf.elements, "the shipped checkpoint finds elements in a synthetic scene"
    dists, unmatched = _match_distance(pf.elements, pl.elements)
    assert dists and float(np.mean(dists)) < AGREEMENT_TOLERANCE_M, (np.mean(dists), dists)
    assert unmatched <= max(2, 0.2 * (len(pf.elements) + len(pl.elements)))


@pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="needs torch for the reference resize")
@pytest.mark.parametrize("src_hw", [(225, 400), (899, 1599), (100, 150)])
def test_client_resize_is_the_service_resize(src_hw):
    """The client resizes with the taps of the service's preprocessing (PyTorch's bilinear, align_corners=False,
    no antialias): the same values up to the final rounding to uint8."""
    import torch
    import torch.nn.functional as F

    from scalablemap.client._base import bilinear_resize

    rng = np.random.default_rng(0)
    arr = rng.integers(0, 256, size=(*src_hw, 3), dtype=np.uint8)
    ref = (
        F.interpolate(
            torch.from_numpy(arr).permute(2, 0, 1)[None].float(), size=(216, 384), mode="bilinear", align_corners=False
        )[0]
        .permute(1, 2, 0)
        .numpy()
    )
    got = bilinear_resize(arr, (216, 384)).astype(np.float64)
    assert np.abs(got - ref).max() <= 0.5 + 0.01  # float32 sums in another order
