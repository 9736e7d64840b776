"""The service's worst-case memory holds under hostile load (docs/security.md, "Memory bound").

A `scalablemap serve` subprocess with the default limits (64 MiB bodies, 16 uploads, 256 MiB of upload budget)
receives maximum-size uploads from 24 concurrent clients over real sockets: each body is just under 64 MiB, six
PNGs at exactly the full-size decode cap (64 x the model input) padded to 10.6 MiB each, sent at 32 MiB/s;
clients refused with 503 retry after their Retry-After. Meanwhile /healthz is probed and the server's VmRSS is
sampled from /proc. The peak (VmHWM) must stay under the bound the server states for its settings
(`/v1/model` -> service.memory_bound_bytes, the formula of docs/security.md, checked here term by term), probes
must keep answering, and once idle the server must give the memory back: idle RSS well below the peak, and
no higher after a second round of maximum-size requests (no ratchet).
"""

from __future__ import annotations

import io
import json
import os
import socket
import statistics
import sys
import threading
import time

import httpx
import numpy as np
import orjson
import pytest
from PIL import Image

from scalablemap.geometry import CAMERA_ORDER, nuscenes_rig
from scalablemap.service.testing import free_port, wait_ready

pytest.importorskip("torch")

from test_service_e2e import _start, _stop

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/PID/status")

MiB = 1024 * 1024
CLIENTS = 24
LOAD_S = 10.0
RATE = 32 * MiB  # bytes/s per client
SIZE = (3072, 1728)  # 5,308,416 px = 64 x nano's 216 x 384 input: exactly the default full-size decode cap


def _status_kib(pid: int, field: str) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise AssertionError(f"{field} not in /proc/{pid}/status")


def _max_size_body(max_body: int) -> tuple[bytes, str]:
    """A valid prediction body just under `max_body` bytes: six copies of one PNG at the decode cap, each padded
    after its IEND chunk (ignored by decoders) so that the six parts fill the body."""
    w, h = SIZE
    arr = np.zeros((h, w, 3), np.uint8)
    arr[h // 2 :] = 90
    arr[:, :, 2] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG", compress_level=1)
    png = buf.getvalue()
    rig = nuscenes_rig()
    rw, rh = rig["image_size"]
    cams = {}
    for cam, c in rig["cameras"].items():
        K = np.asarray(c["intrinsics"], dtype=np.float64).copy()
        K[0] *= w / rw
        K[1] *= h / rh
        cams[cam] = {"intrinsics": K.tolist(), "sensor2ego": c["sensor2ego"]}
    calib = orjson.dumps({"cameras": cams, "sample_id": "max-size"})
    boundary = "memorybound0123456789"
    overhead = 8 * 1024  # part heads, the calibration, the closing boundary (generous)
    per_image = (max_body - len(calib) - overhead) // 6
    assert per_image <= 16 * MiB
    padded = png + os.urandom(per_image - len(png))
    out = bytearray()
    for cam in CAMERA_ORDER:
        out += f'--{boundary}\r\nContent-Disposition: form-data; name="{cam}"; filename="{cam}.png"\r\n'.encode()
        out += b"Content-Type: image/png\r\n\r\n" + padded + b"\r\n"
    out += f'--{boundary}\r\nContent-Disposition: form-data; name="calibration"\r\n\r\n'.encode() + calib + b"\r\n"
    out += f"--{boundary}--\r\n".encode()
    assert max_body - 16 * 1024 < len(out) <= max_body
    return bytes(out), f"multipart/form-data; boundary={boundary}"


def _answer_status(s: socket.socket) -> int:
    raw = bytearray()
    while b"\r\n\r\n" not in raw:
        chunk = s.recv(65536)
        if not chunk:
            return -1
        raw += chunk
    return int(raw.split(b" ", 2)[1])


def _client(port: int, body: bytes, ctype: str, stop: float, results: list, lock: threading.Lock) -> None:
    head = (
        f"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {ctype}\r\n"
        f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
    ).encode()
    piece = 512 * 1024
    while time.monotonic() < stop:
        status = -1
        with socket.create_connection(("127.0.0.1", port), timeout=60) as s:
            s.settimeout(60)
            s.sendall(head)
            s.setblocking(False)
            t0 = time.monotonic()
            sent = 0
            refused = False
            while sent < len(body):
                try:
                    if s.recv(1, socket.MSG_PEEK):  # answered before the body: refused
                        refused = True
                        break
                except BlockingIOError:
                    pass
                except OSError:
                    refused = True
                    break
                try:
                    sent += s.send(body[sent : sent + piece])
                except BlockingIOError:
                    time.sleep(0.005)
                except OSError:
                    refused = True
                    break
                pause = t0 + sent / RATE - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
            s.settimeout(60)
            s.setblocking(True)
            try:
                status = _answer_status(s)
            except OSError:
                status = -1
        with lock:
            results.append((status, refused))
        if status == 200:
            return
        time.sleep(1.0)  # Retry-After


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    port = free_port()
    log_path = tmp_path_factory.mktemp("memory") / "server.log"
    env = {"SCALABLEMAP_DEVICE": "cpu"}
    with open(log_path, "wb") as log:
        proc = _start(port, env=env, stdout=log)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc, log_path=log_path)
        yield url, port, proc
    finally:
        _stop(proc)


def test_concurrent_max_size_uploads_stay_under_the_stated_bound(server):
    url, port, proc = server
    from scalablemap.service.config import Settings
    from scalablemap.service.runtime import memory_bound

    info = httpx.get(url + "/v1/model").json()
    svc = info["service"]
    settings = Settings()
    body, ctype = _max_size_body(settings.max_body_bytes)
    bound = svc["memory_bound_bytes"]
    # the stated bound is the documented formula for the default settings, above the warm baseline
    hp, wp = 128, 384  # nano's padded input (216 x 384 with 88 rows cropped)
    baseline = _status_kib(proc.pid, "VmHWM")
    expected = memory_bound(settings, 0, (hp, wp), svc["max_decode_pixels"], info["inference_streams"])
    assert svc["max_decode_pixels"] == SIZE[0] * SIZE[1]
    # the server's own baseline is its VmHWM when it became ready (the kernel updates the high-water mark
    # lazily, so readings taken at different times may differ by a few pages)
    assert 0 < bound - expected["total"] <= baseline + MiB

    samples: list[int] = []
    probes: list[float] = []
    done = threading.Event()

    def sample():
        while not done.is_set():
            samples.append(_status_kib(proc.pid, "VmRSS"))
            time.sleep(0.05)

    def probe():
        with httpx.Client(timeout=10) as c:
            while not done.is_set():
                t0 = time.monotonic()
                assert c.get(url + "/healthz").status_code == 200
                probes.append(time.monotonic() - t0)
                time.sleep(0.2)

    results: list = []
    lock = threading.Lock()
    stop = time.monotonic() + LOAD_S
    helpers = [threading.Thread(target=sample), threading.Thread(target=probe)]
    clients = [threading.Thread(target=_client, args=(port, body, ctype, stop, results, lock)) for _ in range(CLIENTS)]
    for t in helpers + clients:
        t.start()
    for t in clients:
        t.join(120)
    done.set()
    for t in helpers:
        t.join(30)
    hwm = _status_kib(proc.pid, "VmHWM")
    ok = sum(1 for st, _ in results if st == 200)
    refused = sum(1 for st, _ in results if st == 503)
    report = {
        "bound_MiB": bound / MiB,
        "hwm_MiB": hwm / MiB,
        "baseline_hwm_MiB": baseline / MiB,
        "peak_rss_sampled_MiB": max(samples) / MiB,
        "ok": ok,
        "refused_503": refused,
        "other": [st for st, _ in results if st not in (200, 503)],
        "healthz_max_s": max(probes),
        "healthz_median_s": statistics.median(probes),
    }
    print(json.dumps(report))
    assert ok >= 4 and refused >= CLIENTS - 16, report  # admitted ones were served, the budget did refuse
    assert not report["other"], report
    assert hwm <= bound and max(samples) <= bound, report
    # probes are not queued behind the uploads; the bounds leave room for a busy machine running the suite (the
    # usual case is the median)
    probes.sort()
    report["healthz_p95_s"] = probes[int(0.95 * (len(probes) - 1))]
    assert len(probes) >= LOAD_S / 0.5 and statistics.median(probes) < 0.25, report
    assert report["healthz_p95_s"] < 1.0 and max(probes) < 5.0, report

    # idle again: the large requests' memory goes back to the OS (the trim after them) instead of staying at the
    # high-water mark, and a second round of maximum-size requests does not ratchet it up
    time.sleep(2.5)
    idle1 = _status_kib(proc.pid, "VmRSS")
    round2: list = []
    _client(port, body, ctype, time.monotonic() + 30, round2, lock)
    time.sleep(2.5)
    idle2 = _status_kib(proc.pid, "VmRSS")
    report.update(idle_after_load_MiB=idle1 / MiB, idle_after_round2_MiB=idle2 / MiB)
    print(json.dumps(report))
    assert [st for st, _ in round2] == [200], report
    assert idle1 <= hwm - 128 * MiB, report
    assert idle2 <= idle1 + 32 * MiB, report
