"""The service's runtime state: model loading in a background thread, the batcher, admission and draining.

States: "loading" -> "warming" -> "ready"; "failed" on a load error. `draining` is orthogonal: set on
SIGTERM (readiness 503 at once, still admitting for `drain_delay_s`), then `stop_admitting()` (new
predictions get 503 + Retry-After) and `wait_idle()` until every admitted request has been answered.

The predictor is a `scalablemap.service.protocol.Predictor` (the real one is
`scalablemap.model.inference.Predictor`; tests pass a fake through `predictor_factory`); a factory that returns
anything else fails the load with the missing members named.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from .batcher import Batcher, BatchStats
from .config import Settings
from .metrics import Metrics
from .protocol import Predictor, missing_members

log = logging.getLogger("scalablemap.service")


@dataclass(frozen=True)
class WorkItem:
    """One request's input to the batch callback."""

    predictor: Predictor
    prepared: Any
    score_threshold: float | None
    max_elements: int | None


def default_predictor_factory(settings: Settings) -> Predictor:
    from scalablemap.model.inference import Predictor as ModelPredictor

    if settings.torch_threads:
        import torch

        torch.set_num_threads(settings.torch_threads)
    return ModelPredictor.load(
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
    def __init__(
        self, settings: Settings, metrics: Metrics, predictor_factory: Callable[[Settings], Predictor] | None = None
    ):
        self.settings = settings
        self.metrics = metrics
        self.factory = predictor_factory or default_predictor_factory
        self.state = "loading"
        self.reason = "model loading"
        self.predictor: Predictor | None = None
        self.model_info: dict = {}
        self.model_members: dict[int, dict] = {}  # a prediction's `model` member, per predictor (routes/info.py)
        self.batcher: Batcher | None = None
        self.draining = False
        self.admitting = True
        self.inflight = 0
        self._idle = threading.Event()
        self._idle.set()
        self.decode_pool = ThreadPoolExecutor(settings.effective_decode_threads(), thread_name_prefix="decode")
        self.fatal_callback: Callable[[], None] | None = None
        self.started = time.monotonic()
        self._loader: threading.Thread | None = None
        metrics.queue_depth.set_function(lambda: self.batcher.depth if self.batcher is not None else 0)
        metrics.ready.set_function(lambda: 1.0 if self.ready else 0.0)

    # ------------------------------------------------------------------ loading
    def start_loading(self) -> None:
        self._loader = threading.Thread(target=self._load, name="model-loader", daemon=True)
        self._loader.start()

    def wait_loaded(self, timeout: float | None = None) -> bool:
        if self._loader is not None:
            self._loader.join(timeout)
        return self.state == "ready"

    def _load(self) -> None:
        s = self.settings
        t0 = time.monotonic()
        try:
            predictor = self.factory(s)
            if not isinstance(predictor, Predictor):
                raise TypeError(
                    f"{type(predictor).__name__} is not a predictor: it lacks "
                    f"{', '.join(missing_members(predictor))} (scalablemap.service.protocol)"
                )
            self.state, self.reason = "warming", "warming up"
            sizes = predictor.warmup(s.max_batch_size)
            mode = predictor.batch_mode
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
                extra={
                    "preset": info.get("preset"),
                    "device": info.get("device"),
                    "batch_mode": mode,
                    "warm_batch_sizes": list(sizes or ()),
                    "load_s": round(time.monotonic() - t0, 3),
                },
            )
        except Exception as e:  # the process keeps answering probes; the runner exits
            self.state, self.reason = "failed", f"model load failed: {e}"
            log.exception("model load failed")
            if self.fatal_callback is not None:
                self.fatal_callback()

    def _warm_decode_threads(self, predictor: Predictor) -> None:
        """Run the per-camera preprocessing once on every decode thread: a thread's first use pays for its
        set-up (for torch ops: its thread pool, hundreds of ms), which must not land on the first request."""
        images = predictor.warmup_images()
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
            builder = predictor.begin_prepare()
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
