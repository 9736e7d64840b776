"""A load generator for the HTTP service, run as its own process (`python -m scalablemap.bench.loadgen`).

Closed loop: N workers, each sends its next request as soon as the previous one returns.
Open loop: requests arrive as a Poisson process at a fixed rate; latency is measured from the *scheduled*
arrival time, so a slow server cannot hide its queueing delay (no coordinated omission).

The multipart body is built once, as bytes, so the generator spends almost no CPU per request.
Prints one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np


def build_multipart(images: dict[str, bytes], calibration: dict) -> tuple[bytes, str]:
    """Body bytes and content type of a /v1/predict request (six JPEG parts + the calibration JSON part)."""
    boundary = "smb" + uuid.UUID(int=0x5CA1AB1E).hex
    chunks = []
    for cam, data in images.items():
        chunks.append(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{cam}"; filename="{cam}.jpg"\r\n'
            f"Content-Type: image/jpeg\r\n\r\n".encode()
        )
        chunks.append(data)
        chunks.append(b"\r\n")
    chunks.append(
        f'--{boundary}\r\nContent-Disposition: form-data; name="calibration"; filename="calibration.json"\r\n'
        f"Content-Type: application/json\r\n\r\n".encode()
    )
    chunks.append(json.dumps(calibration).encode())
    chunks.append(f"\r\n--{boundary}--\r\n".encode())
    return b"".join(chunks), f"multipart/form-data; boundary={boundary}"


def load_sample(sample_dir: str) -> tuple[dict[str, bytes], dict]:
    """Read the first sample of a dataset folder: (camera -> JPEG bytes, calibration dict)."""
    from scalablemap.formats.manifest import read_manifest

    root = Path(sample_dir)
    _, sample = next(read_manifest(root / "manifest.jsonl"))
    images = {cam: (root / rel).read_bytes() for cam, rel in sample.images.items()}
    doc = sample.model_dump(mode="json")
    calib = {"cameras": doc["cameras"], "sample_id": doc["sample_id"]}
    return images, calib


class _Recorder:
    def __init__(self):
        self.lock = threading.Lock()
        self.lat: list[float] = []
        self.status: dict[str, int] = {}
        self.errors = 0
        self.stages: dict[str, list[float]] = {}

    def add(self, dt: float, status: int | None, timing_header: str | None = None):
        with self.lock:
            key = str(status) if status is not None else "error"
            self.status[key] = self.status.get(key, 0) + 1
            if status == 200:
                self.lat.append(dt)
                for k, v in _stages(timing_header).items():
                    self.stages.setdefault(k, []).append(v)
            else:
                self.errors += 1


def _stages(header: str | None) -> dict[str, float]:
    """The server's X-Timing header (JSON) -> {stage_ms: value}; {} when absent or malformed."""
    if not header:
        return {}
    try:
        doc = json.loads(header)
    except ValueError:
        return {}
    return {k: float(v) for k, v in doc.items() if k.endswith("_ms") and isinstance(v, (int, float))}


def closed_loop(url: str, body: bytes, ctype: str, concurrency: int, requests: int, duration: float) -> dict:
    rec = _Recorder()
    counter = {"n": 0}
    lock = threading.Lock()
    t_end = time.perf_counter() + duration

    def worker():
        with httpx.Client(timeout=120.0) as client:
            while True:
                with lock:
                    if counter["n"] >= requests or time.perf_counter() > t_end:
                        return
                    counter["n"] += 1
                t0 = time.perf_counter()
                try:
                    r = client.post(url, content=body, headers={"content-type": ctype})
                    rec.add(time.perf_counter() - t0, r.status_code, r.headers.get("x-timing"))
                except httpx.HTTPError:
                    rec.add(time.perf_counter() - t0, None)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker) for _ in range(concurrency)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    return _report(rec, wall, {"mode": "closed", "concurrency": concurrency})


def open_loop(url: str, body: bytes, ctype: str, rate: float, duration: float, seed: int = 0) -> dict:
    rec = _Recorder()
    rng = np.random.default_rng(seed)
    n = max(int(rate * duration), 1)
    arrivals = np.cumsum(rng.exponential(1.0 / rate, size=n))
    local = threading.local()

    def client():
        if not hasattr(local, "c"):
            local.c = httpx.Client(timeout=120.0)
        return local.c

    def send(t_sched: float):
        timing = None
        try:
            r = client().post(url, content=body, headers={"content-type": ctype})
            status, timing = r.status_code, r.headers.get("x-timing")
        except httpx.HTTPError:
            status = None
        rec.add(time.perf_counter() - t_sched, status, timing)

    start = time.perf_counter() + 0.05
    with ThreadPoolExecutor(max_workers=64) as pool:
        for a in arrivals:
            t_sched = start + a
            delay = t_sched - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            pool.submit(send, t_sched)
    wall = time.perf_counter() - start
    return _report(rec, wall, {"mode": "open", "rate": rate, "offered": n})


def _report(rec: _Recorder, wall: float, extra: dict) -> dict:
    from scalablemap.bench.stats import summarize_ms

    ok = len(rec.lat)
    return {
        **extra,
        "ok": ok,
        "errors": rec.errors,
        "status": rec.status,
        "wall_s": wall,
        "samples_per_s": ok / wall if wall > 0 else 0.0,
        "latency_ms": summarize_ms(rec.lat),
        "latencies_s": [round(x, 6) for x in rec.lat],
        # the server's own stage timings (X-Timing), medians over the successful requests
        "server_stages_ms": {k: float(np.median(v)) for k, v in rec.stages.items()},
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--url", required=True)
    p.add_argument("--sample", required=True, help="dataset folder; its first sample is sent")
    p.add_argument("--mode", choices=["closed", "open"], default="closed")
    p.add_argument("--concurrency", type=int, default=1)
    p.add_argument("--requests", type=int, default=20)
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--rate", type=float, default=1.0)
    p.add_argument("--warmup", type=int, default=2, help="requests sent (and not counted) first")
    a = p.parse_args(argv)
    images, calib = load_sample(a.sample)
    body, ctype = build_multipart(images, calib)
    if a.warmup:
        closed_loop(a.url, body, ctype, 1, a.warmup, 120.0)
    if a.mode == "closed":
        res = closed_loop(a.url, body, ctype, a.concurrency, a.requests, a.duration)
    else:
        res = open_loop(a.url, body, ctype, a.rate, a.duration)
    json.dump(res, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
