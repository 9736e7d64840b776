"""The service's runtime state: model loading in a background thread, the batcher, admission and draining.

States: "loading" -> "warming" -> "ready"; "failed" on a load error. `draining` is orthogonal: set on
SIGTERM (readiness 503 at once, still admitting for `drain_delay_s`), then `stop_admitting()` (new
predictions get 503 + Retry-After) and `wait_idle()` until every admitted request has been answered.

The predictor is anything with `cfg`, `prepare(images, calibration, source_sizes)`, `run(prepared,
score_threshold, max_elements)`, `warmup(max_batch_size)`, `batch_mode` and `info()` (the real one is
`scalablemap.model.inference.Predictor`; tests pass a fake through `predictor_factory`).
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable, Optional

from scalablemap.geometry import CAMERA_ORDER

from .batcher import Batcher, BatchStats
from .config import Settings
from .metrics import Metrics

log = logging.getLogger("scalablemap.service")


@dataclass(frozen=True)
class WorkItem:
    """One request's input to the batch callback."""

    predictor: Any
    prepared: Any
    score_threshold: Optional[float]
    max_elements: Optional[int]


class CollectingBuilder:
    """Input builder for predictors without `begin_prepare`: keeps the decoded images and calls
    `predictor.prepare` once all six are in (in a decode thread)."""

    inline_finish = False

    def __init__(self, predictor):
        self.predictor = predictor
        self.images: list = [None] * len(CAMERA_ORDER)
        self.sizes: list = [None] * len(CAMERA_ORDER)

    def add(self, i: int, image, source_size=None) -> None:
        self.images[i] = image
        self.sizes[i] = source_size

    def finish(self, calibration):
        return self.predictor.prepare(self.images, calibration, self.sizes)


def input_builder(predictor):
    """The predictor's per-camera input builder (`Predictor.begin_prepare`), else one that collects the images
    for `predictor.prepare`. Either has `add(i, image, source_size)` and `finish(calibration)`."""
    if hasattr(predictor, "begin_prepare"):
        return predictor.begin_prepare()
    return CollectingBuilder(predictor)


def default_predictor_factory(settings: Settings):
    from scalablemap.model.inference import Predictor

    if settings.torch_threads:
        import torch

        torch.set_num_threads(settings.torch_threads)
    return Predictor.load(
        preset=settings.preset,
        checkpoint=settings.checkpoint,
        device=settings.device,
        batch_mode=settings.batch_mode,
        seed=settings.seed,
        dtype=settings.dtype,
    )


def run_batch(items: list[WorkItem]) -> list:
    """Batch callback: one `predictor.run` per distinct predictor (normally exactly one)."""
    out: list = [None] * len(items)
    groups: dict[int, list[int]] = {}
    for i, it in enumerate(items):
        groups.setdefault(id(it.predictor), []).append(i)
    for idx in groups.values():
        pred = items[idx[0]].predictor
        res = pred.run(
            [items[i].prepared for i in idx],
            score_threshold=[items[i].score_threshold for i in idx],
            max_elements=[items[i].max_elements for i in idx],
        )
        if len(res) != len(idx):
            raise AssertionError(f"predictor returned {len(res)} results for {len(idx)} samples")
        for i, r in zip(idx, res):
            out[i] = r
    return out


class Runtime:
    def __init__(self, settings: Settings, metrics: Metrics, predictor_factory: Optional[Callable] = None):
        self.settings = settings
        self.metrics = metrics
        self.factory = predictor_factory or default_predictor_factory
        self.state = "loading"
        self.reason = "model loading"
        self.predictor = None
        self.model_info: dict = {}
        self.batcher: Optional[Batcher] = None
        self.draining = False
        self.admitting = True
        self.inflight = 0
        self._idle = threading.Event()
        self._idle.set()
        self.decode_pool = ThreadPoolExecutor(settings.effective_decode_threads(), thread_name_prefix="decode")
        self.fatal_callback: Optional[Callable[[], None]] = None
        self.started = time.monotonic()
        self._loader: Optional[threading.Thread] = None
        metrics.queue_depth.set_function(lambda: self.batcher.depth if self.batcher is not None else 0)
        metrics.ready.set_function(lambda: 1.0 if self.ready else 0.0)

    # ------------------------------------------------------------------ loading
    def start_loading(self) -> None:
        self._loader = threading.Thread(target=self._load, name="model-loader", daemon=True)
        self._loader.start()

    def wait_loaded(self, timeout: Optional[float] = None) -> bool:
        if self._loader is not None:
            self._loader.join(timeout)
        return self.state == "ready"

    def _load(self) -> None:
        s = self.settings
        t0 = time.monotonic()
        try:
            predictor = self.factory(s)
            self.state, self.reason = "warming", "warming up"
            sizes = predictor.warmup(s.max_batch_size)
            mode = getattr(predictor, "batch_mode", "batched")
            info = dict(predictor.info())
            cfg = predictor.cfg
            import hashlib

            info.setdefault("config_sha256", hashlib.sha256(cfg.to_json().encode()).hexdigest())
            self.model_info = info
            self._warm_decode_threads(predictor)
            self.predictor = predictor
            self.batcher = Batcher(
                run_batch,
                max_batch_size=s.max_batch_size,
                max_wait_ms=s.effective_max_wait_ms(mode),
                max_queue=s.max_queue,
                on_batch=self._on_batch,
                on_drop=lambda reason: self.metrics.rejected.labels(reason).inc(),
                name="inference",
            )
            self.batcher.start()
            self.metrics.model_info.labels(
                info.get("preset", "?"), str(info.get("checkpoint_sha256")), str(info.get("device", "?")), mode
            ).set(1)
            self.state, self.reason = "ready", ""
            log.info(
                "model ready",
                extra={"preset": info.get("preset"), "device": info.get("device"), "batch_mode": mode,
                       "warm_batch_sizes": list(sizes or ()), "load_s": round(time.monotonic() - t0, 3)},
            )
        except Exception as e:  # the process keeps answering probes; the runner exits
            self.state, self.reason = "failed", f"model load failed: {e}"
            log.exception("model load failed")
            if self.fatal_callback is not None:
                self.fatal_callback()

    def _warm_decode_threads(self, predictor) -> None:
        """Run the per-camera preprocessing once on every decode thread: a thread's first use pays for its
        set-up (for torch ops: its thread pool, hundreds of ms), which must not land on the first request."""
        images = predictor.warmup_images() if hasattr(predictor, "warmup_images") else None
        if images is None:
            return
        from scalablemap.geometry import nuscenes_rig
        from scalablemap.schema import Calibration

        calib = Calibration.model_validate({"cameras": nuscenes_rig()["cameras"]})
        n = self.settings.effective_decode_threads()
        barrier = threading.Barrier(n)

        def task():
            try:
                barrier.wait(timeout=10)  # one task per thread: the pool grows to n threads
            except threading.BrokenBarrierError:
                pass
            builder = input_builder(predictor)
            for i, im in enumerate(images):
                builder.add(i, im, None)
            builder.finish(calib)

        for f in [self.decode_pool.submit(task) for _ in range(n)]:
            f.result()

    def _on_batch(self, st: BatchStats) -> None:
        m = self.metrics
        m.batch_size.observe(st.size)
        m.batch_exec.observe(st.exec_s)

    # ------------------------------------------------------------------ readiness and admission
    @property
    def ready(self) -> bool:
        return self.state == "ready" and not self.draining

    def readiness(self) -> tuple[bool, str]:
        if self.draining:
            return False, "draining"
        if self.state != "ready":
            return False, self.reason or self.state
        if self.batcher is None or not self.batcher.alive:
            return False, "inference worker not running"
        return True, "ready"

    def admit(self) -> None:
        self.inflight += 1
        self._idle.clear()
        self.metrics.inflight.inc()

    def release(self) -> None:
        self.inflight -= 1
        self.metrics.inflight.dec()
        if self.inflight <= 0:
            self._idle.set()

    def begin_drain(self) -> None:
        """Readiness -> 503 immediately; requests are still admitted (endpoint deregistration lag)."""
        if not self.draining:
            self.draining = True
            log.info("draining: readiness now 503")

    def stop_admitting(self) -> None:
        self.admitting = False
        log.info("draining: no longer admitting predictions", extra={"inflight": self.inflight})

    def wait_idle(self, timeout: float) -> bool:
        return self._idle.wait(timeout)

    def close(self) -> None:
        if self.batcher is not None:
            self.batcher.stop(timeout=self.settings.drain_timeout_s, drain=True)
        self.decode_pool.shutdown(wait=False, cancel_futures=True)


__all__ = ["Runtime", "WorkItem", "default_predictor_factory", "run_batch"]
