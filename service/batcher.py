"""A generic dynamic batcher: N worker threads (`workers`, 1 by default) sharing one bounded queue, futures
resolved on the event loop.

Free of torch and of any HTTP framework, so a fake callback can test it.

Shape (after BentoML's dispatcher, with its weaknesses fixed):
- a job is (enqueue time, input, asyncio future, optional deadline);
- `submit` puts a job on a bounded deque or raises `QueueFull` with a `retry_after_s` estimated from the
  measured drain rate;
- each worker thread (the service runs one per inference stream) sleeps on one shared `threading.Condition` (no
  polling). Worker i takes queued work only while workers 0..i-1 each hold a batch, so at low load worker 0
  serves every request and the others join under load; with several workers idle, each takes an equal part of
  what is queued. A worker takes the oldest job, then waits at most `max_wait_ms` *counted from that job's
  arrival* (not from the worker's wake-up) for up to `max_batch_size` jobs, drops jobs whose future is already
  done (client gone, cancelled) or whose deadline has passed, and calls `fn(inputs) -> outputs` with
  `len(outputs) == len(inputs)` asserted; `fn` may thus run on several threads at once;
- results and exceptions go back with `loop.call_soon_threadsafe` (after the drain estimate and the
  metrics are updated); a failing batch fails only its own futures (`set_exception`), the worker keeps running.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Generic, TypeVar

log = logging.getLogger("scalablemap.service.batcher")

In = TypeVar("In")
Out = TypeVar("Out")


class BatcherError(Exception):
    """Base class of the batcher's errors."""


class QueueFull(BatcherError):
    """The bounded queue is full (or the deadline cannot be met); retry after `retry_after_s` seconds."""

    def __init__(self, depth: int, retry_after_s: float, reason: str = "queue_full"):
        self.depth = depth
        self.retry_after_s = retry_after_s
        self.reason = reason
        super().__init__(f"{reason}: {depth} request(s) queued, retry after {retry_after_s:.1f} s")


class DeadlineExceeded(BatcherError):
    """The job's deadline passed while it waited in the queue; it was dropped before execution."""


class BatcherStopped(BatcherError):
    """The batcher is stopped (or stopping) and admits no new jobs."""


@dataclass(eq=False)
class Job(Generic[In]):
    item: In
    future: asyncio.Future
    loop: asyncio.AbstractEventLoop
    enqueued: float  # time.monotonic()
    deadline: float | None = None  # time.monotonic() seconds
    started: float = 0.0  # set by the worker when the batch starts
    batch_size: int = 0
    batch_id: int = 0  # the batch's number in this batcher (1, 2, ...): jobs served by one call share it
    exec_s: float = 0.0


@dataclass
class BatchStats:
    """What the worker reports for each executed batch (for metrics)."""

    size: int
    exec_s: float
    queue_wait_s: list[float] = field(default_factory=list)


def _resolve(fut: asyncio.Future, value) -> None:
    if not fut.done():
        fut.set_result(value)


def _fail(fut: asyncio.Future, exc: BaseException) -> None:
    if not fut.done():
        fut.set_exception(exc)


def _post(job: Job, fn, arg) -> None:
    """Hand a result or an exception to the job's event loop; a loop that has closed (its caller is gone) is
    skipped rather than killing the worker."""
    try:
        job.loop.call_soon_threadsafe(fn, job.future, arg)
    except RuntimeError:  # "Event loop is closed"
        log.debug("batcher: caller's event loop closed; result dropped")


class Batcher(Generic[In, Out]):
    """Dynamic batcher around `fn(list[In]) -> list[Out]`.

    Args:
        fn: the batch callback, run on the worker threads only (on several at once when `workers` > 1).
        max_batch_size: most jobs per call of `fn`.
        max_wait_ms: how long the oldest job may wait for companions (0 = take what is queued now).
        max_queue: most jobs waiting (not counting the batch being executed).
        on_batch: optional callback(BatchStats) run on the worker thread after each batch.
        on_drop: optional callback(reason: str) for jobs dropped before execution ("cancelled", "deadline").
        workers: worker threads, each forming and executing its own batches from the one queue (inference
            streams: on a CPU, two one-thread forwards side by side can drain more than one two-thread forward).
    """

    def __init__(
        self,
        fn: Callable[[list[In]], Sequence[Out]],
        *,
        max_batch_size: int = 1,
        max_wait_ms: float = 0.0,
        max_queue: int = 64,
        on_batch: Callable[[BatchStats], None] | None = None,
        on_drop: Callable[[str], None] | None = None,
        name: str = "batcher",
        workers: int = 1,
    ):
        if max_batch_size < 1:
            raise ValueError("max_batch_size must be >= 1")
        if max_wait_ms < 0:
            raise ValueError("max_wait_ms must be >= 0")
        if max_queue < 1:
            raise ValueError("max_queue must be >= 1")
        if workers < 1:
            raise ValueError("workers must be >= 1")
        self.workers = int(workers)
        self.fn = fn
        self.max_batch_size = int(max_batch_size)
        self.max_wait_s = float(max_wait_ms) / 1000.0
        self.max_queue = int(max_queue)
        self.on_batch = on_batch
        self.on_drop = on_drop
        self.name = name
        self._queue: deque[Job[In]] = deque()
        self._cond = threading.Condition()
        self._threads: list[threading.Thread] = []
        self._stopping = False
        self._executing = 0  # jobs in the batches being executed
        # Drain-rate estimate (jobs per second of execution), exponential moving average.
        self._rate: float | None = None
        self._exec_per_batch: float | None = None
        self.heartbeat = time.monotonic()  # last time the worker woke up or finished a batch
        self.batches = 0  # batches executed (the worker's; Job.batch_id)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        if self._threads:
            return
        self._stopping = False
        names = (
            [f"{self.name}-worker"] if self.workers == 1 else [f"{self.name}-worker-{i}" for i in range(self.workers)]
        )
        self._busy = [False] * self.workers  # which workers hold a batch
        self._threads = [
            threading.Thread(target=self._run, args=(i,), name=n, daemon=True) for i, n in enumerate(names)
        ]
        for t in self._threads:
            t.start()

    def stop(self, timeout: float | None = None, drain: bool = True) -> None:
        """Stop admitting; with `drain`, execute what is queued first; join the workers."""
        with self._cond:
            self._stopping = True
            if not drain:
                while self._queue:
                    job = self._queue.popleft()
                    _post(job, _fail, BatcherStopped("batcher stopped"))
            self._cond.notify_all()
        end = None if timeout is None else time.monotonic() + timeout
        for t in self._threads:
            t.join(None if end is None else max(0.0, end - time.monotonic()))
        if not any(t.is_alive() for t in self._threads):
            self._threads = []

    @property
    def alive(self) -> bool:
        """Every worker is running."""
        return bool(self._threads) and all(t.is_alive() for t in self._threads)

    @property
    def depth(self) -> int:
        """Jobs waiting in the queue (lock-free read)."""
        return len(self._queue)

    @property
    def executing(self) -> int:
        return self._executing

    # ------------------------------------------------------------------ admission
    def retry_after_s(self, depth: int | None = None) -> float:
        """Seconds until the current backlog is expected to drain (at least 1 s, at most 60 s)."""
        depth = self.depth + self._executing if depth is None else depth
        rate = self._rate
        if not rate:
            return 1.0
        return float(min(60.0, max(1.0, math.ceil(depth / rate))))

    def expected_wait_s(self) -> float | None:
        """Predicted queue wait + execution for a job admitted now (None before any batch ran)."""
        if not self._rate or self._exec_per_batch is None:
            return None
        return (self.depth + self._executing) / self._rate + self._exec_per_batch

    def submit_nowait(self, item: In, *, deadline: float | None = None) -> asyncio.Future:
        """Enqueue `item` from the event loop; returns the future that the worker resolves."""
        return self.enqueue(item, deadline=deadline).future

    def enqueue(self, item: In, *, deadline: float | None = None) -> Job[In]:
        """Enqueue `item` from the event loop; returns the Job (its `future`, and timings once executed).

        Raises QueueFull when the queue is full or when `deadline` (time.monotonic() seconds) cannot be met
        by the current estimate, DeadlineExceeded when it already passed, BatcherStopped when stopping.
        """
        loop = asyncio.get_running_loop()
        now = time.monotonic()
        if deadline is not None:
            if deadline <= now:
                raise DeadlineExceeded("deadline already passed at admission")
            expected = self.expected_wait_s()
            if expected is not None and now + expected > deadline:
                raise QueueFull(self.depth, self.retry_after_s(), reason="deadline_unmeetable")
        fut = loop.create_future()
        job = Job(item=item, future=fut, loop=loop, enqueued=now, deadline=deadline)
        with self._cond:
            if self._stopping or not self._threads:
                raise BatcherStopped("batcher is not running")
            if len(self._queue) >= self.max_queue:
                raise QueueFull(len(self._queue), self.retry_after_s())
            self._queue.append(job)
            if self.workers > 1:
                self._cond.notify_all()  # the worker allowed to take it may not be the one notify() would wake
            else:
                self._cond.notify()
        return job

    async def submit(self, item: In, *, deadline: float | None = None) -> Out:
        fut = self.submit_nowait(item, deadline=deadline)
        return await fut

    # ------------------------------------------------------------------ worker
    def _may_take(self, worker: int) -> bool:
        """Worker `worker` takes queued work only while every lower-numbered worker holds a batch: at low load one
        worker serves every request (a forward's OpenMP team stays warm on one thread), the others join under
        load."""
        return bool(self._queue) and all(self._busy[:worker])

    def _collect(self, worker: int = 0) -> list[Job[In]] | None:
        """Block until a batch is formed; None when stopping with an empty queue."""
        with self._cond:
            while not self._may_take(worker):
                if self._stopping and not self._queue:
                    return None
                self._cond.wait()
                self.heartbeat = time.monotonic()
            self._busy[worker] = True
            if self.workers > 1:
                self._cond.notify_all()  # a higher-numbered worker may now take what is queued behind
            first_arrival = self._queue[0].enqueued
            # With several workers the queue is shared out: this worker takes its part of what is queued now
            # (the idle workers, itself included, each get an equal part), so that no worker idles beside a batch
            limit = self.max_batch_size
            if self.workers > 1:
                idle = 1 + sum(not b for b in self._busy)  # this worker was marked busy just above
                limit = min(limit, max(1, math.ceil(len(self._queue) / idle)))
            batch: list[Job[In]] = []
            # Take what is queued, then wait for companions until the oldest job has waited max_wait (from its
            # arrival); the jobs taken are this worker's (another worker never takes them) and count as executing.
            while True:
                while self._queue and len(batch) < limit:
                    batch.append(self._queue.popleft())
                    self._executing += 1
                remaining = first_arrival + self.max_wait_s - time.monotonic()
                if len(batch) >= limit or self._stopping or remaining <= 0:
                    return batch
                self._cond.wait(remaining)

    def _run(self, worker: int = 0) -> None:
        while True:
            batch = self._collect(worker)
            if batch is None:
                return
            answers: list[tuple] = []
            try:
                answers = self._execute(batch)
            except BaseException:  # never let the worker die  # pragma: no cover - defensive
                log.exception("batcher worker: unexpected error")
            finally:
                with self._cond:
                    self._executing -= len(batch)
                    self._busy[worker] = False
                    if self.workers > 1:
                        self._cond.notify_all()  # a waiting worker re-checks (stopping, or work it may take)
                self.heartbeat = time.monotonic()
            # The answers go out once this worker is free again: a caller's next request finds it idle (and, with
            # several workers, is served by the first one, not by the next in line).
            for job, fn, arg in answers:
                _post(job, fn, arg)

    def _execute(self, batch: list[Job[In]]) -> list[tuple]:
        """Run the batch's live jobs; returns the answers to post, (job, _resolve or _fail, value)."""
        now = time.monotonic()
        live: list[Job[In]] = []
        answers: list[tuple] = []
        for job in batch:
            if job.future.done():  # cancelled: the client disconnected or gave up
                self._dropped("cancelled")
            elif job.deadline is not None and job.deadline <= now:
                self._dropped("deadline")
                answers.append((job, _fail, DeadlineExceeded("deadline passed while queued; not executed")))
            else:
                live.append(job)
        if not live:
            return answers
        t0 = time.monotonic()
        with self._cond:
            self.batches += 1
            batch_id = self.batches
        for job in live:
            job.started = t0
            job.batch_size = len(live)
            job.batch_id = batch_id
        failure: Exception | None = None
        try:
            outputs = self.fn([job.item for job in live])
            if len(outputs) != len(live):
                raise AssertionError(f"batch callback returned {len(outputs)} outputs for {len(live)} inputs")
        except Exception as exc:  # fail only this batch's requests
            failure = exc
        exec_s = time.monotonic() - t0
        for job in live:
            job.exec_s = exec_s
        # Estimates and metrics are updated before any caller sees its answer, so a client that got a response
        # also sees it counted (and admission uses the latest drain rate).
        self._observe(len(live), exec_s, live)
        if failure is not None:
            log.error("batch of %d failed", len(live), exc_info=failure)
            return answers + [(job, _fail, failure) for job in live]
        return answers + [(job, _resolve, out) for job, out in zip(live, outputs)]

    def _observe(self, n: int, exec_s: float, jobs: list[Job[In]]) -> None:
        rate = self.workers * n / max(exec_s, 1e-6)  # the drain rate while every worker is busy
        a = 0.3
        with self._cond:
            self._rate = rate if self._rate is None else (1 - a) * self._rate + a * rate
            prev = self._exec_per_batch
            self._exec_per_batch = exec_s if prev is None else (1 - a) * prev + a * exec_s
        if self.on_batch is not None:
            try:
                self.on_batch(BatchStats(n, exec_s, [j.started - j.enqueued for j in jobs]))
            except Exception:  # metrics must never break serving  # pragma: no cover
                log.exception("on_batch callback failed")

    def _dropped(self, reason: str) -> None:
        if self.on_drop is not None:
            try:
                self.on_drop(reason)
            except Exception:  # pragma: no cover
                log.exception("on_drop callback failed")


__all__ = ["Batcher", "BatcherError", "BatcherStopped", "BatchStats", "DeadlineExceeded", "Job", "QueueFull"]
