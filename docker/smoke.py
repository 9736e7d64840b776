"""HTTP checks of the container smoke test (docker/smoke.sh) and the images' build-time serving check.

Python standard library only, so it runs on any host with python3 and inside the images' builder stage.

    python3 docker/smoke.py selfcheck                       # builder stage: run `scalablemap serve`, predict, SIGTERM
    python3 docker/smoke.py predict --url U --sample DIR    # one prediction of a synthetic sample
    python3 docker/smoke.py drain   --url U --sample DIR --container NAME --grace S
    python3 docker/smoke.py spread  --url U --sample DIR --containers ID,ID,... --requests N

A sample folder is the output of `scalablemap synth` (manifest.jsonl + samples/<CAMERA>/<id>.jpg); its first
manifest line is posted as six image parts plus the `calibration` JSON part (docs/service.md). Every command
prints one JSON line of findings and exits non-zero when a check fails. Every wait is bounded.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
from pathlib import Path

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


class CheckFailed(RuntimeError):
    pass


def check(cond, message: str) -> None:
    if not cond:
        raise CheckFailed(message)


# ---------------------------------------------------------------- HTTP


def multipart(parts: list[tuple[str, str | None, str, bytes]]) -> tuple[bytes, str]:
    """(name, filename or None, content type, bytes) parts -> (body, Content-Type header value)."""
    boundary = "smoke-" + "".join(random.choice("0123456789abcdef") for _ in range(24))
    chunks = []
    for name, filename, ctype, data in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        chunks.append(f"--{boundary}\r\nContent-Disposition: {disp}\r\nContent-Type: {ctype}\r\n\r\n".encode())
        chunks.append(data)
        chunks.append(b"\r\n")
    chunks.append(f"--{boundary}--\r\n".encode())
    return b"".join(chunks), f"multipart/form-data; boundary={boundary}"


def request(
    url: str, method: str = "GET", body: bytes | None = None, headers: dict | None = None, timeout: float = 120.0
) -> tuple[int, dict, bytes]:
    """One request on a fresh connection -> (status, lower-cased headers, body). Raises OSError (refused,
    reset, timeout) and http.client.HTTPException."""
    u = urllib.parse.urlsplit(url)
    check(u.hostname == "127.0.0.1", f"smoke traffic goes to 127.0.0.1 only, not {u.hostname}")
    conn = http.client.HTTPConnection(u.hostname, u.port or 80, timeout=timeout)
    try:
        conn.request(
            method, (u.path or "/") + (f"?{u.query}" if u.query else ""), body=body, headers=dict(headers or {})
        )
        resp = conn.getresponse()
        return resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()
    finally:
        conn.close()


def wait_ready(url: str, limit_s: float, proc: subprocess.Popen | None = None) -> float:
    """Poll GET /readyz until 200 (bounded); returns the seconds waited."""
    t0 = time.monotonic()
    last = "no answer"
    while time.monotonic() - t0 < limit_s:
        if proc is not None and proc.poll() is not None:
            raise CheckFailed(f"the server exited with code {proc.returncode} before it was ready")
        try:
            status, _, body = request(url + "/readyz", timeout=5)
            if status == 200:
                return time.monotonic() - t0
            last = f"{status} {body[:200]!r}"
        except (OSError, http.client.HTTPException) as e:
            last = repr(e)
        time.sleep(0.5)
    raise CheckFailed(f"{url}/readyz not 200 after {limit_s:.0f} s (last: {last})")


# ---------------------------------------------------------------- samples and predictions


def load_sample(sample_dir: Path) -> tuple[list[tuple[str, str | None, str, bytes]], str]:
    """The first manifest line as multipart parts (six cameras + calibration) and its sample id."""
    manifest = sample_dir / "manifest.jsonl"
    line = next(ln for ln in manifest.read_text(encoding="utf-8").splitlines() if ln.strip())
    doc = json.loads(line)
    parts = []
    for cam in CAMERAS:
        path = Path(doc["images"][cam])
        path = path if path.is_absolute() else sample_dir / path
        parts.append((cam, path.name, "image/jpeg", path.read_bytes()))
    calib = {"cameras": doc["cameras"], "sample_id": doc["sample_id"]}
    if doc.get("ego_pose"):
        calib["ego_pose"] = doc["ego_pose"]
    parts.append(("calibration", "calibration.json", "application/json", json.dumps(calib).encode()))
    return parts, doc["sample_id"]


def predict(
    url: str, parts, request_id: str, accept: str = "application/json", timeout: float = 120.0
) -> tuple[int, dict, bytes]:
    body, ctype = multipart(parts)
    return request(
        url + "/v1/predict",
        "POST",
        body,
        {"Content-Type": ctype, "X-Request-Id": request_id, "Accept": accept},
        timeout=timeout,
    )


def check_collection(status: int, headers: dict, body: bytes, sample_id: str | None, request_id: str) -> dict:
    check(status == 200, f"/v1/predict answered {status}: {body[:300]!r}")
    check(headers.get("x-request-id") == request_id, f"X-Request-Id not echoed: {headers.get('x-request-id')!r}")
    doc = json.loads(body)
    check(doc.get("type") == "FeatureCollection", f"not a FeatureCollection: {str(doc)[:300]}")
    check(isinstance(doc.get("features"), list), "no features list")
    for f in doc["features"]:
        check(f.get("type") == "Feature" and f.get("geometry", {}).get("coordinates"), f"bad feature {f}")
    if sample_id is not None:
        check(doc.get("sample_id") == sample_id, f"sample_id not echoed: {doc.get('sample_id')!r}")
    return doc


# ---------------------------------------------------------------- commands


def cmd_predict(a) -> dict:
    parts, sid = load_sample(a.sample)
    waited = wait_ready(a.url, a.ready_timeout)
    rid = f"smoke-predict-{os.getpid()}"
    t0 = time.monotonic()
    doc = check_collection(*predict(a.url, parts, rid), sid, rid)
    ms = (time.monotonic() - t0) * 1000
    check(
        len(doc["features"]) >= a.min_features, f"{len(doc['features'])} features, expected at least {a.min_features}"
    )
    check(doc["model"]["weights"] == "checkpoint", f"the image serves {doc['model']['weights']} weights")
    cats = sorted({f["properties"]["category"] for f in doc["features"]})
    return {
        "check": "predict",
        "ok": True,
        "ready_wait_s": round(waited, 1),
        "features": len(doc["features"]),
        "categories": cats,
        "latency_ms": round(ms, 1),
        "model": doc["model"],
    }


def _metric(url: str, name: str) -> float | None:
    try:
        status, _, body = request(url + "/metrics", timeout=5)
    except (OSError, http.client.HTTPException):
        return None
    for line in body.decode().splitlines():
        if line.startswith((name + " ", name + "{")):
            return float(line.rsplit(" ", 1)[1])
    return None


def cmd_drain(a) -> dict:
    """Load (concurrent predictions), then `docker stop` (SIGTERM): every request sent before the signal is
    answered 200, later ones 200 or a clean refusal (503 draining / connection refused), the container exits 0
    within the grace period and logs the end of its drain."""
    parts, sid = load_sample(a.sample)
    wait_ready(a.url, a.ready_timeout)
    results: list[tuple[float, float, str]] = []  # (start, end, outcome)
    lock = threading.Lock()
    stop = threading.Event()
    t_term = [float("inf")]

    def worker(k: int) -> None:
        n = 0
        while not stop.is_set() and n < 10_000:
            n += 1
            rid = f"smoke-drain-{k}-{n}"
            t0 = time.monotonic()
            try:
                status, headers, body = predict(a.url, parts, rid, timeout=a.grace + 30)
                outcome = "200" if status == 200 else str(status)
                if status == 200:
                    check_collection(status, headers, body, sid, rid)
            except (OSError, http.client.HTTPException) as e:
                outcome = type(e).__name__
            except CheckFailed as e:
                outcome = f"bad:{e}"
            t1 = time.monotonic()
            with lock:
                results.append((t0, t1, outcome))
            if outcome != "200" and t0 >= t_term[0]:
                return  # the server refuses now: this worker is done
            if outcome != "200":
                time.sleep(0.05)

    threads = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(a.concurrency)]
    for t in threads:
        t.start()
    t_load = time.monotonic()
    inflight = 0.0
    while time.monotonic() - t_load < 120:  # warm load: some answers done and requests in flight
        with lock:
            done = sum(1 for r in results if r[2] == "200")
        inflight = _metric(a.url, "scalablemap_inflight_requests") or 0.0
        if done >= a.concurrency and inflight >= 1:
            break
        time.sleep(0.05)
    check(inflight >= 1, "no request in flight before SIGTERM: the load did not start")
    t_term[0] = time.monotonic()
    stop_res = subprocess.run(
        ["docker", "stop", "-t", str(int(a.grace)), a.container], capture_output=True, text=True, timeout=a.grace + 60
    )
    stop_s = time.monotonic() - t_term[0]
    check(stop_res.returncode == 0, f"docker stop failed: {stop_res.stderr.strip()}")
    stop.set()
    for t in threads:
        t.join(timeout=a.grace + 60)
    state = json.loads(
        subprocess.run(
            ["docker", "inspect", "-f", "{{json .State}}", a.container],
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        ).stdout
    )
    logs = subprocess.run(["docker", "logs", a.container], capture_output=True, text=True, timeout=60)
    log_text = logs.stdout + logs.stderr
    before = [r for r in results if r[0] < t_term[0]]
    after = [r for r in results if r[0] >= t_term[0]]
    in_flight_at_term = [r for r in before if r[1] > t_term[0]]
    bad_before = [r[2] for r in before if r[2] != "200"]
    # after the admission window: 503 draining (with Connection: close; a client still sending its body then
    # sees the socket closed: BrokenPipe / reset), or the listener is gone (refused)
    clean_refusals = {
        "503",
        "ConnectionRefusedError",
        "ConnectionResetError",
        "BrokenPipeError",
        "ConnectionAbortedError",
        "RemoteDisconnected",
        "BadStatusLine",
        "IncompleteRead",
    }
    bad_after = [r[2] for r in after if r[2] != "200" and r[2] not in clean_refusals]
    report = {
        "check": "drain",
        "concurrency": a.concurrency,
        "inflight_metric_at_sigterm": inflight,
        "sent_before_sigterm": len(before),
        "answered_200_before": sum(r[2] == "200" for r in before),
        "unfinished_at_sigterm": len(in_flight_at_term),
        "unfinished_at_sigterm_answered_200": sum(r[2] == "200" for r in in_flight_at_term),
        "sent_after_sigterm": len(after),
        "answered_200_after": sum(r[2] == "200" for r in after),
        "refused_after": sorted({r[2] for r in after if r[2] != "200"}),
        "stop_s": round(stop_s, 2),
        "grace_s": a.grace,
        "exit_code": state.get("ExitCode"),
        "oom_killed": state.get("OOMKilled"),
        "drain_logged": "drain finished" in log_text,
    }
    check(not bad_before, f"requests sent before SIGTERM failed: {sorted(set(bad_before))} ({report})")
    check(in_flight_at_term, f"no request was unfinished at SIGTERM, the drain was not under load ({report})")
    check(not bad_after, f"unexpected answers after SIGTERM: {sorted(set(bad_after))} ({report})")
    check(state.get("ExitCode") == 0 and not state.get("OOMKilled"), f"container exit {report}")
    check(stop_s < a.grace, f"docker stop took {stop_s:.1f} s, not within the {a.grace} s grace period")
    check(report["drain_logged"], "no 'drain finished' line in the container log")
    report["ok"] = True
    return report


def cmd_spread(a) -> dict:
    """N predictions through the load balancer; each one's X-Request-Id must appear, answered 200, in the
    access log of exactly one replica, and more than one replica must have answered."""
    parts, sid = load_sample(a.sample)
    wait_ready(a.url, a.ready_timeout)
    tag = f"smoke-lb-{os.getpid()}-{random.randrange(1 << 30):x}"
    ids = [f"{tag}-{i}" for i in range(a.requests)]
    errors: list[str] = []
    lock = threading.Lock()
    todo = list(ids)

    def worker() -> None:
        while True:
            with lock:
                if not todo:
                    return
                rid = todo.pop()
            try:
                check_collection(*predict(a.url, parts, rid), sid, rid)
            except (CheckFailed, OSError, http.client.HTTPException) as e:
                with lock:
                    errors.append(f"{rid}: {e!r}")

    threads = [threading.Thread(target=worker, daemon=True) for _ in range(a.concurrency)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    check(not errors, f"{len(errors)} predictions through the load balancer failed: {errors[:3]}")
    answered: dict[str, int] = {}
    per_replica: dict[str, int] = {}
    for cid in a.containers.split(","):
        res = subprocess.run(["docker", "logs", cid], capture_output=True, text=True, timeout=60)
        n = 0
        for line in (res.stdout + res.stderr).splitlines():
            if tag not in line:
                continue
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if rec.get("path") == "/v1/predict" and rec.get("status") == 200 and rec.get("request_id") in ids:
                answered[rec["request_id"]] = answered.get(rec["request_id"], 0) + 1
                n += 1
        per_replica[cid[:12]] = n
    report = {
        "check": "spread",
        "requests": a.requests,
        "replicas": len(per_replica),
        "answered_per_replica": per_replica,
        "replicas_that_answered": sum(1 for n in per_replica.values() if n),
    }
    check(
        sorted(answered) == sorted(ids) and set(answered.values()) == {1},
        f"not every request was answered exactly once in the replicas' logs ({report})",
    )
    check(report["replicas_that_answered"] >= 2, f"only one replica answered ({report})")
    report["ok"] = True
    return report


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cmd_selfcheck(a) -> dict:
    """Build-time check: the installed `scalablemap serve` (CLI, uvicorn with the [serve] extra's parser and
    event loop, model load of the embedded checkpoint, warm-up) answers a real six-camera prediction (black
    JPEGs through the nuScenes rig) as JSON and as PNG, then drains and exits 0 on SIGTERM. Every module the
    serving path imports, lazily or not, is imported here: a missing dependency fails the build. CPU only."""
    import io

    from PIL import Image  # the base install's image library

    from scalablemap.geometry import nuscenes_rig

    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = dict(
        os.environ,
        SCALABLEMAP_DEVICE="cpu",
        SCALABLEMAP_HOST="127.0.0.1",
        SCALABLEMAP_PORT=str(port),
        SCALABLEMAP_DRAIN_DELAY_S="0",
        SCALABLEMAP_DRAIN_TIMEOUT_S="30",
        SCALABLEMAP_LOG_LEVEL="WARNING",
    )
    proc = subprocess.Popen(["scalablemap", "serve", "--http", "httptools"], env=env)
    try:
        wait_ready(url, a.ready_timeout, proc)
        status, _, body = request(url + "/v1/model")
        check(status == 200, f"/v1/model answered {status}")
        info = json.loads(body)
        check(info["weights"] == "checkpoint", "the image would serve an untrained model: no embedded checkpoint")
        rig = nuscenes_rig()
        w, h = rig["image_size"]
        buf = io.BytesIO()
        Image.new("RGB", (w, h)).save(buf, format="JPEG", quality=90)
        parts = [(cam, f"{cam}.jpg", "image/jpeg", buf.getvalue()) for cam in CAMERAS]
        calib = {"cameras": {cam: rig["cameras"][cam] for cam in CAMERAS}, "sample_id": "selfcheck"}
        parts.append(("calibration", None, "application/json", json.dumps(calib).encode()))
        doc = check_collection(*predict(url, parts, "selfcheck-json"), "selfcheck", "selfcheck-json")
        status, headers, png = predict(url, parts, "selfcheck-png", accept="image/png")
        check(status == 200 and png[:8] == b"\x89PNG\r\n\x1a\n", f"image/png answer {status} {png[:100]!r}")
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
        check(rc == 0, f"`scalablemap serve` exited {rc} on SIGTERM")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    return {
        "check": "selfcheck",
        "ok": True,
        "preset": info["preset"],
        "weights": info["weights"],
        "features": len(doc["features"]),
        "png_bytes": len(png),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="smoke.py", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("selfcheck", "predict", "drain", "spread"):
        s = sub.add_parser(name)
        s.add_argument("--ready-timeout", type=float, default=300.0, help="seconds to wait for /readyz 200")
        if name == "selfcheck":
            continue
        s.add_argument("--url", required=True, help="http://127.0.0.1:PORT")
        s.add_argument("--sample", required=True, type=Path, help="a `scalablemap synth` output folder")
        if name == "predict":
            s.add_argument("--min-features", type=int, default=1)
        if name == "drain":
            s.add_argument("--container", required=True)
            s.add_argument("--grace", type=float, default=40.0, help="docker stop -t (the grace period)")
            s.add_argument("--concurrency", type=int, default=6)
        if name == "spread":
            s.add_argument("--containers", required=True, help="comma-separated replica container ids")
            s.add_argument("--requests", type=int, default=24)
            s.add_argument("--concurrency", type=int, default=3)
    a = p.parse_args(argv)
    fn = {"selfcheck": cmd_selfcheck, "predict": cmd_predict, "drain": cmd_drain, "spread": cmd_spread}[a.cmd]
    try:
        report = fn(a)
    except CheckFailed as e:
        print(json.dumps({"check": a.cmd, "ok": False, "error": str(e)}), flush=True)
        return 1
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
