"""`scalablemap bench soak`: many mixed valid, large and malformed requests against a served model; does the
server's memory or its open file descriptors grow?

    scalablemap bench soak [--requests 1000] [--warmup 100] [--concurrency 4] [--workdir DIR] [--json F]
                           [--server-arg ARG ...]

A `scalablemap serve` subprocess (the embedded nano checkpoint, CPU, default limits unless --server-arg says
otherwise) is driven from this process over real sockets by `--concurrency` threads. Each request is drawn from a
fixed, seeded mix (`KINDS`): valid predictions (six 800x450 JPEGs), large valid ones (six PNGs at the full-size
decode cap, padded to about 48 MiB), and malformed ones (garbage bodies, a wrong Content-Type, missing parts,
invalid calibration JSON, 1x1 images, truncated multipart, too many parts, a declared body over the limit, a
PNG over the decode cap, bad query and header values, an unknown route, a client that hangs up mid-body, a
broken request line). After `--warmup` requests the server's VmRSS and open descriptors (/proc/PID/fd) are read;
after the rest and two idle seconds, again. Reported: RSS growth after warm-up (goal: under 50 MB), VmHWM, the
descriptors before and after, answers by kind and status, any 5xx other than 503/504, wall time, and the machine.
Every coordinate the server answers is in the nuScenes ego frame (x forward, y left, metres).

This is a benchmark, not a test: run it under `nice` with its output in a log; the figures belong in
docs/benchmarks.md with the machine named.
"""

from __future__ import annotations

import io
import json
import os
import random
import socket
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path

import httpx
import numpy as np
import orjson
from PIL import Image

from scalablemap.bench.serve_bench import Server
from scalablemap.bench.stats import machine_info
from scalablemap.geometry import CAMERA_ORDER, nuscenes_rig
from scalablemap.service.testing import synthetic_request

MiB = 1024 * 1024
GOAL_GROWTH_MB = 50.0

# kind -> weight in the mix: about a fifth valid predictions (each costs a forward pass; on a busy 2-core
# machine they dominate the run), a few large ones, the rest malformed
KINDS = {
    "valid": 18,
    "valid_png_answer": 3,
    "large_valid": 2,
    "garbage_body": 6,
    "wrong_content_type": 6,
    "missing_parts": 6,
    "bad_calibration_json": 6,
    "calibration_out_of_bounds": 6,
    "tiny_images": 5,
    "truncated_multipart": 5,
    "too_many_parts": 5,
    "declared_too_large": 5,
    "png_over_decode_cap": 3,
    "bad_query": 5,
    "bad_timeout_header": 5,
    "unknown_route": 5,
    "hang_up_mid_body": 5,
    "broken_request_line": 4,
}


def add_parser(sub) -> None:
    p = sub.add_parser("soak", help="mixed valid, large and malformed requests: RSS growth and open descriptors")
    p.add_argument("--requests", type=int, default=1000, help="requests after warm-up plus warm-up (>= 1000)")
    p.add_argument("--warmup", type=int, default=100, help="requests before the first memory reading")
    p.add_argument("--concurrency", type=int, default=4)
    p.add_argument("--seed", type=int, default=15)
    p.add_argument("--workdir", help="where the server log goes (default: a fresh folder under /tmp)")
    p.add_argument("--server-arg", action="append", default=[], help="extra argument for `scalablemap serve`")
    p.add_argument("--json", help="write the results here")
    p.add_argument(
        "--trim-forward",
        action="store_true",
        help="instead: the nano forward pass in this process with and without a malloc_trim(0) before it "
        "(the cost the service's trimming may add to one forward), interleaved rounds",
    )
    p.add_argument("--rounds", type=int, default=15, help="--trim-forward: interleaved rounds")


def _png(w: int, h: int) -> bytes:
    arr = np.zeros((h, w, 3), np.uint8)
    arr[h // 2 :] = 90
    arr[:, :, 2] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _calibration(size: tuple[int, int], sample_id: str) -> bytes:
    rig = nuscenes_rig()
    rw, rh = rig["image_size"]
    cams = {}
    for cam, c in rig["cameras"].items():
        K = np.asarray(c["intrinsics"], dtype=np.float64).copy()
        K[0] *= size[0] / rw
        K[1] *= size[1] / rh
        cams[cam] = {"intrinsics": K.tolist(), "sensor2ego": c["sensor2ego"]}
    return orjson.dumps({"cameras": cams, "sample_id": sample_id})


def _multipart(parts: list[tuple[str, bytes]], boundary: str = "soak0boundary0123") -> tuple[bytes, str]:
    out = bytearray()
    for name, data in parts:
        out += f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{name}"\r\n\r\n'.encode()
        out += data + b"\r\n"
    out += f"--{boundary}--\r\n".encode()
    return bytes(out), f"multipart/form-data; boundary={boundary}"


class Payloads:
    """The bodies of each kind, built once."""

    def __init__(self, cap_size: tuple[int, int]):
        images, calib = synthetic_request(size=(800, 450), sample_id="soak")
        self.valid = _multipart([*images.items(), ("calibration", calib)])
        big_png = _png(*cap_size)
        pad = 8 * MiB - len(big_png)
        padded = big_png + os.urandom(max(0, pad))  # bytes after IEND are ignored by decoders
        self.large = _multipart([*((c, padded) for c in CAMERA_ORDER), ("calibration", _calibration(cap_size, "big"))])
        over = _png(cap_size[0] + 64, cap_size[1] + 64)
        self.over_cap = _multipart(
            [
                *((c, over) for c in CAMERA_ORDER),
                ("calibration", _calibration((cap_size[0] + 64, cap_size[1] + 64), "o")),
            ]
        )
        self.missing = _multipart([(c, images[c]) for c in CAMERA_ORDER[:3]] + [("calibration", calib)])
        self.bad_json = _multipart([*images.items(), ("calibration", b'{"cameras": {')])
        far = orjson.loads(calib)
        far["cameras"]["CAM_FRONT"]["sensor2ego"]["translation"] = [1e300, 0.0, 1.5]
        far["cameras"]["CAM_BACK"]["intrinsics"][0][0] = 1e-4
        self.out_of_bounds = _multipart([*images.items(), ("calibration", orjson.dumps(far))])
        tiny = _png(1, 1)
        self.tiny = _multipart([*((c, tiny) for c in CAMERA_ORDER), ("calibration", calib)])
        body, ctype = self.valid
        self.truncated = (body[: len(body) // 2], ctype)
        self.many_parts = _multipart([(f"extra{i}", b"") for i in range(200)])


def _raw(port: int, payload: bytes, read: bool = True, timeout: float = 30.0) -> int:
    """Send raw bytes; the status of the answer (-1: none)."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        try:
            s.sendall(payload)
        except OSError:
            pass
        if not read:
            return -1
        raw = b""
        try:
            while b"\r\n" not in raw:
                chunk = s.recv(4096)
                if not chunk:
                    break
                raw += chunk
        except OSError:
            pass
    try:
        return int(raw.split(b" ", 2)[1])
    except (IndexError, ValueError):
        return -1


def _one(kind: str, client: httpx.Client, url: str, port: int, p: Payloads) -> int:
    predict = url + "/v1/predict"

    def post(payload, params=None, headers=None):
        body, ctype = payload
        h = {"content-type": ctype, **(headers or {})}
        return client.post(predict, content=body, headers=h, params=params).status_code

    if kind == "valid":
        return post(p.valid, params={"timing": "false"})
    if kind == "valid_png_answer":
        return post(p.valid, headers={"accept": "image/png"})
    if kind == "large_valid":
        return post(p.large)
    if kind == "garbage_body":
        return post((os.urandom(4096), "multipart/form-data; boundary=xyz"))
    if kind == "wrong_content_type":
        return post((b'{"cameras": {}}', "application/json"))
    if kind == "missing_parts":
        return post(p.missing)
    if kind == "bad_calibration_json":
        return post(p.bad_json)
    if kind == "calibration_out_of_bounds":
        return post(p.out_of_bounds)
    if kind == "tiny_images":
        return post(p.tiny)
    if kind == "truncated_multipart":
        return post(p.truncated)
    if kind == "too_many_parts":
        return post(p.many_parts)
    if kind == "png_over_decode_cap":
        return post(p.over_cap)
    if kind == "bad_query":
        return post(p.valid, params={"score_threshold": "lots", "max_elements": "-3"})
    if kind == "bad_timeout_header":
        return post(p.valid, headers={"x-request-timeout-ms": "NaN"})
    if kind == "unknown_route":
        return client.get(url + "/v1/nothing-here").status_code
    body, ctype = p.valid
    if kind == "declared_too_large":
        head = f"POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Type: {ctype}\r\nContent-Length: {200 * MiB}\r\n\r\n"
        return _raw(port, head.encode() + body[:1000])
    if kind == "hang_up_mid_body":
        head = f"POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n\r\n"
        _raw(port, head.encode() + body[: len(body) // 3], read=False)
        return 499  # nobody reads the answer: the server counts it as 499
    if kind == "broken_request_line":
        return _raw(port, b"GET /\x00\x01 HTTP/9.9 nonsense\r\n\r\n")
    raise ValueError(kind)


def _status_field(pid: int, field: str) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"{field} not in /proc/{pid}/status")


def _fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def _drive(url: str, port: int, payloads: Payloads, kinds: list[str], concurrency: int) -> tuple[dict, list]:
    """Send `kinds` in order from `concurrency` threads; -> (kind -> Counter of statuses, errors)."""
    results: dict[str, Counter] = defaultdict(Counter)
    errors: list[str] = []
    lock = threading.Lock()
    it = iter(kinds)

    def worker():
        with httpx.Client(timeout=120) as client:
            while True:
                with lock:
                    kind = next(it, None)
                if kind is None:
                    return
                try:
                    status = _one(kind, client, url, port, payloads)
                except httpx.HTTPError as e:  # a connection the server closed early counts as its own outcome
                    status = f"transport:{type(e).__name__}"
                except Exception as e:  # recorded, the soak goes on
                    status = f"error:{type(e).__name__}"
                    with lock:
                        errors.append(f"{kind}: {e!r}")
                with lock:
                    results[kind][str(status)] += 1

    threads = [threading.Thread(target=worker) for _ in range(concurrency)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results, errors


def _merge(a: dict, b: dict) -> dict:
    out: dict[str, Counter] = defaultdict(Counter)
    for d in (a, b):
        for k, c in d.items():
            out[k].update(c)
    return {k: dict(v) for k, v in sorted(out.items())}


def trim_forward(rounds: int, log) -> dict:
    """Median latency of one nano forward (batch 1, CPU, embedded weights, after the allocator tuning), plain and
    right after `scalablemap._malloc.trim()` (the worst case of the service's trimming: a trim between every two
    forwards; it trims at most once a second), in interleaved rounds of 4 forwards each; ratio trimmed / plain."""
    import statistics

    from scalablemap._malloc import trim, tune_malloc
    from scalablemap.geometry import nuscenes_rig
    from scalablemap.model.inference import Predictor
    from scalablemap.schema import Calibration

    tuned = tune_malloc()
    pred = Predictor.load(preset="nano", device="cpu")
    pred.warmup(1)
    calib = Calibration.model_validate({"cameras": nuscenes_rig()["cameras"]})
    builder = pred.begin_prepare()
    for i, im in enumerate(pred.warmup_images()):
        builder.add(i, im, None)
    prepared = builder.finish(calib)
    plain, trimmed = [], []
    for r in range(rounds):
        for with_trim, out in ((False, plain), (True, trimmed)) if r % 2 == 0 else ((True, trimmed), (False, plain)):
            for _ in range(4):
                if with_trim:
                    trim()
                t0 = time.perf_counter()
                pred.run([prepared])
                out.append(time.perf_counter() - t0)
        log(f"round {r + 1}/{rounds}")
    res = {
        "machine": machine_info(),
        "malloc_tuning": tuned,
        "forwards_each": len(plain),
        "plain_ms_median": round(statistics.median(plain) * 1e3, 2),
        "after_trim_ms_median": round(statistics.median(trimmed) * 1e3, 2),
    }
    res["ratio_after_trim_over_plain"] = round(res["after_trim_ms_median"] / res["plain_ms_median"], 3)
    print(json.dumps(res, indent=2))
    return res


def _cap_payloads(info: dict) -> Payloads:
    """The payloads, their over-cap images at the model's aspect ratio and the full-size decode cap."""
    h, w = info["input_size"]["height"], info["input_size"]["width"]
    cap = info["service"]["max_decode_pixels"]
    side = int((cap * w / h) ** 0.5)  # an image of the model's aspect ratio at the full-size decode cap
    return Payloads((side, cap // side))


def _soak(server, args, kinds: list, log) -> dict:
    """The warm-up and the soak against a ready server: the answers by kind, and RSS / descriptors at each stage."""
    pid = server.proc.pid
    info = httpx.get(server.url + "/v1/model").json()
    payloads = _cap_payloads(info)
    m = {"svc": info["service"], "rss_ready": _status_field(pid, "VmRSS"), "fds_ready": _fds(pid)}
    m["t0"] = time.monotonic()
    warm, errs1 = _drive(server.url, server.port, payloads, kinds[: args.warmup], args.concurrency)
    time.sleep(2.0)
    m["rss_warm"], m["fds_warm"] = _status_field(pid, "VmRSS"), _fds(pid)
    log(f"warm: RSS {m['rss_warm'] / MiB:.1f} MiB, {m['fds_warm']} fds; soaking...")
    m["t1"] = time.monotonic()
    rest, errs2 = _drive(server.url, server.port, payloads, kinds[args.warmup :], args.concurrency)
    m["t2"] = time.monotonic()
    time.sleep(2.0)
    m["rss_end"], m["fds_end"], m["hwm"] = _status_field(pid, "VmRSS"), _fds(pid), _status_field(pid, "VmHWM")
    m["still_ok"] = httpx.post(
        server.url + "/v1/predict", content=payloads.valid[0], headers={"content-type": payloads.valid[1]}
    ).status_code
    m["by_kind"], m["client_errors"] = _merge(warm, rest), (errs1 + errs2)[:20]
    return m


def run(args, log) -> dict:
    if getattr(args, "trim_forward", False):
        return trim_forward(args.rounds, log)
    if args.requests < 1000:
        raise SystemExit("bench soak: --requests must be at least 1000")
    workdir = Path(args.workdir or f"/tmp/scalablemap-soak-{os.getpid()}")
    workdir.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    names, weights = zip(*KINDS.items())
    kinds = rng.choices(names, weights=weights, k=args.requests)
    log(f"bench soak: {args.requests} requests ({args.warmup} warm-up), concurrency {args.concurrency}")
    with Server(["--device", "cpu", *args.server_arg], log_path=workdir / "server.log") as server:
        server.wait_ready()
        m = _soak(server, args, kinds, log)
    statuses = Counter()
    for c in m["by_kind"].values():
        statuses.update(c)
    growth_mb = (m["rss_end"] - m["rss_warm"]) / 1e6
    out = {
        "machine": machine_info(),
        "requests": args.requests,
        "warmup": args.warmup,
        "concurrency": args.concurrency,
        "seed": args.seed,
        "wall_s": round(m["t2"] - m["t0"], 1),
        "soak_s": round(m["t2"] - m["t1"], 1),
        "rss_ready_mb": round(m["rss_ready"] / 1e6, 1),
        "rss_after_warmup_mb": round(m["rss_warm"] / 1e6, 1),
        "rss_end_mb": round(m["rss_end"] / 1e6, 1),
        "rss_growth_after_warmup_mb": round(growth_mb, 1),
        "growth_goal_mb": GOAL_GROWTH_MB,
        "growth_within_goal": growth_mb < GOAL_GROWTH_MB,
        "vm_hwm_mb": round(m["hwm"] / 1e6, 1),
        "memory_bound_mb": round((m["svc"].get("memory_bound_bytes") or 0) / 1e6, 1),
        "fds_ready": m["fds_ready"],
        "fds_after_warmup": m["fds_warm"],
        "fds_end": m["fds_end"],
        "statuses": dict(sorted(statuses.items())),
        "server_errors_other_than_503_504": {
            s: n for s, n in statuses.items() if s.startswith("5") and s not in ("503", "504")
        },
        "valid_request_after_soak": m["still_ok"],
        "by_kind": m["by_kind"],
        "client_errors": m["client_errors"],
        "frame": "answers in the nuScenes ego frame (x forward, y left, metres)",
    }
    print(json.dumps({k: v for k, v in out.items() if k != "by_kind"}, indent=2))
    return out


__all__ = ["KINDS", "add_parser", "run"]
