"""Admission before the body is read, and the body read timeout (service/admission.py), against a real
`scalablemap serve` subprocess over raw sockets to 127.0.0.1; plus the full-size decode cap (service/parsing.py).

The server runs with a small upload budget (2 uploads, 6 MiB) and short body timeouts (2 s without a byte,
64 KiB/s on average after that), so each case takes seconds: a third upload is refused 503 at once while two are
being received; a chunked body that outgrows the byte budget is refused mid-body; a stalled body and one that
trickles too slowly get 408 and the connection is closed; /healthz answers meanwhile; on SIGTERM a slow upload
cannot hold the drain past its timeout.
"""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import time

import httpx
import numpy as np
import pytest
from PIL import Image

from scalablemap.service.errors import ProblemError
from scalablemap.service.parsing import Limits, decode_image
from scalablemap.service.testing import free_port, multipart_files, synthetic_request, wait_ready

pytest.importorskip("torch")

from test_service_e2e import _start, _stop

PROBLEM = "application/problem+json"
STALL_S = 2.0
DRAIN_DELAY_S = 0.5
DRAIN_TIMEOUT_S = 4.0


@pytest.fixture(scope="module")
def started_server(tmp_path_factory):
    port = free_port()
    env = {
        "SCALABLEMAP_DEVICE": "cpu",
        "SCALABLEMAP_MAX_UPLOADS": "2",
        "SCALABLEMAP_MAX_BODY_BYTES": str(4 * 1024 * 1024),
        "SCALABLEMAP_MAX_UPLOAD_BYTES": str(6 * 1024 * 1024),
        "SCALABLEMAP_BODY_STALL_TIMEOUT_S": str(STALL_S),
        "SCALABLEMAP_BODY_MIN_RATE": str(64 * 1024),
        "SCALABLEMAP_DRAIN_DELAY_S": str(DRAIN_DELAY_S),
        "SCALABLEMAP_DRAIN_TIMEOUT_S": str(DRAIN_TIMEOUT_S),
    }
    log_path = tmp_path_factory.mktemp("admission") / "server.log"
    with open(log_path, "wb") as log:
        proc = _start(port, env=env, stdout=log)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc, log_path=log_path)
        yield url, port, proc
    finally:
        _stop(proc)


@pytest.fixture
def server(started_server):
    """The module's server once it holds no upload slot: a slot comes back when the server sees its client go (or
    the body stall), which a busy machine can delay past the end of the test before."""
    url = started_server[0]
    stop = time.monotonic() + 3 * STALL_S + 10
    while (n := _metric(url, "scalablemap_uploads_in_flight")) != 0:
        assert time.monotonic() < stop, f"{n} uploads still in flight before the test"
        time.sleep(0.1)
    return started_server


@pytest.fixture(scope="module")
def body():
    images, calib = synthetic_request(size=(1600, 900), sample_id="admission")
    req = httpx.Request("POST", "http://127.0.0.1/v1/predict", files=multipart_files(images, calib))
    return req.read(), req.headers["content-type"]


def _head(ctype: str, length: int | None) -> bytes:
    h = f"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {ctype}\r\n"
    h += "Transfer-Encoding: chunked\r\n" if length is None else f"Content-Length: {length}\r\n"
    return (h + "\r\n").encode()


def _connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=30)
    s.settimeout(30)
    return s


def _read_answer(s: socket.socket) -> tuple[int, dict, bytes]:
    """One HTTP answer (status, lower-case headers, body) read from `s`."""
    raw = bytearray()
    while b"\r\n\r\n" not in raw:
        chunk = s.recv(65536)
        if not chunk:
            raise AssertionError(f"connection closed before an answer: {bytes(raw)!r}")
        raw += chunk
    head, _, rest = bytes(raw).partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
    n = int(headers.get("content-length", "0"))
    while len(rest) < n:
        chunk = s.recv(65536)
        if not chunk:
            break
        rest += chunk
    return int(lines[0].split()[1]), headers, rest[:n]


def _closed_by_server(s: socket.socket) -> bool:
    try:
        return s.recv(1) == b""
    except ConnectionResetError:
        return True


def _metric(url: str, name: str) -> float:
    for line in httpx.get(url + "/metrics").text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[-1])
    raise AssertionError(f"{name} not in /metrics")


def _problem(status: int, headers: dict, payload: bytes, code: int, slug: str) -> dict:
    assert status == code, payload[:500]
    assert headers["content-type"] == PROBLEM
    doc = json.loads(payload)
    assert doc["status"] == code and doc["type"].endswith("/" + slug), doc
    return doc


def test_third_upload_is_refused_at_once_while_two_are_received(server, body):
    url, port, _ = server
    data, ctype = body
    full_before = _metric(url, 'scalablemap_rejected_total{reason="uploads_full"}')
    slow = [_connect(port) for _ in range(2)]
    try:
        for s in slow:  # two admitted uploads, half their body sent
            s.sendall(_head(ctype, len(data)) + data[: len(data) // 2])
        time.sleep(0.3)
        assert _metric(url, "scalablemap_uploads_in_flight") == 2
        t0 = time.monotonic()
        with _connect(port) as third:
            third.sendall(_head(ctype, len(data)) + data[:1000])
            status, headers, payload = _read_answer(third)
            waited = time.monotonic() - t0
            doc = _problem(status, headers, payload, 503, "uploads-full")
            assert headers["retry-after"] == "1" and headers["connection"] == "close"
            assert "max_uploads" in doc["detail"]
            assert _closed_by_server(third)
        assert waited < 1.0, waited  # at arrival, not after the body
        t1 = time.monotonic()
        assert httpx.get(url + "/healthz", timeout=5).status_code == 200
        assert time.monotonic() - t1 < 1.0
        for s in slow:  # the admitted ones complete normally
            s.sendall(data[len(data) // 2 :])
        for s in slow:
            status, _, payload = _read_answer(s)
            assert status == 200, payload[:300]
            assert json.loads(payload)["type"] == "FeatureCollection"
    finally:
        for s in slow:
            s.close()
    assert _metric(url, 'scalablemap_rejected_total{reason="uploads_full"}') == full_before + 1
    assert _metric(url, "scalablemap_uploads_in_flight") == 0
    assert _metric(url, "scalablemap_upload_bytes_reserved") == 0


def test_chunked_body_outgrowing_the_byte_budget_is_refused_mid_body(server, body):
    url, port, _ = server
    data, ctype = body
    big = 4 * 1024 * 1024  # declared: reserves 4 of the 6 MiB
    with _connect(port) as holder, _connect(port) as chunked:
        holder.sendall(_head(ctype, big) + data[:1000])
        time.sleep(0.2)
        assert _metric(url, "scalablemap_upload_bytes_reserved") == big
        boundary = ctype.partition("boundary=")[2].encode()
        opening = b"--" + boundary + b'\r\nContent-Disposition: form-data; name="CAM_FRONT"\r\n\r\n'
        chunked.sendall(_head(ctype, None) + f"{len(opening):x}\r\n".encode() + opening + b"\r\n")
        piece = b"x" * (512 * 1024)  # the part's data: a valid body so far, just too much of it
        status = None
        for _ in range(8):  # 4 MiB would be needed; 2 MiB are left
            try:
                chunked.sendall(f"{len(piece):x}\r\n".encode() + piece + b"\r\n")
            except (BrokenPipeError, ConnectionResetError):
                break
            time.sleep(0.05)
        status, headers, payload = _read_answer(chunked)
        _problem(status, headers, payload, 503, "uploads-full")
        assert headers["retry-after"] == "1"
        assert "outgrew" in json.loads(payload)["detail"]
    deadline = time.monotonic() + 5
    while _metric(url, "scalablemap_upload_bytes_reserved") and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _metric(url, "scalablemap_upload_bytes_reserved") == 0


def test_stalled_body_gets_408_and_the_connection_is_closed(server, body):
    url, port, _ = server
    data, ctype = body
    before = _metric(url, 'scalablemap_rejected_total{reason="body_timeout"}')
    with _connect(port) as s:
        t0 = time.monotonic()
        s.sendall(_head(ctype, len(data)) + data[: len(data) // 3])
        status, headers, payload = _read_answer(s)
        waited = time.monotonic() - t0
        doc = _problem(status, headers, payload, 408, "request-timeout")
        assert headers["connection"] == "close" and "body_stall_timeout_s" in doc["detail"]
        assert _closed_by_server(s)
    assert STALL_S - 0.2 <= waited < STALL_S + 2.0, waited
    assert _metric(url, 'scalablemap_rejected_total{reason="body_timeout"}') == before + 1
    assert httpx.post(url + "/v1/predict", content=data, headers={"content-type": ctype}).status_code == 200


def test_body_below_the_minimum_rate_gets_408(server, body):
    url, port, _ = server
    data, ctype = body
    with _connect(port) as s:
        s.sendall(_head(ctype, len(data)))
        t0 = time.monotonic()
        status = None
        for i in range(0, len(data), 8 * 1024):  # 8 KiB every 0.5 s: 16 KiB/s, never a stall, far below 64 KiB/s
            try:
                s.sendall(data[i : i + 8 * 1024])
            except (BrokenPipeError, ConnectionResetError):
                break
            s.settimeout(0.5)
            try:
                if s.recv(1, socket.MSG_PEEK):
                    break
            except TimeoutError:
                pass
            if time.monotonic() - t0 > 20:
                break
        s.settimeout(30)
        status, headers, payload = _read_answer(s)
        waited = time.monotonic() - t0
        doc = _problem(status, headers, payload, 408, "request-timeout")
        assert "body_min_rate" in doc["detail"]
    # 16 KiB/s after the grace: the average falls below 64 KiB/s at about 2 s + received / 64 KiB (~2.7 s)
    assert STALL_S <= waited < STALL_S + 4.0, waited


def test_probes_answer_while_uploads_stall(server, body):
    url, port, _ = server
    data, ctype = body
    slow = [_connect(port) for _ in range(2)]
    try:
        for s in slow:
            s.sendall(_head(ctype, len(data)) + data[:5000])
        took = []
        with httpx.Client(timeout=5) as client:
            for _ in range(10):
                for path in ("/healthz", "/readyz"):
                    t0 = time.monotonic()
                    assert client.get(url + path).status_code == 200
                    took.append(time.monotonic() - t0)
                time.sleep(0.05)
        # not behind the stalled bodies (they hold their slots for STALL_S); the bound is loose because the
        # machine running the suite may be busy, the median shows the usual case
        assert max(took) < STALL_S, took
        assert sorted(took)[len(took) // 2] < 0.5, took
    finally:
        for s in slow:
            s.close()


def test_sigterm_does_not_wait_for_a_slow_upload_past_the_drain_timeout(server, body):
    """Last in this module: it stops the server."""
    url, port, proc = server
    data, ctype = body
    boundary = ctype.partition("boundary=")[2].encode()
    opening = b"--" + boundary + b'\r\nContent-Disposition: form-data; name="CAM_FRONT"\r\n\r\n'
    with _connect(port) as s:
        s.sendall(_head(ctype, 4 * 1024 * 1024) + opening)
        time.sleep(0.2)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        stop = t0 + 30
        # keep the body coming at 128 KiB/s (above body_min_rate, never a stall; its declared 4 MiB would take
        # 32 s) so only the drain can end it
        status = None
        while time.monotonic() < stop and proc.poll() is None:
            try:
                s.sendall(b"x" * 16 * 1024)
            except (BrokenPipeError, ConnectionResetError):
                break
            s.settimeout(0.125)
            try:
                if s.recv(1, socket.MSG_PEEK):
                    s.settimeout(30)
                    status, headers, payload = _read_answer(s)
                    break
            except TimeoutError:
                pass
        answered = time.monotonic() - t0
        proc.wait(30)
        exited = time.monotonic() - t0
    assert status == 503 and json.loads(payload)["type"].endswith("/draining"), (status, payload[:300])
    # the body got half the drain timeout after admission stopped
    assert DRAIN_DELAY_S + DRAIN_TIMEOUT_S / 2 - 0.3 <= answered < DRAIN_DELAY_S + DRAIN_TIMEOUT_S / 2 + 2.0
    assert proc.returncode == 0
    assert exited < DRAIN_DELAY_S + DRAIN_TIMEOUT_S + 3.0, exited


# --- the full-size decode cap (in process) ---------------------------------------------------------------------------
def _encoded(w: int, h: int, fmt: str, **kw) -> bytes:
    arr = np.zeros((h, w, 3), np.uint8)
    arr[:, :, 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format=fmt, **kw)
    return buf.getvalue()


TARGET = (216, 384)  # nano's input (H, W): the default cap is 64 x 82,944 = 5,308,416 pixels


def test_default_decode_cap_is_64_times_the_model_input():
    limits = Limits()
    assert limits.decode_pixel_cap(TARGET) == 64 * 216 * 384
    assert limits.decode_pixel_cap((450, 800)) == 64 * 450 * 800
    assert limits.decode_pixel_cap((2000, 2000)) == limits.max_image_pixels  # never above the header limit
    assert Limits(max_decode_pixels=1000).decode_pixel_cap(TARGET) == 1000


def test_png_over_the_decode_cap_is_413_and_at_the_cap_decodes():
    limits = Limits()
    ok = decode_image("CAM_FRONT", _encoded(3072, 1728, "PNG"), limits, TARGET)  # exactly 64 x the input
    assert ok.array.shape == (1728, 3072, 3)
    with pytest.raises(ProblemError) as e:
        decode_image("CAM_BACK", _encoded(3072, 1730, "PNG"), limits, TARGET)
    assert e.value.status == 413 and e.value.slug == "image-too-large"
    assert e.value.errors[0]["field"] == "CAM_BACK" and "full-size decode limit" in e.value.errors[0]["message"]


def test_progressive_jpeg_over_the_cap_is_413_baseline_decodes_reduced():
    limits = Limits()
    w, h = 4096, 2304  # 9.4 Mpx: over the full-size cap, within max_image_pixels
    with pytest.raises(ProblemError) as e:
        decode_image("CAM_FRONT", _encoded(w, h, "JPEG", progressive=True), limits, TARGET)
    assert e.value.status == 413 and "progressive JPEG" in e.value.detail
    img = decode_image("CAM_FRONT", _encoded(w, h, "JPEG"), limits, TARGET)  # baseline: drafted to 1/8
    assert img.array.shape == (h // 8, w // 8, 3) and img.source_size == (w, h)


def test_upload_budget_settings_are_validated():
    from pydantic import ValidationError

    from scalablemap.service.config import Settings

    with pytest.raises(ValidationError, match="max_upload_bytes"):
        Settings(max_body_bytes=64 * 1024 * 1024, max_upload_bytes=32 * 1024 * 1024)
    env = {"SCALABLEMAP_MAX_UPLOADS": "3", "SCALABLEMAP_BODY_STALL_TIMEOUT_S": "2.5"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        s = Settings()
        assert s.max_uploads == 3 and s.body_stall_timeout_s == 2.5
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def test_upload_budget_counts_slots_and_bytes():
    from scalablemap.service.admission import UploadBudget

    b = UploadBudget(max_uploads=2, max_bytes=100)
    t1 = b.acquire(60)
    assert t1 is not None and b.acquire(50) is None  # bytes
    t2 = b.acquire(0)  # a chunked body starts at 0
    assert t2 is not None and b.acquire(0) is None  # slots
    assert b.grow(t2, 40) and not b.grow(t2, 1)
    b.release(t1)
    b.release(t1)  # idempotent
    assert (b.uploads, b.bytes) == (1, 40)
    b.release(t2)
    assert (b.uploads, b.bytes, b.peak_uploads, b.peak_bytes) == (0, 0, 2, 100)


def test_memory_bound_is_the_documented_formula():
    from scalablemap.service.config import Settings
    from scalablemap.service.runtime import DECODE_BYTES_PER_PIXEL, SLACK_BYTES, memory_bound

    s = Settings(decode_threads=2)
    m = memory_bound(s, 400 * 2**20, (128, 384), 5_308_416)
    input_bytes = 6 * 3 * 128 * 384 * 4
    assert m["bodies"] == 2 * s.max_upload_bytes  # 16 uploads x 16 MiB parts >= the byte budget
    assert m["inputs"] == (16 + 32 + 4) * input_bytes
    assert m["decodes"] == 2 * 5_308_416 * DECODE_BYTES_PER_PIXEL
    assert m["total"] == 400 * 2**20 + m["bodies"] + m["inputs"] + m["decodes"] + SLACK_BYTES
    two = memory_bound(s, 400 * 2**20, (128, 384), 5_308_416, streams=2)  # each stream executes up to a batch
    assert two["inputs"] == (16 + 32 + 2 * 4) * input_bytes
    small = memory_bound(Settings(decode_threads=2, max_uploads=2), 0, (128, 384), 1)
    assert small["bodies"] == s.max_upload_bytes + 2 * s.max_image_bytes
