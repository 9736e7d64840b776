"""The CPU share between the forward and the decodes (service/cpu_share.py): the policy as a table, the waits
with events (no timing asserts), and the runtime's wiring."""

from __future__ import annotations

import threading

import pytest

from scalablemap.service.cpu_share import CpuShare, SharedExecutor, ThreadPlan, decode_slots, thread_plan


def test_thread_plan_defaults_fit_the_cores():
    p = thread_plan(2)
    assert (p.inference_threads, p.decode_threads, p.decode_while_inference) == (2, 2, 2)  # ungated by default
    p = thread_plan(16, inference_threads=12)
    assert (p.inference_threads, p.decode_threads, p.decode_while_inference) == (12, 6, 6)
    assert thread_plan(2, decode_while_inference=0).decode_while_inference == 0  # the gate, when asked for
    assert thread_plan(16, inference_threads=4, decode_threads=2).decode_while_inference == 2  # capped by the pool
    assert thread_plan(2, decode_while_inference=1).decode_while_inference == 1
    p = thread_plan(2, inference_streams=2)  # two streams share the two cores: one thread each
    assert (p.inference_threads, p.inference_streams, p.decode_threads) == (1, 2, 2)
    assert thread_plan(16, inference_streams=3).inference_threads == 5
    assert thread_plan(1, inference_streams=2).inference_threads == 1  # at least one
    with pytest.raises(ValueError, match="inference_streams"):
        ThreadPlan(2, 1, 2, 0, 0)
    with pytest.raises(ValueError, match="inference_threads"):
        ThreadPlan(2, 0, 2, 0)
    with pytest.raises(ValueError, match="decode_while_inference"):
        ThreadPlan(2, 2, 2, -1)


@pytest.mark.parametrize(
    "plan, running, backlog, slots",
    [
        (ThreadPlan(2, 2, 2, 0), False, 0, 2),  # no forward: the whole pool
        (ThreadPlan(2, 2, 2, 0), False, 5, 2),
        (ThreadPlan(2, 2, 2, 0), True, 1, 0),  # a forward with work behind it: it has every core
        (ThreadPlan(2, 2, 2, 0), True, 0, 1),  # a forward about to run dry: one decode prepares the next input
        (ThreadPlan(8, 4, 6, 4), True, 3, 4),  # the cores the forward leaves
        (ThreadPlan(8, 4, 6, 4), True, 0, 4),
        (ThreadPlan(1, 1, 1, 0), True, 0, 1),
    ],
)
def test_decode_slots_table(plan, running, backlog, slots):
    assert decode_slots(plan, running, backlog) == slots


def test_backlog_counts_the_rest_of_the_running_batch():
    share = CpuShare(ThreadPlan(2, 2, 2, 0), backlog=lambda: 0)
    assert share.slots() == 2
    with share.inference(1):
        assert share.inference_running and share.slots() == 1  # nothing behind this sample
    with share.inference(3):
        assert share.slots() == 0  # two more samples of this batch are ready
    assert not share.inference_running and share.slots() == 2


def test_a_decode_waits_for_the_forward_and_runs_after_it():
    queued = [1]
    share = CpuShare(ThreadPlan(2, 2, 2, 0), backlog=lambda: queued[0])
    pool = SharedExecutor(share)
    started = threading.Event()
    try:
        with share.inference(1):
            fut = pool.submit(started.set)
            with share._cond:  # the task reached the share and found no slot
                assert share._cond.wait_for(lambda: share.decode_waits == 1, timeout=10)
            assert not started.is_set() and share.decoding == 0
        assert fut.result(timeout=10) is None and started.is_set()
    finally:
        pool.shutdown(wait=True)


def test_a_starved_forward_admits_one_decode():
    queued = [1]
    share = CpuShare(ThreadPlan(2, 2, 2, 0), backlog=lambda: queued[0])
    release = threading.Event()
    inside = threading.Semaphore(0)

    def work():
        inside.release()
        release.wait(10)

    pool = SharedExecutor(share)
    try:
        with share.inference(1):
            futs = [pool.submit(work) for _ in range(2)]
            with share._cond:
                assert share._cond.wait_for(lambda: share.decode_waits == 2, timeout=10)
            with share._cond:
                queued[0] = 0  # the queue ran dry (the notify comes with the next state change)
                share._cond.notify_all()
            assert inside.acquire(timeout=10)  # one decode admitted beside the forward ...
            assert not inside.acquire(timeout=0.2) and share.decoding == 1  # ... and only one
        assert inside.acquire(timeout=10)  # the forward ended: the second runs too
        release.set()
        for f in futs:
            f.result(timeout=10)
    finally:
        release.set()
        pool.shutdown(wait=True)


def test_settings_plan_and_runtime_pool(monkeypatch):
    from scalablemap.service.config import Settings
    from scalablemap.service.metrics import Metrics
    from scalablemap.service.runtime import Runtime

    monkeypatch.setenv("SCALABLEMAP_DECODE_WHILE_INFERENCE", "1")
    s = Settings(torch_threads=1, decode_threads=3)
    plan = s.thread_plan()
    assert (plan.inference_threads, plan.decode_threads, plan.decode_while_inference) == (1, 3, 1)
    rt = Runtime(s, Metrics())
    try:
        assert isinstance(rt.decode_pool, SharedExecutor) and rt.decode_pool.share is rt.cpu
        assert rt.cpu.plan == plan and rt.cpu.slots() == 3
    finally:
        rt.close()


def test_two_streams_overlapping_keep_the_forward_counted():
    """With two inference streams the forwards overlap: the share counts both batches, and a forward still runs
    until the last one ends."""
    share = CpuShare(ThreadPlan(2, 1, 2, 0, 2))  # gated: no decode beside a forward with work behind it
    with share.inference(1):
        with share.inference(2):
            assert share.inference_running and share.slots() == 0  # three samples in the forwards: work behind
        assert share.inference_running and share.slots() == 1  # the last sample: one decode prepares the next
    assert not share.inference_running and share.slots() == 2
