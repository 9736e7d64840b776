"""The dynamic batcher alone, with fake callbacks (no torch, no HTTP)."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from scalablemap.service.batcher import Batcher, BatcherStopped, DeadlineExceeded, QueueFull


class Recorder:
    """Batch callback that records the batches it saw; optionally blocks on a gate or sleeps."""

    def __init__(self, delay: float = 0.0, gate: threading.Event | None = None):
        self.batches: list[list] = []
        self.delay = delay
        self.gate = gate
        self.entered = threading.Event()

    def __call__(self, items):
        self.batches.append(list(items))
        self.entered.set()
        if self.gate is not None:
            self.gate.wait(5)
        if self.delay:
            time.sleep(self.delay)
        if any(i == "bad" for i in items):
            raise ValueError("bad item in batch")
        return [f"out-{i}" for i in items]


@pytest.fixture
def make():
    made = []

    def _make(fn, **kw):
        b = Batcher(fn, **kw)
        b.start()
        made.append(b)
        return b

    yield _make
    for b in made:
        b.stop(timeout=5, drain=False)


async def test_results_map_to_their_inputs(make):
    b = make(Recorder(), max_batch_size=4, max_wait_ms=20)
    outs = await asyncio.gather(*(b.submit(i) for i in range(10)))
    assert outs == [f"out-{i}" for i in range(10)]


async def test_batch_formation_respects_max_batch_size(make):
    rec = Recorder()
    b = make(rec, max_batch_size=4, max_wait_ms=200)
    futs = [b.submit_nowait(i) for i in range(6)]  # all queued before the worker can collect
    await asyncio.gather(*futs)
    assert [len(x) for x in rec.batches] == [4, 2]
    assert sorted(i for batch in rec.batches for i in batch) == list(range(6))


async def test_max_wait_bounds_the_wait_for_companions(make):
    b = make(Recorder(), max_batch_size=8, max_wait_ms=150)
    t0 = time.monotonic()
    await b.submit("a")
    dt = time.monotonic() - t0
    assert 0.14 <= dt < 1.0  # waited for companions, but not for ever


async def test_zero_wait_dispatches_at_once(make):
    b = make(Recorder(), max_batch_size=8, max_wait_ms=0)
    t0 = time.monotonic()
    await b.submit("a")
    assert time.monotonic() - t0 < 0.1


async def test_full_batch_does_not_wait(make):
    b = make(Recorder(), max_batch_size=2, max_wait_ms=2000)
    t0 = time.monotonic()
    await asyncio.gather(b.submit(1), b.submit(2))
    assert time.monotonic() - t0 < 1.0


async def test_max_wait_counts_from_arrival_not_from_worker_wakeup(make):
    gate = threading.Event()
    rec = Recorder(gate=gate)
    b = make(rec, max_batch_size=8, max_wait_ms=300)
    first = b.enqueue("first")
    await asyncio.sleep(0.35)  # first batch formed after its max wait and is now executing (blocked)
    assert rec.entered.is_set()
    second = b.enqueue("second")
    await asyncio.sleep(0.4)  # second has now waited longer than max_wait
    released = time.monotonic()
    gate.set()
    await asyncio.gather(first.future, second.future)
    # dispatched right after the busy batch: no fresh 300 ms wait counted from the worker's wake-up
    assert second.started - released < 0.2
    assert second.started - second.enqueued >= 0.35


async def test_bounded_queue_raises_queue_full_with_retry_after(make):
    gate = threading.Event()
    rec = Recorder(gate=gate)
    b = make(rec, max_batch_size=1, max_wait_ms=0, max_queue=2)
    f1 = b.submit_nowait(1)
    await asyncio.to_thread(rec.entered.wait, 2)  # 1 is executing, the queue is empty
    f2, f3 = b.submit_nowait(2), b.submit_nowait(3)
    assert b.depth == 2
    with pytest.raises(QueueFull) as ei:
        b.submit_nowait(4)
    assert ei.value.retry_after_s >= 1.0 and ei.value.depth == 2
    gate.set()
    assert await asyncio.gather(f1, f2, f3) == ["out-1", "out-2", "out-3"]


async def test_retry_after_follows_the_drain_rate(make):
    rec = Recorder(delay=0.2)
    b = make(rec, max_batch_size=1, max_wait_ms=0, max_queue=100)
    await b.submit(0)  # one measured batch: about 5 jobs/s
    assert b.retry_after_s(depth=20) >= 3.0  # ~4 s for 20 jobs
    assert b.retry_after_s(depth=0) == 1.0


async def test_failing_batch_fails_only_its_own_requests(make):
    rec = Recorder()
    b = make(rec, max_batch_size=2, max_wait_ms=100)
    bad = [b.submit_nowait("bad"), b.submit_nowait("x")]
    res = await asyncio.gather(*bad, return_exceptions=True)
    assert all(isinstance(r, ValueError) for r in res)
    assert await b.submit("good") == "out-good"  # the worker survived
    assert b.alive


async def test_output_length_mismatch_is_an_error(make):
    b = make(lambda items: ["only-one"], max_batch_size=2, max_wait_ms=100)
    res = await asyncio.gather(b.submit_nowait(1), b.submit_nowait(2), return_exceptions=True)
    assert all(isinstance(r, AssertionError) for r in res)
    assert b.alive


async def test_cancelled_jobs_are_skipped(make):
    gate = threading.Event()
    rec = Recorder(gate=gate)
    drops = []
    b = make(rec, max_batch_size=4, max_wait_ms=0, on_drop=drops.append)
    f1 = b.submit_nowait("busy")
    await asyncio.to_thread(rec.entered.wait, 2)
    gone = b.submit_nowait("gone")
    kept = b.submit_nowait("kept")
    gone.cancel()  # the client disconnected while queued
    gate.set()
    await asyncio.gather(f1, kept)
    seen = [i for batch in rec.batches for i in batch]
    assert "gone" not in seen and "kept" in seen
    assert drops == ["cancelled"]


async def test_expired_deadline_dropped_before_execution(make):
    gate = threading.Event()
    rec = Recorder(gate=gate)
    drops = []
    b = make(rec, max_batch_size=4, max_wait_ms=0, on_drop=drops.append)
    f1 = b.submit_nowait("busy")
    await asyncio.to_thread(rec.entered.wait, 2)
    late = b.submit_nowait("late", deadline=time.monotonic() + 0.05)
    await asyncio.sleep(0.1)
    gate.set()
    with pytest.raises(DeadlineExceeded):
        await late
    await f1
    assert "late" not in [i for batch in rec.batches for i in batch]
    assert drops == ["deadline"]


async def test_passed_deadline_rejected_at_admission(make):
    b = make(Recorder(), max_batch_size=1)
    with pytest.raises(DeadlineExceeded):
        b.submit_nowait("x", deadline=time.monotonic() - 1)


async def test_unmeetable_deadline_rejected_at_admission(make):
    rec = Recorder(delay=0.3)
    b = make(rec, max_batch_size=1, max_wait_ms=0)
    await b.submit("warm")  # measured: 0.3 s per batch
    with pytest.raises(QueueFull) as ei:
        b.submit_nowait("x", deadline=time.monotonic() + 0.05)
    assert ei.value.reason == "deadline_unmeetable"


async def test_batch_is_counted_before_its_callers_get_answers(make):
    # A caller that got its answer must see its batch in the metrics and in the drain estimate (the deadline
    # admission above relies on it); the slow on_batch would lose that race if results went out first.
    seen = []

    def slow_on_batch(stats):
        time.sleep(0.2)
        seen.append(stats.size)

    b = make(Recorder(), max_batch_size=1, max_wait_ms=0, on_batch=slow_on_batch)
    assert b.expected_wait_s() is None
    assert await b.submit("a") == "out-a"
    assert seen == [1]
    assert b.expected_wait_s() is not None


async def test_worker_survives_a_closed_caller_loop(make):
    gate = threading.Event()
    rec = Recorder(gate=gate)
    b = make(rec, max_batch_size=1, max_wait_ms=0)
    other = asyncio.new_event_loop()
    try:
        fut = other.create_future()
        from scalablemap.service.batcher import Job

        with b._cond:  # a job from a caller whose loop then goes away
            b._queue.append(Job(item="orphan", future=fut, loop=other, enqueued=time.monotonic()))
            b._cond.notify_all()
        await asyncio.to_thread(rec.entered.wait, 5)
    finally:
        other.close()
    gate.set()
    assert await b.submit("next") == "out-next"  # the worker is still alive and serving


async def test_stop_drains_queue_then_rejects(make):
    rec = Recorder(delay=0.05)
    b = make(rec, max_batch_size=1, max_wait_ms=0)
    futs = [b.submit_nowait(i) for i in range(3)]
    await asyncio.to_thread(b.stop, 5, True)
    assert [f.result() for f in futs] == ["out-0", "out-1", "out-2"]
    with pytest.raises(BatcherStopped):
        b.submit_nowait("after")


async def test_worker_thread_sleeps_without_polling(make):
    calls = []
    b = make(lambda items: calls.append(len(items)) or list(items), max_batch_size=2, max_wait_ms=0)
    hb = b.heartbeat
    await asyncio.sleep(0.3)
    assert b.heartbeat == hb  # an idle worker does not wake up
    assert await b.submit(1) == 1


async def test_two_workers_execute_two_batches_at_once(make):
    """Inference streams: with workers=2 two batches run side by side (each callback waits for the other at a
    barrier, which one worker could never pass)."""
    both = threading.Barrier(2, timeout=5)
    seen = []

    def fn(items):
        seen.append(threading.current_thread().name)
        both.wait()
        time.sleep(0.05)
        return [i * 10 for i in items]

    b = make(fn, max_batch_size=1, workers=2, name="inference")
    assert await asyncio.gather(b.submit(1), b.submit(2)) == [10, 20]
    assert sorted(seen) == ["inference-worker-0", "inference-worker-1"] and b.batches == 2
    assert b.executing == 0 and b.alive
    b.stop(timeout=5)
    assert not b.alive


async def test_at_low_load_the_first_worker_serves_every_request(make):
    """The second worker takes work only while the first holds a batch: one request at a time all run on the
    first (its forward's thread team stays warm)."""
    seen = []
    b = make(lambda items: seen.append(threading.current_thread().name) or list(items), workers=2, name="inference")
    for i in range(5):
        assert await b.submit(i) == i
    assert seen == ["inference-worker-0"] * 5


async def test_one_worker_never_runs_two_batches_at_once(make):
    running, most = [0], [0]
    lock = threading.Lock()

    def fn(items):
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        time.sleep(0.02)
        with lock:
            running[0] -= 1
        return list(items)

    b = make(fn, max_batch_size=1)
    await asyncio.gather(*(b.submit(i) for i in range(4)))
    assert most[0] == 1


def test_invalid_arguments():
    with pytest.raises(ValueError):
        Batcher(lambda x: x, workers=0)
    with pytest.raises(ValueError):
        Batcher(lambda x: x, max_batch_size=0)
    with pytest.raises(ValueError):
        Batcher(lambda x: x, max_wait_ms=-1)
    with pytest.raises(ValueError):
        Batcher(lambda x: x, max_queue=0)
