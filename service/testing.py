"""Test helpers for the service (also useful to benchmarks and other packages' tests).

- `FakePredictor`: the Predictor interface without torch; deterministic elements derived from the input,
  an optional per-batch delay, and a failure trigger (a sample_id starting with "fail").
- `synthetic_request()`: six JPEG/PNG images and a calibration JSON (the real nuScenes n015 rig).
- `ServerThread`: a real uvicorn server on 127.0.0.1 and a free port, in a background thread.
- `wait_ready(url, proc)`: until a `scalablemap serve` process answers /readyz with 200.
"""

from __future__ import annotations

import io
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import orjson
from PIL import Image

from scalablemap.geometry import CAMERA_ORDER, CLASSES, nuscenes_rig

from .protocol import CollectingBuilder


class FakePredictor:
    """The predictor protocol (`scalablemap.service.protocol.Predictor`) without torch, like
    scalablemap.model.inference.Predictor: no per-camera fast path (`begin_prepare` collects the images for
    `prepare`, which then runs in a decode thread) and nothing to warm the decode threads with."""

    inline_finish = False
    streams = 1
    model_card: dict | None = None  # fake weights carry no card; a test may set one (as /v1/model shows it)

    def __init__(self, cfg=None, delay_s: float = 0.0, batch_mode: str = "batched", warmup_s: float = 0.0):
        if cfg is None:
            from scalablemap.model.config import get_preset  # torch-free module

            cfg = get_preset("nano")
        self.cfg = cfg
        self.delay_s = delay_s
        self.batch_mode = batch_mode
        self.warmup_s = warmup_s
        self.batches: list[int] = []
        self.prepared_shapes: list = []
        self.lock = threading.Lock()

    def prepare(self, images, calibration, source_sizes=None):
        shapes = tuple(np.asarray(im).shape for im in images)
        checksum = int(sum(int(np.asarray(im)[::17, ::17].sum()) for im in images))
        return {
            "shapes": shapes,
            "source_sizes": tuple(source_sizes or ()),
            "checksum": checksum,
            "sample_id": calibration.sample_id,
        }

    def begin_prepare(self) -> CollectingBuilder:
        return CollectingBuilder(self)

    def run(self, prepared, score_threshold=None, max_elements=None):
        n = len(prepared)
        with self.lock:
            self.batches.append(n)
            self.prepared_shapes.extend(p["shapes"] for p in prepared)
        if any((p["sample_id"] or "").startswith("fail") for p in prepared):
            raise RuntimeError("fake backend failure")
        if self.delay_s:
            time.sleep(self.delay_s)
        thr = score_threshold if isinstance(score_threshold, list) else [score_threshold] * n
        cap = max_elements if isinstance(max_elements, list) else [max_elements] * n
        return [self._elements(p, t, c) for p, t, c in zip(prepared, thr, cap)]

    def _elements(self, p, thr, cap):
        rng = np.random.default_rng(p["checksum"] % (2**32))
        (x0, x1), (y0, y1) = self.cfg.x_range, self.cfg.y_range
        out = []
        for q in range(9):
            cat = CLASSES[q % 3]
            score = float(np.round(0.95 - 0.1 * q, 6))
            if cat == "ped_crossing":
                cx, cy = rng.uniform(x0 + 5, x1 - 5), rng.uniform(y0 + 3, y1 - 3)
                pts = np.array(
                    [[cx - 2, cy - 2], [cx + 2, cy - 2], [cx + 2, cy + 2], [cx - 2, cy + 2], [cx - 2, cy - 2]]
                )
                closed = True
            else:
                xs = np.linspace(x0 + 1, x1 - 1, 17)
                ys = np.full(17, rng.uniform(y0 + 1, y1 - 1))
                pts, closed = np.stack([xs, ys], 1), False
            class_scores = {c: score if c == cat else round(score / 4, 6) for c in CLASSES}  # one per query
            out.append(
                {
                    "category": cat,
                    "score": score,
                    "points": pts,
                    "closed": closed,
                    "query_id": q,
                    "class_scores": class_scores,
                }
            )
        t = self.cfg.score_threshold if thr is None else thr
        c = self.cfg.max_dets if cap is None else cap
        return [e for e in out if e["score"] > t][:c]

    def warmup(self, max_batch_size=1):
        if self.warmup_s:
            time.sleep(self.warmup_s)
        return (1,) if self.batch_mode == "sequential" else tuple(range(1, max_batch_size + 1))

    def warmup_images(self) -> None:
        return None

    def info(self):
        cfg = self.cfg
        return {
            "preset": cfg.name,
            "checkpoint_sha256": "fake" * 16,
            "weights": "fake",
            "device": "cpu",
            "batch_mode": self.batch_mode,
            "classes": list(cfg.classes),
            "camera_order": list(cfg.cameras),
            "x_range": list(cfg.x_range),
            "y_range": list(cfg.y_range),
            **cfg.input_description(),
            "vertex_schedule": list(cfg.effective_schedule),
            "model_card": self.model_card,
        }


def encode_image(arr: np.ndarray, fmt: str = "JPEG", quality: int = 90) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format=fmt, quality=quality) if fmt == "JPEG" else Image.fromarray(arr).save(
        buf, format=fmt
    )
    return buf.getvalue()


def synthetic_images(size=(1600, 900), seed: int = 0) -> dict[str, np.ndarray]:
    """Six smooth RGB test pictures (W, H) = size: a sky/road split with a few lane-like stripes."""
    w, h = size
    rng = np.random.default_rng(seed)
    out = {}
    for i, cam in enumerate(CAMERA_ORDER):
        img = np.empty((h, w, 3), np.uint8)
        img[: h // 2] = (135, 170, 215)
        img[h // 2 :] = (90, 90, 95)
        for _ in range(3):
            c = int(rng.integers(0, w - 10))
            img[h // 2 :, c : c + 6] = 230
        img[: 10 + 5 * i, :20] = (200, 30, 30)  # a per-camera mark
        out[cam] = img
    return out


def synthetic_request(
    size=(1600, 900),
    fmt: str = "JPEG",
    sample_id: str | None = "synthetic-0",
    ego_pose: dict | None = None,
    seed: int = 0,
) -> tuple[dict[str, bytes], bytes]:
    """-> ({camera: encoded image}, calibration JSON bytes) using the n015 rig scaled to `size`."""
    rig = nuscenes_rig()
    rw, rh = rig["image_size"]
    sx, sy = size[0] / rw, size[1] / rh
    cams = {}
    for cam, c in rig["cameras"].items():
        K = np.asarray(c["intrinsics"], dtype=np.float64).copy()
        K[0] *= sx
        K[1] *= sy
        cams[cam] = {"intrinsics": K.tolist(), "sensor2ego": c["sensor2ego"]}
    calib = {"cameras": cams}
    if sample_id is not None:
        calib["sample_id"] = sample_id
    if ego_pose is not None:
        calib["ego_pose"] = ego_pose
    images = {cam: encode_image(a, fmt) for cam, a in synthetic_images(size, seed).items()}
    return images, orjson.dumps(calib)


def multipart_files(images: dict[str, bytes], calibration: bytes) -> list:
    """httpx `files=` list for a prediction request."""
    files = [(cam, (f"{cam}.jpg", data, "image/jpeg")) for cam, data in images.items()]
    files.append(("calibration", ("calib.json", calibration, "application/json")))
    return files


def wait_ready(
    url: str, proc: subprocess.Popen, timeout: float = 180.0, log_path: Path | None = None, poll_s: float = 0.2
) -> None:
    """Until `url`/readyz answers 200, for a `scalablemap serve` started as `proc`. A server that exits first
    raises RuntimeError with the end of its output (`log_path`, else its stdout pipe); no 200 within `timeout`
    seconds raises TimeoutError."""
    import httpx

    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode} before it was ready: {_output(proc, log_path)}")
        try:
            if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(poll_s)
    raise TimeoutError(f"server not ready after {timeout:.0f} s")


def _output(proc: subprocess.Popen, log_path: Path | None) -> str:
    if log_path is not None:
        out = Path(log_path).read_bytes()
    elif proc.stdout is not None:
        out = proc.stdout.read()
    else:
        return "(no output captured)"
    return (out.decode(errors="replace") if isinstance(out, bytes) else out)[-3000:]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerThread:
    """Run `build_server(settings, factory)` in a thread (no signal handling there); `url`, `stop()`."""

    def __init__(self, settings=None, predictor_factory: Callable | None = None, **overrides):
        from .config import Settings
        from .server import build_server

        if settings is None:
            overrides.setdefault("port", free_port())
            overrides.setdefault("host", "127.0.0.1")
            overrides.setdefault("drain_delay_s", 0.0)
            settings = Settings(**overrides)
        self.settings = settings
        self.server = build_server(settings, predictor_factory)
        self.app = self.server.config.app
        self.runtime = self.app.state.runtime
        self.url = f"http://{settings.host}:{settings.port}"
        self._thread = threading.Thread(target=self.server.run, name="uvicorn", daemon=True)

    def start(self, wait_ready: bool = True, timeout: float = 60.0) -> ServerThread:
        self._thread.start()
        t0 = time.monotonic()
        while not self.server.started:
            if time.monotonic() - t0 > timeout or not self._thread.is_alive():
                raise RuntimeError("server did not start")
            time.sleep(0.01)
        if wait_ready:
            if not self.runtime.wait_loaded(timeout):
                raise RuntimeError(f"model did not load: {self.runtime.reason}")
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self.server.should_exit = True
        self._thread.join(timeout)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


__all__ = [
    "FakePredictor",
    "ServerThread",
    "encode_image",
    "free_port",
    "multipart_files",
    "synthetic_images",
    "synthetic_request",
    "wait_ready",
]
