"""The client's retry/failover decision (`scalablemap.client._retry`): the pure `decide` as a table, the per-call
`Attempts` state across servers, and `MapClient` / `AsyncMapClient` against the same scripted transport making the
same tries, sleeps and errors (both loops consult the one decision)."""

from __future__ import annotations

import asyncio
import email.utils

import httpx
import numpy as np
import pytest

from scalablemap.client import (
    APIConnectionError,
    APIStatusError,
    APITimeoutError,
    AsyncMapClient,
    BadRequestError,
    GatewayTimeoutError,
    InternalServerError,
    MapClient,
    RateLimitError,
    ServiceUnavailableError,
    _retry,
    calibration_from_nuscenes,
)
from scalablemap.client import _constants as C
from scalablemap.client._retry import RAISE, RETRY, RETURN, Attempts, decide
from scalablemap.client.testing import fake_prediction
from scalablemap.geometry import CAMERA_ORDER, nuscenes_rig

NOW = 1_700_000_000.0
REQ = httpx.Request("POST", "http://a/v1/predict")


def backoff(n: int, rand: float = 0.0) -> float:
    return min(C.INITIAL_RETRY_DELAY * 2**n, C.MAX_RETRY_DELAY) * (1 - C.RETRY_JITTER * rand)


def resp(status: int, headers: dict | None = None) -> httpx.Response:
    body = {"type": "about:blank", "title": "t", "status": status, "detail": f"d{status}"}
    return httpx.Response(
        status,
        json=body,
        headers={"content-type": "application/problem+json", **(headers or {})},
        request=REQ,
    )


# --- decide: the table --------------------------------------------------------------------------------------------
# (outcome, retries_done, max_retries, can_fail_over, expected action, delay or error class, server_down, server_ok)
CASES = [
    # connection errors: failover is immediate, otherwise backoff; the server cools down
    ("connect", 0, 3, True, RETRY, 0.0, True, False),
    ("connect", 0, 3, False, RETRY, backoff(0), True, False),
    ("connect", 2, 3, False, RETRY, backoff(2), True, False),
    ("connect", 3, 3, True, RAISE, APIConnectionError, True, False),  # exhausted, even with a server left
    # a slow answer is retried too, but the server is not marked down
    ("read-timeout", 1, 3, False, RETRY, backoff(1), False, False),
    ("read-timeout", 3, 3, False, RAISE, APITimeoutError, False, False),
    ("connect-timeout", 3, 3, False, RAISE, APITimeoutError, True, False),
    # 429 / 503: Retry-After honoured in (0, MAX_RETRY_AFTER], else backoff
    ((429, {"retry-after": "2"}), 0, 3, False, RETRY, 2.0, False, True),
    ((429, {"retry-after-ms": "250"}), 1, 3, False, RETRY, 0.25, False, True),
    ((429, {"retry-after": str(C.MAX_RETRY_AFTER + 1)}), 1, 3, False, RETRY, backoff(1), False, True),
    ((503, {}), 2, 3, False, RETRY, backoff(2), False, True),
    ((503, {"retry-after": email.utils.formatdate(NOW + 4, usegmt=True)}), 0, 3, False, RETRY, 4.0, False, True),
    ((503, {"retry-after": "0"}), 0, 3, False, RETRY, backoff(0), False, True),
    # an answer never fails over, whatever servers are up
    ((503, {"retry-after": "1"}), 0, 3, True, RETRY, 1.0, False, True),
    # retries exhausted: the last status is raised
    ((503, {"retry-after": "1"}), 3, 3, False, RAISE, ServiceUnavailableError, False, True),
    ((429, {}), 0, 0, False, RAISE, RateLimitError, False, True),
    # not retried at all
    ((504, {"retry-after": "1"}), 0, 3, True, RAISE, GatewayTimeoutError, False, True),
    ((500, {}), 0, 3, False, RAISE, InternalServerError, False, True),
    ((502, {}), 0, 3, False, RAISE, InternalServerError, False, True),
    ((400, {}), 0, 3, False, RAISE, BadRequestError, False, True),
    ((404, {}), 0, 3, False, RAISE, APIStatusError, False, True),
    # success
    ((200, {}), 0, 3, False, RETURN, None, False, True),
    ((200, {}), 3, 3, False, RETURN, None, False, True),
]


def _outcome(kind):
    if kind == "connect":
        return {"exc": httpx.ConnectError("refused", request=REQ), "request": REQ}
    if kind == "read-timeout":
        return {"exc": httpx.ReadTimeout("slow", request=REQ), "request": REQ}
    if kind == "connect-timeout":
        return {"exc": httpx.ConnectTimeout("no route", request=REQ), "request": REQ}
    status, headers = kind
    return {"response": resp(status, headers)}


@pytest.mark.parametrize("kind, done, max_r, fail_over, action, expect, down, ok", CASES)
def test_decide_table(kind, done, max_r, fail_over, action, expect, down, ok):
    step = decide(retries_done=done, max_retries=max_r, can_fail_over=fail_over, rand=0.0, now=NOW, **_outcome(kind))
    assert step.action == action
    assert (step.server_down, step.server_ok) == (down, ok)
    if action == RETRY:
        assert step.delay == pytest.approx(expect, abs=1e-6) and step.error is None
    elif action == RAISE:
        assert type(step.error) is expect
        if isinstance(step.error, APIConnectionError):
            assert f"after {done + 1} tries" in str(step.error) and step.error.request is REQ
        else:
            assert step.error.status_code == kind[0] and step.error.problem["detail"] == f"d{kind[0]}"
    else:
        assert step.error is None and step.delay == 0.0


def test_decide_jitter_and_bad_calls():
    s = decide(retries_done=1, max_retries=3, response=resp(503), rand=1.0)
    assert s.delay == pytest.approx(backoff(1, 1.0))
    # not raising on status (readiness probe): any answer is returned, no retry of a 503
    s = decide(retries_done=0, max_retries=3, response=resp(503, {"retry-after": "5"}), raise_for_status=False)
    assert s.action == RETURN
    with pytest.raises(ValueError):
        decide(retries_done=0, max_retries=1)
    with pytest.raises(ValueError):
        decide(retries_done=0, max_retries=1, response=resp(200), exc=httpx.ConnectError("x"))


def test_gateway_timeout_error_in_the_tree():
    assert issubclass(GatewayTimeoutError, InternalServerError) and issubclass(GatewayTimeoutError, APIStatusError)
    assert GatewayTimeoutError.status_code == 504 and InternalServerError.status_code == 500
    assert not _retry.should_retry_status(504)
    assert 504 not in C.RETRY_STATUSES


# --- Attempts: one call's state across servers --------------------------------------------------------------------
def _connect_error():
    return httpx.ConnectError("refused", request=REQ)


def test_attempts_failover_order_across_servers(monkeypatch):
    monkeypatch.setattr(_retry, "_rand", lambda: 0.0)
    client = MapClient(["http://a", "http://b", "http://c"], transport=httpx.MockTransport(lambda r: None))
    a, b, c = client._servers
    call = Attempts(client, max_retries=5)
    order, delays = [], []
    for _ in range(3):  # a, b, c refuse in turn
        srv = call.next_server()
        order.append(srv.url)
        step = call.after_error(srv, REQ, _connect_error())
        assert step.action == RETRY
        delays.append(step.delay)
    assert order == ["http://a", "http://b", "http://c"]
    assert delays == [0.0, 0.0, backoff(2)]  # failover while another server is up, then backoff
    assert call.retries == 3 and all(s.failures == 1 for s in (a, b, c))
    srv = call.next_server()  # all cooling: the one that recovers first
    assert srv is a
    step = call.after_response(srv, resp(503, {"retry-after": "1"}))
    assert (step.action, step.delay) == (RETRY, 1.0)
    assert a.failures == 0 and a.down_until == 0.0  # an answer resets the server
    assert call.next_server() is a  # b and c still cooling
    assert call.after_response(a, resp(200)).action == RETURN
    assert call.retries == 4


def test_attempts_pinned_server_backs_off_and_never_moves(monkeypatch):
    monkeypatch.setattr(_retry, "_rand", lambda: 0.0)
    client = MapClient(["http://a", "http://b"], transport=httpx.MockTransport(lambda r: None))
    a, _ = client._servers
    call = Attempts(client, max_retries=2, server=a)
    delays = []
    for _ in range(2):
        assert call.next_server() is a
        delays.append(call.after_error(a, REQ, _connect_error()).delay)
    assert delays == [backoff(0), backoff(1)]
    assert call.next_server() is a
    last = call.after_error(a, REQ, _connect_error())
    assert last.action == RAISE and "after 3 tries" in str(last.error)
    assert a.failures == 3


def test_attempts_keep_the_request_id_and_client_default_retries():
    client = MapClient("http://a", max_retries=1, transport=httpx.MockTransport(lambda r: None))
    call = client._attempts()
    assert call.max_retries == 1 and len(call.request_id) == 32
    assert client._attempts(max_retries=0).max_retries == 0
    assert client._attempts().request_id != call.request_id


# --- both clients, one script -------------------------------------------------------------------------------------
def _calib():
    rig = nuscenes_rig()
    recs = {
        c: {
            "translation": v["sensor2ego"]["translation"],
            "rotation": v["sensor2ego"]["rotation"],
            "camera_intrinsic": v["intrinsics"],
        }
        for c, v in rig["cameras"].items()
    }
    return calibration_from_nuscenes(recs)


CALIB = _calib()
IMAGES = {c: np.full((8, 12, 3), 20 * i, np.uint8) for i, c in enumerate(CAMERA_ORDER)}


class Script:
    """A MockTransport handler playing a list of steps (status, (status, headers), an exception class or 'ok'),
    then 'ok'; it records (host, X-Retry-Count, X-Request-Id) of every request."""

    def __init__(self, steps):
        self.steps = list(steps)
        self.seen: list[tuple[str, str | None, str]] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.seen.append((request.url.host, request.headers.get("x-retry-count"), request.headers["x-request-id"]))
        step = self.steps.pop(0) if self.steps else "ok"
        if isinstance(step, dict):  # per host
            step = step.get(request.url.host, "ok")
        if step == "ok":
            return httpx.Response(200, json=fake_prediction("s1"))
        if isinstance(step, type) and issubclass(step, Exception):
            raise step("scripted", request=request)
        status, headers = step if isinstance(step, tuple) else (step, {})
        return resp(status, headers)


def run_sync(urls, steps, max_retries):
    script, sleeps = Script(steps), []
    c = MapClient(urls, max_retries=max_retries, transport=httpx.MockTransport(script))
    c._sleep = sleeps.append
    try:
        with c:
            out = c.predict(IMAGES, CALIB, sample_id="s1")
    except Exception as e:  # the outcome is compared
        out = e
    return script.seen, sleeps, out


def run_async(urls, steps, max_retries):
    script, sleeps = Script(steps), []

    async def fake_sleep(s):
        sleeps.append(s)

    async def go():
        async with AsyncMapClient(urls, max_retries=max_retries, transport=httpx.MockTransport(script)) as c:
            c._sleep = fake_sleep
            return await c.predict(IMAGES, CALIB, sample_id="s1")

    try:
        out = asyncio.run(go())
    except Exception as e:  # the outcome is compared
        out = e
    return script.seen, sleeps, out


SCENARIOS = {
    # a refuses -> at once to b; b 503 (Retry-After), 429 (retry-after-ms), then answers; a is cooling all along
    "failover-then-retry-after": (
        ["http://a", "http://b"],
        [httpx.ConnectError, (503, {"retry-after": "0.5"}), (429, {"retry-after-ms": "250"})],
        3,
        [("a", None), ("b", "1"), ("b", "2"), ("b", "3")],
        [0.0, 0.5, 0.25],
        "ok",
    ),
    "timeout-then-success": (["http://a"], [httpx.ReadTimeout], 2, [("a", None), ("a", "1")], [backoff(0, 0.5)], "ok"),
    "all-refuse-exhausted": (
        ["http://a", "http://b"],
        [httpx.ConnectError] * 4,
        3,
        [("a", None), ("b", "1"), ("a", "2"), ("b", "3")],
        [0.0, backoff(1, 0.5), backoff(2, 0.5)],
        APIConnectionError,
    ),
    "503-exhausted": (
        ["http://a"],
        [503, 503, 503],
        2,
        [("a", None), ("a", "1"), ("a", "2")],
        [backoff(0, 0.5), backoff(1, 0.5)],
        ServiceUnavailableError,
    ),
    "504-not-retried": (
        ["http://a", "http://b"],
        [(504, {"retry-after": "1"})],
        3,
        [("a", None)],
        [],
        GatewayTimeoutError,
    ),
    "400-not-retried": (["http://a"], [400], 3, [("a", None)], [], BadRequestError),
    "500-not-retried": (["http://a"], [500], 3, [("a", None)], [], InternalServerError),
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_sync_and_async_make_the_same_attempts(name, monkeypatch):
    monkeypatch.setattr(_retry, "_rand", lambda: 0.5)
    urls, steps, max_r, tries, sleeps, outcome = SCENARIOS[name]
    results = [run_sync(urls, steps, max_r), run_async(urls, steps, max_r)]
    for seen, slept, out in results:
        assert [(h, n) for h, n, _ in seen] == tries
        assert len({rid for _, _, rid in seen}) == 1  # one request id per call, kept across its retries
        assert slept == pytest.approx(sleeps)
        if outcome == "ok":
            assert out.sample_id == "s1" and out.server == "http://" + tries[-1][0]
        else:
            assert type(out) is outcome
    (s_seen, s_slept, s_out), (a_seen, a_slept, a_out) = results
    assert [x[:2] for x in s_seen] == [x[:2] for x in a_seen] and s_slept == a_slept
    if outcome != "ok":
        assert str(s_out) == str(a_out)


def test_504_is_a_gateway_timeout_error_for_both_clients():
    for run in (run_sync, run_async):
        seen, slept, err = run(["http://a"], [(504, {"x-request-id": "srv"})], 3)
        assert isinstance(err, GatewayTimeoutError) and isinstance(err, InternalServerError)
        assert err.status_code == 504 and err.problem["detail"] == "d504" and err.request_id == "srv"
        assert len(seen) == 1 and slept == []
        assert "HTTP 504" in str(err)
