"""How the service shares the CPU cores between the forward and the image decodes.

Invariant: while a forward runs, the threads that compute (the forward's own plus the decodes) fit the cores,
unless the forward would otherwise run dry. A forward's threads meet at a barrier after every operator, so one
core lent to a decode slows the whole forward (measured on 2 cores: each request's decode 304 ms under
batching instead of 42 ms, and the batched server at 0.71x of the unbatched one). The forward therefore comes
first: a decode starts only when a slot is free, and the slots depend on what the forward is doing:

- no forward running: `decode_threads` decodes (all cores; the six images of one request overlap its upload);
- a forward running with ready work queued behind it: `cores - inference_threads` decodes (0 when the forward
  uses every core: the decode waits for the forward to finish);
- a forward running with nothing ready behind it: at least one decode, so that the next input is ready when
  this forward ends (the forward would otherwise wait for a whole decode).

The policy is the pure function `decode_slots`; `CpuShare` holds the state (is a forward running, how many
decodes run) behind one condition variable; `SharedExecutor` is a thread pool whose tasks take a decode slot
first, so the request path submits work to it exactly as to a plain `ThreadPoolExecutor`. Free of torch and
of any HTTP framework.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask; the CPU count where there is none)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class ThreadPlan:
    """The thread counts of one server.

    cores: usable cores. inference_threads: the forward's intra-op threads (torch.set_num_threads, an ONNX
    Runtime session's intra_op_num_threads, OpenVINO's INFERENCE_NUM_THREADS). decode_threads: the decode pool's
    size (decodes running while no forward runs). decode_while_inference: decodes allowed beside a forward that
    has work queued behind it. inference_streams: the fixed inference streams the cores are divided among, each
    with inference_threads threads (1 for the default elastic streams, which share inference_threads: the
    predictor's `streams` says how many forwards run side by side).
    """

    cores: int
    inference_threads: int
    decode_threads: int
    decode_while_inference: int
    inference_streams: int = 1

    def __post_init__(self):
        for name in ("cores", "inference_threads", "decode_threads", "inference_streams"):
            if getattr(self, name) < 1:
                raise ValueError(f"ThreadPlan.{name} must be at least 1, got {getattr(self, name)}")
        if self.decode_while_inference < 0:
            raise ValueError(f"ThreadPlan.decode_while_inference must be >= 0, got {self.decode_while_inference}")


def thread_plan(
    cores: int,
    inference_threads: int | None = None,
    decode_threads: int | None = None,
    decode_while_inference: int | None = None,
    inference_streams: int = 1,
) -> ThreadPlan:
    """The defaults filled in: the forwards share the cores (each of `inference_streams` gets cores / streams,
    at least one), the decode pool one thread per core (at most one per camera: six), and beside a forward the
    whole pool (no gate). Gating measured slower on 2 cores: at
    concurrency 8, 5.1 and 6.8 samples/s with 0 decodes beside a forward against 5.8 and 8.0 ungated, two
    A/B runs (docs/benchmarks.md); pass decode_while_inference to gate."""
    inference = inference_threads if inference_threads is not None else max(1, cores // max(1, inference_streams))
    decode = decode_threads if decode_threads is not None else max(1, min(6, cores))
    beside = decode_while_inference if decode_while_inference is not None else decode
    return ThreadPlan(cores, inference, decode, min(beside, decode), inference_streams)


def decode_slots(plan: ThreadPlan, inference_running: bool, backlog: int) -> int:
    """How many decodes may run now.

    Args:
        plan: the server's thread counts.
        inference_running: a forward (a batch) is executing.
        backlog: samples ready for the forward after the current batch's first one (queued jobs plus the rest of
            the running batch).
    """
    if not inference_running:
        return plan.decode_threads
    if backlog <= 0:
        return max(1, min(plan.decode_while_inference, plan.decode_threads))
    return plan.decode_while_inference


class CpuShare:
    """The state `decode_slots` reads, and the waits it implies.

    `inference(n)` brackets a batch of n samples (the inference worker); `decode()` brackets one decode (a
    decode thread) and waits for a slot. `backlog` returns the jobs queued for the forward (the batcher's depth).
    """

    def __init__(self, plan: ThreadPlan, backlog: Callable[[], int] = lambda: 0):
        self.plan = plan
        self.backlog = backlog
        self._cond = threading.Condition()
        self._inference_batch = 0  # samples in the running batches (one per inference stream), 0 when none
        self._decoding = 0
        self.decode_waits = 0  # decodes that had to wait for a slot (for tests and logs)

    @property
    def decoding(self) -> int:
        return self._decoding

    @property
    def inference_running(self) -> bool:
        return self._inference_batch > 0

    def slots(self) -> int:
        """Decode slots under the current state (`decode_slots`)."""
        running = self._inference_batch > 0
        pending = int(self.backlog()) + max(0, self._inference_batch - 1) if running else 0
        return decode_slots(self.plan, running, pending)

    @contextmanager
    def inference(self, batch_size: int = 1):
        n = max(1, int(batch_size))
        with self._cond:
            self._inference_batch += n
            self._cond.notify_all()  # the backlog just shrank: a starved forward may now admit a decode
        try:
            yield
        finally:
            with self._cond:
                self._inference_batch -= n
                self._cond.notify_all()

    @contextmanager
    def decode(self):
        with self._cond:
            if self._decoding >= self.slots():
                self.decode_waits += 1
                self._cond.wait_for(lambda: self._decoding < self.slots())
            self._decoding += 1
        try:
            yield
        finally:
            with self._cond:
                self._decoding -= 1
                self._cond.notify_all()


class SharedExecutor(ThreadPoolExecutor):
    """A thread pool of `share.plan.decode_threads` threads whose every task runs inside `share.decode()`."""

    def __init__(self, share: CpuShare, thread_name_prefix: str = "decode"):
        super().__init__(share.plan.decode_threads, thread_name_prefix=thread_name_prefix)
        self.share = share

    def submit(self, fn, /, *args, **kwargs) -> Future:
        def task():
            with self.share.decode():
                return fn(*args, **kwargs)

        return super().submit(task)


__all__ = ["CpuShare", "SharedExecutor", "ThreadPlan", "decode_slots", "thread_plan", "usable_cores"]
