"""A stand-in for the ScalableMap service speaking its wire format, stdlib only (no torch, no FastAPI).

For tests of code that calls the service (your labeling pipeline, the client's own tests): it validates a
`POST /v1/predict` like the service does (six JPEG/PNG image parts named by camera plus the `calibration` JSON part,
checked with `scalablemap.schema.Calibration`), and answers a deterministic fake map in the ego frame (x forward,
y left, metres): two dividers, two boundaries and a ped crossing whose positions depend on the sample id. The
answer is encoded by the service's encoder (`scalablemap.formats.geojson`) and errors are problem+json in the
service's shape, `errors: [{field, message}]` (`scalablemap.formats.problem`). `GET /healthz`, `/readyz`,
`/v1/model` answer as the service does.

    with StandInServer(delay=0.01) as srv:
        MapClient(srv.url).predict(images, calibration)

Run one in its own process: `python -m scalablemap.client.testing --port 8123 [--delay 0.05]`.
"""

from __future__ import annotations

import argparse
import email.parser
import email.policy
import hashlib
import io
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from PIL import Image
from pydantic import ValidationError

from scalablemap.formats import geojson as G
from scalablemap.formats.manifest import write_manifest_lines
from scalablemap.formats.problem import PROBLEM_MEDIA_TYPE, field_error, problem_document, pydantic_errors
from scalablemap.geometry import CAMERA_ORDER, CLASSES
from scalablemap.schema import Calibration

MODEL_INFO = {
    "name": "stand-in",
    "version": "0.0",
    "preset": "none",
    "checkpoint_sha256": "0" * 64,
    "config_sha256": "stand-in",
    "x_range": [-60.0, 60.0],
    "y_range": [-15.0, 15.0],
    "contract": G.ANSWER_CONTRACT,
}


def _fake_elements(sample_id: str | None) -> list[dict]:
    """The stand-in's deterministic elements for a sample id, best first (ego metres)."""
    h = int(hashlib.sha256((sample_id or "").encode()).hexdigest()[:8], 16)
    off = (h % 100) / 100.0  # 0 .. 0.99 m lateral offset
    xc = 8.0 + (h >> 8) % 20  # crossing 8..27 m ahead
    elems = [
        ("divider", 0.91, [[-50.0, 1.75 + off], [0.0, 1.75 + off], [50.0, 1.9 + off]], False),
        ("divider", 0.83, [[-50.0, -1.75 + off], [50.0, -1.6 + off]], False),
        ("boundary", 0.88, [[-55.0, 5.4], [-10.0, 5.3], [20.0, 5.8], [55.0, 7.0]], False),
        ("boundary", 0.79, [[-55.0, -5.3], [55.0, -5.3]], False),
        ("ped_crossing", 0.72, [[xc, -5.0], [xc, 5.0], [xc + 4.0, 5.0], [xc + 4.0, -5.0], [xc, -5.0]], True),
        ("divider", 0.12, [[30.0, -9.0], [45.0, -9.5]], False),
    ]
    return [  # one element per query (answer contract 2): its best category, every class's score beside
        {"category": cat, "score": score, "points": pts, "closed": closed, "query_id": q,
         "class_scores": {c: score if c == cat else round(score / 4, 6) for c in CLASSES}}
        for q, (cat, score, pts, closed) in enumerate(elems)
    ]  # fmt: skip


def fake_prediction(sample_id: str | None, score_threshold: float = 0.0, max_elements: int | None = None) -> dict:
    """The stand-in's deterministic answer for a sample id: the service's FeatureCollection (same profile, same
    encoder, `scalablemap.formats.geojson`) in ego metres."""
    elems = [e for e in _fake_elements(sample_id) if e["score"] >= score_threshold]
    if max_elements is not None:
        elems = elems[:max_elements]
    return G.feature_collection(elems, model_info=dict(MODEL_INFO), sample_id=sample_id)


def _parse_multipart(content_type: str, body: bytes) -> dict[str, tuple[str | None, bytes]]:
    msg = email.parser.BytesParser(policy=email.policy.HTTP).parsebytes(
        b"Content-Type: " + content_type.encode("latin-1") + b"\r\n\r\n" + body
    )
    if not msg.is_multipart():
        raise ValueError("body is not multipart/form-data")
    parts: dict[str, tuple[str | None, bytes]] = {}
    for part in msg.iter_parts():
        name = part.get_param("name", header="content-disposition")
        if not name:
            raise ValueError("a part has no name")
        if name in parts:
            raise ValueError(f"duplicate part {name!r}")
        parts[name] = (part.get_filename(), part.get_payload(decode=True) or b"")
    return parts


class _Handler(BaseHTTPRequestHandler):
    server: _HTTPServer
    protocol_version = "HTTP/1.1"

    def log_message(self, *args) -> None:  # quiet
        pass

    def _send(self, status: int, doc: dict, *, ctype: str = "application/json", headers: dict | None = None):
        body = json.dumps(doc).encode()
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        rid = self.headers.get("X-Request-Id")
        if rid:
            self.send_header("X-Request-Id", rid)
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _problem(self, status: int, slug: str, detail: str, errors=None, headers=None):
        """A problem+json answer in the service's shape (`scalablemap.formats.problem`)."""
        doc = problem_document(
            status, slug, detail, urlsplit(self.path).path, errors, request_id=self.headers.get("X-Request-Id")
        )
        self._send(status, doc, ctype=PROBLEM_MEDIA_TYPE, headers=headers)

    def do_GET(self) -> None:
        st = self.server.state
        st.record(self)
        path = urlsplit(self.path).path
        if path == "/healthz":
            self._send(200, {"status": "ok"})
        elif path == "/readyz":
            if st.ready:
                self._send(200, {"status": "ready"})
            else:
                self._problem(
                    503, "not-ready", "the model is not ready: model not loaded", headers={"Retry-After": "1"}
                )
        elif path == "/v1/model":
            self._send(200, dict(MODEL_INFO))
        else:
            self._problem(404, "not-found", f"no route {path}")

    def _refused_head(self, st, url) -> bool:
        """Answer (and True) when the route, the key, an injected failure or the media type refuses the request."""
        if url.path != "/v1/predict":
            self._problem(404, "not-found", f"no route {url.path}")
        elif st.api_key is not None and self.headers.get("Authorization") != f"Bearer {st.api_key}":
            self._problem(
                401,
                "unauthorized",
                "a valid API key is required (Authorization: Bearer <key>)",
                [field_error("header.Authorization", "missing or invalid bearer token")],
                headers={"WWW-Authenticate": 'Bearer realm="scalablemap"'},
            )
        elif (forced := st.next_forced_status()) is not None:
            self._problem(forced, "injected", "injected failure", headers={"Retry-After": "0.01"})
        elif not self.headers.get("Content-Type", "").startswith("multipart/form-data"):
            self._problem(
                415,
                "unsupported-media-type",
                "Content-Type must be multipart/form-data",
                [field_error("header.Content-Type", "expected multipart/form-data")],
            )
        else:
            return False
        return True

    def _refused_parts(self, parts: dict) -> bool:
        """Answer (and True) unless the parts are the six decodable images and the calibration."""
        errors = [field_error(c, "missing image part") for c in CAMERA_ORDER if c not in parts]
        if "calibration" not in parts:
            errors.append(field_error("calibration", "missing calibration part (JSON)"))
        errors += [
            field_error(n, f"unknown part; expected {', '.join(CAMERA_ORDER)} and calibration")
            for n in sorted(set(parts) - set(CAMERA_ORDER) - {"calibration"})
        ]
        if errors:
            msg = "the request's parts are not exactly the six cameras and the calibration"
            self._problem(422, "invalid-parts", msg, errors)
            return True
        for cam in CAMERA_ORDER:
            data = parts[cam][1]
            if not (data[:3] == b"\xff\xd8\xff" or data[:8] == b"\x89PNG\r\n\x1a\n"):
                errors.append(field_error(cam, "not a JPEG or PNG image"))
                continue
            try:
                with Image.open(io.BytesIO(data)) as im:
                    im.load()
            except (OSError, ValueError) as e:
                errors.append(field_error(cam, f"corrupt or unsupported image data: {e}"))
        if errors:
            self._problem(422, "invalid-image", f"{errors[0]['field']} could not be decoded", errors)
        return bool(errors)

    def do_POST(self) -> None:
        st = self.server.state
        st.record(self)
        url = urlsplit(self.path)
        length = int(self.headers.get("Content-Length") or 0)
        body = self.rfile.read(length)
        if self._refused_head(st, url):
            return None
        try:
            parts = _parse_multipart(self.headers.get("Content-Type", ""), body)
        except ValueError as e:
            return self._problem(
                400, "malformed-multipart", f"malformed multipart body: {e}", [field_error("body", str(e))]
            )
        if self._refused_parts(parts):
            return None
        try:
            calib = Calibration.model_validate_json(parts["calibration"][1])
        except ValidationError as e:
            errs = pydantic_errors(e.errors(include_url=False, include_input=False), prefix="calibration")
            return self._problem(
                422,
                "invalid-calibration",
                "calibration failed validation: " + "; ".join(f"{x['field']}: {x['message']}" for x in errs[:5]),
                errs,
            )
        q = parse_qs(url.query)
        thr = float(q.get("score_threshold", ["0"])[0])
        mx = int(q["max_elements"][0]) if "max_elements" in q else None
        t0 = time.perf_counter()
        if st.delay:
            time.sleep(st.delay)
        doc = fake_prediction(calib.sample_id, thr, mx)
        ms = (time.perf_counter() - t0) * 1000
        st.count_prediction()
        self._send(200, doc, headers={"Server-Timing": f"infer;dur={ms:.3f}, total;dur={ms + 0.1:.3f}"})


class _State:
    def __init__(self, delay: float, api_key: str | None, ready: bool):
        self.delay = delay
        self.api_key = api_key
        self.ready = ready
        self.forced: list[int] = []
        self.requests: list[dict] = []
        self.predictions = 0
        self._lock = threading.Lock()

    def record(self, handler: BaseHTTPRequestHandler) -> None:
        with self._lock:
            self.requests.append(
                {
                    "method": handler.command,
                    "path": handler.path,
                    "headers": {k.lower(): v for k, v in handler.headers.items()},
                }
            )

    def next_forced_status(self) -> int | None:
        with self._lock:
            return self.forced.pop(0) if self.forced else None

    def count_prediction(self) -> None:
        with self._lock:
            self.predictions += 1


class _HTTPServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    state: _State

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self._socks: set = set()
        self._socks_lock = threading.Lock()

    def process_request(self, request, client_address):
        with self._socks_lock:
            self._socks.add(request)
        super().process_request(request, client_address)

    def shutdown_request(self, request):
        with self._socks_lock:
            self._socks.discard(request)
        super().shutdown_request(request)

    def handle_error(self, request, client_address) -> None:  # a reset connection is expected here
        pass

    def kill_connections(self) -> None:
        """Reset every open connection (in-flight and idle keep-alive), as a crashed server would."""
        import socket

        with self._socks_lock:
            socks = list(self._socks)
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


class StandInServer:
    """A stand-in service on 127.0.0.1 in a background thread. `fail_next(503, 503)` injects statuses;
    `.requests` records what arrived; `stop()` closes the socket (connections are then refused)."""

    def __init__(self, port: int = 0, *, delay: float = 0.0, api_key: str | None = None, ready: bool = True):
        self._httpd = _HTTPServer(("127.0.0.1", port), _Handler)
        self._httpd.state = _State(delay, api_key, ready)
        self._thread: threading.Thread | None = None

    @property
    def state(self) -> _State:
        return self._httpd.state

    @property
    def url(self) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}"

    @property
    def requests(self) -> list[dict]:
        return self.state.requests

    def fail_next(self, *statuses: int) -> None:
        with self.state._lock:
            self.state.forced.extend(statuses)

    def start(self) -> StandInServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop like a crashed server: close the listening socket and reset every open connection."""
        self._httpd.shutdown()
        self._httpd.server_close()
        self._httpd.kill_connections()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> StandInServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def write_synthetic_manifest(
    folder,
    n: int,
    *,
    image_size: tuple[int, int] = (64, 36),
    ids=None,
    with_vectors: bool = True,
    ego_pose: dict | None = None,
) -> Path:
    """A small dataset folder for tests: `manifest.jsonl` with `n` samples (ids `ids` or sample-0000, ...) that
    share six tiny JPEGs under `images/`, the nuScenes n015 rig rescaled to `image_size`, (optionally) GT
    vectors near the stand-in's answer and the same `ego_pose` ({"translation", "rotation"}, ego -> global).
    Returns the manifest path."""
    import numpy as np
    from PIL import Image

    from scalablemap.geometry import nuscenes_rig

    root = Path(folder)
    (root / "images").mkdir(parents=True, exist_ok=True)
    rig = nuscenes_rig()
    W, H = image_size
    s = W / rig["image_size"][0], H / rig["image_size"][1]
    rows = np.linspace(60, 200, H, dtype=np.uint8)[:, None, None]
    cams = {}
    images = {}
    for k, cam in enumerate(CAMERA_ORDER):
        arr = np.broadcast_to(rows, (H, W, 3)).copy()
        arr[..., k % 3] = 40 * k
        Image.fromarray(arr).save(root / "images" / f"{cam}.jpg", quality=90)
        images[cam] = f"images/{cam}.jpg"
        K = rig["cameras"][cam]["intrinsics"]
        K = [[K[0][0] * s[0], 0.0, K[0][2] * s[0]], [0.0, K[1][1] * s[1], K[1][2] * s[1]], [0.0, 0.0, 1.0]]
        cams[cam] = {"intrinsics": K, "sensor2ego": rig["cameras"][cam]["sensor2ego"]}
    ids = list(ids) if ids is not None else [f"sample-{i:04d}" for i in range(n)]

    def lines():
        for sid in ids[:n]:
            line = {"sample_id": sid, "images": images, "cameras": cams}
            if ego_pose is not None:
                line["ego_pose"] = ego_pose
            if with_vectors:
                line["vectors"] = [
                    {
                        "category": e["category"],
                        "points": [[x + 0.3, y - 0.2] for x, y in e["points"]],
                        "closed": e["closed"],
                    }
                    for e in _fake_elements(sid)[:5]
                ]
            yield line

    path = root / "manifest.jsonl"
    with path.open("w", encoding="utf-8") as f:
        write_manifest_lines(f, lines())
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="stand-in ScalableMap service (fake predictions, same wire format)")
    p.add_argument("--port", type=int, default=8123)
    p.add_argument("--delay", type=float, default=0.0, help="seconds per prediction")
    p.add_argument("--api-key", default=None)
    a = p.parse_args(argv)
    srv = StandInServer(a.port, delay=a.delay, api_key=a.api_key)
    print(f"stand-in ScalableMap service on {srv.url}", flush=True)
    try:
        srv._httpd.serve_forever(poll_interval=0.05)
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
