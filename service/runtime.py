"""The service's runtime state: model loading in a background thread, the batcher, admission and draining.

States: "loading" -> "warming" -> "ready"; "failed" on a load error. `draining` is orthogonal: set on
SIGTERM (readiness 503 at once, still admitting for `drain_delay_s`), then `stop_admitting()` (new
predictions get 503 + Retry-After; bodies still arriving must be complete by `upload_deadline`, half the drain
timeout) and `wait_idle()` until every admitted request has been answered.

Memory: the `UploadBudget` (service/admission.py) bounds the bodies being received; `memory_bound()` is the
documented worst-case RSS for the settings (docs/security.md), computed once the model is warm; the
`MemoryTrimmer` gives freed heap memory back to the OS after large requests.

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

from .admission import UploadBudget
from .batcher import Batcher, BatchStats
from .config import Settings
from .cpu_share import CpuShare, SharedExecutor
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
    import torch

    from scalablemap.model.inference import Predictor as ModelPredictor

    plan = settings.thread_plan()
    threads = plan.inference_threads
    torch.set_num_threads(threads)  # the forward's threads fit the cores
    graph = settings.backend != "torch"  # the exported-graph backends run on the CPU
    predictor = ModelPredictor.load(
        preset=settings.preset,
        checkpoint=settings.checkpoint,
        device="cpu" if graph and settings.device == "auto" else settings.device,
        batch_mode=settings.batch_mode,
        seed=settings.seed,
        dtype=settings.dtype,
    )
    if settings.inference_streams is not None:
        predictor.set_streams(settings.inference_streams)
    predictor.openvino_precision = settings.openvino_precision
    predictor.use_backend(settings.backend, settings.onnx, settings.export_cache_dir, threads)
    if settings.inference_streams is None and elastic_streams_fit(predictor, plan):
        predictor.set_streams(2, shared_threads=threads)
    return predictor


def elastic_streams_fit(predictor, plan) -> bool:
    """`--inference-streams` auto: two elastic streams where they pay, the torch engine on a CPU of 2+ cores whose
    forward has 2+ threads. Measured on 2 cores (docs/benchmarks.md): two one-thread forwards side by side
    drain 1.31x the samples/s of one two-thread forward, and a forward that starts alone keeps both threads."""
    return predictor.engine.name == "torch" and predictor.device.type == "cpu" and plan.inference_threads >= 2


SLACK_BYTES = 64 * 1024 * 1024  # Python objects, per-thread malloc arenas, fragmentation, the answer's encoding
DECODE_BYTES_PER_PIXEL = 12  # a full-size decode: RGBA pixels (4), the RGB conversion (3), its array copy (3), temps


def rss_bytes(field: str = "VmRSS", pid: int | str = "self") -> int | None:
    """A memory figure of /proc/<pid>/status in bytes (VmRSS, VmHWM), or None where there is no /proc."""
    try:
        with open(f"/proc/{pid}/status", "rb") as f:
            for line in f:
                if line.startswith(field.encode() + b":"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def memory_bound(
    settings: Settings, baseline: int, input_shape: tuple[int, int], decode_cap: int, streams: int = 1
) -> dict:
    """The service's worst-case resident memory (bytes) as a function of its settings (docs/security.md):

    baseline (VmHWM when warm: weights, the warm-up batch's activations on every inference stream at once,
      threads)
    + bodies: max_upload_bytes, plus the one copy of the part being joined per upload
      (min(max_upload_bytes, max_uploads x max_image_bytes))
    + inputs: (max_uploads + max_queue + streams x max_batch_size) x one sample's network input (6 x 3 x Hp x Wp
      float32; each inference stream executes up to a batch)
    + decodes: decode_threads x decode_cap x DECODE_BYTES_PER_PIXEL
    + SLACK_BYTES.
    """
    hp, wp = input_shape
    input_bytes = 6 * 3 * int(hp) * int(wp) * 4
    parts = {
        "baseline": int(baseline),
        "bodies": settings.max_upload_bytes
        + min(settings.max_upload_bytes, settings.max_uploads * settings.max_image_bytes),
        "inputs": (settings.max_uploads + settings.max_queue + streams * settings.max_batch_size) * input_bytes,
        "decodes": settings.effective_decode_threads() * int(decode_cap) * DECODE_BYTES_PER_PIXEL,
        "slack": SLACK_BYTES,
    }
    parts["total"] = sum(parts.values())
    return parts


class MemoryTrimmer:
    """Gives free heap memory back to the OS (`scalablemap._malloc.trim`) after large requests: `request()`
    (any thread) asks for a trim; a daemon thread runs it at most once per `min_interval_s`."""

    def __init__(self, min_interval_s: float = 1.0, enabled: bool = True):
        self.min_interval_s = min_interval_s
        self.enabled = enabled
        self.trims = 0
        self._wanted = threading.Event()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="malloc-trim", daemon=True)
        self._thread.start()

    def request(self) -> None:
        if self.enabled:
            self._wanted.set()

    def _run(self) -> None:
        from scalablemap._malloc import trim

        last = 0.0
        while True:
            self._wanted.wait()
            if self._stop:
                return
            pause = last + self.min_interval_s - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            self._wanted.clear()
            trim()
            self.trims += 1
            last = time.monotonic()

    def close(self) -> None:
        self._stop = True
        self._wanted.set()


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
        self.tracing: dict = {"enabled": False}  # what OTEL_* turned on (the app sets it; /v1/model shows it)
        self.predictor: Predictor | None = None
        self.model_info: dict = {}
        self.model_members: dict[int, dict] = {}  # a prediction's `model` member, per predictor (routes/info.py)
        self.batcher: Batcher | None = None
        self.draining = False
        self.admitting = True
        self.inflight = 0
        self.upload_budget = UploadBudget(settings.max_uploads, settings.max_upload_bytes)
        self.upload_deadline: float | None = None  # time.monotonic() by which bodies must be in (draining)
        self.memory: dict = {}  # memory_bound()'s terms once the model is warm
        self.trimmer = MemoryTrimmer(enabled=settings.malloc_trim)
        self._idle = threading.Event()
        self._idle.set()
        # The decode pool's tasks take a decode slot first: the forward comes first (service/cpu_share.py).
        self.cpu = CpuShare(settings.thread_plan(), backlog=lambda: self.batcher.depth if self.batcher else 0)
        self.decode_pool: ThreadPoolExecutor = SharedExecutor(self.cpu, thread_name_prefix="decode")
        self.fatal_callback: Callable[[], None] | None = None
        self.started = time.monotonic()
        self._loader: threading.Thread | None = None
        metrics.queue_depth.set_function(lambda: self.batcher.depth if self.batcher is not None else 0)
        metrics.ready.set_function(lambda: 1.0 if self.ready else 0.0)
        metrics.uploads.set_function(lambda: self.upload_budget.uploads)
        metrics.upload_bytes.set_function(lambda: self.upload_budget.bytes)
        metrics.memory_bound.set_function(lambda: self.memory.get("total", 0))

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
                self._run_batch,
                max_batch_size=s.max_batch_size,
                max_wait_ms=s.effective_max_wait_ms(mode),
                max_queue=s.max_queue,
                on_batch=self._on_batch,
                on_drop=lambda reason: self.metrics.rejected.labels(reason).inc(),
                name="inference",
                workers=predictor.streams,
            )
            self.batcher.start()
            self.metrics.model_info.labels(
                info.get("preset", "?"), str(info.get("checkpoint_sha256")), str(info.get("device", "?")), mode
            ).set(1)
            self._compute_memory_bound(predictor)
            self.state, self.reason = "ready", ""
            log.info(
                "model ready",
                extra={
                    "preset": info.get("preset"),
                    "device": info.get("device"),
                    "backend": info.get("backend"),
                    "batch_mode": mode,
                    "onnx_file": info.get("onnx_file"),  # the graph an exported-graph backend runs (else None)
                    "tracing": self.tracing,
                    "inference_streams": predictor.streams,  # forwards side by side, elastic ones included
                    "inference_threads": info.get("inference_threads", self.cpu.plan.inference_threads),
                    "warm_batch_sizes": list(sizes or ()),
                    "threads": self._thread_summary(),
                    "load_s": round(time.monotonic() - t0, 3),
                },
            )
        except Exception as e:  # the process keeps answering probes; the runner exits
            self._load_failed(e)

    def _load_failed(self, e: Exception) -> None:
        """One line: the files being loaded (--checkpoint, --onnx, unless the reason names them) and the reason
        in words (`model load failed (--onnx m.onnx): ...`); an error that is not one of the loader's worded
        ones (a missing file, no CUDA, a bad config, a missing extra) is named by its type. No traceback at INFO
        and above: it is logged at DEBUG (--log-level DEBUG)."""
        worded = isinstance(e, (OSError, ValueError, RuntimeError, TypeError, ImportError))
        text = " ".join(str(e).split()) or type(e).__name__
        text = text if worded else f"{type(e).__name__}: {text}"
        s = self.settings
        given = [(flag, v) for flag, v in (("--checkpoint", s.checkpoint), ("--onnx", s.onnx)) if v is not None]
        files = ", ".join(f"{flag} {v}" for flag, v in given if str(v) not in text)
        self.state, self.reason = "failed", f"model load failed{f' ({files})' if files else ''}: {text}"
        log.error(self.reason, extra={"error": type(e).__name__})
        log.debug("model load failed: the traceback", exc_info=e)
        if self.fatal_callback is not None:
            self.fatal_callback()

    def _thread_summary(self) -> dict:
        """The CPU plan's cores and decode threads; the streams and their threads are stated once, beside it."""
        plan = vars(self.cpu.plan)
        return {k: v for k, v in plan.items() if k not in ("inference_streams", "inference_threads")}

    def _compute_memory_bound(self, predictor: Predictor) -> None:
        from .parsing import Limits

        baseline = rss_bytes("VmHWM")
        if baseline is None:  # no /proc: the bound cannot be stated
            return
        cfg = predictor.cfg
        cap = Limits.from_settings(self.settings).decode_pixel_cap(tuple(cfg.image_size))
        self.memory = memory_bound(self.settings, baseline, tuple(cfg.padded_size), cap, predictor.streams)
        self.memory["decode_pixel_cap"] = cap
        self.trimmer.request()  # the warm-up's buffers
        log.info("memory bound", extra={f"memory_{k}": v for k, v in self.memory.items()})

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

    def _run_batch(self, items: list[WorkItem]) -> list:
        """`run_batch` while the CPU share knows a forward of len(items) samples runs (decodes then wait)."""
        with self.cpu.inference(len(items)):
            return run_batch(items)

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
        # bodies still arriving get half the drain timeout, the rest is for their inference
        self.upload_deadline = time.monotonic() + self.settings.drain_timeout_s / 2
        self.admitting = False
        log.info("draining: no longer admitting predictions", extra={"inflight": self.inflight})

    def wait_idle(self, timeout: float) -> bool:
        return self._idle.wait(timeout)

    def close(self) -> None:
        if self.batcher is not None:
            self.batcher.stop(timeout=self.settings.drain_timeout_s, drain=True)
        self.decode_pool.shutdown(wait=False, cancel_futures=True)
        self.trimmer.close()


__all__ = ["Runtime", "WorkItem", "default_predictor_factory", "run_batch"]
