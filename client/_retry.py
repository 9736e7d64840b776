"""The client's retry and failover decision, in one place: `MapClient` and `AsyncMapClient` run the same loop
(pick a server, send, ask `Attempts.after_response` / `Attempts.after_error` what to do, sleep) and differ only in
how they send and sleep.

Policy (numbers in `_constants.py`):

- a 2xx answer is returned; so is any answer when the caller asked not to raise (`ready()`);
- 429 and 503 are retried while retries are left, after the server's `Retry-After` (`retry-after-ms`,
  delta-seconds or an HTTP-date) when it lies in (0, MAX_RETRY_AFTER], else after capped exponential backoff with
  jitter; every other status (4xx, 500, 502, 504, ...) raises its typed `APIStatusError` at once (a 504 is the
  service saying the call's own deadline passed: see `GatewayTimeoutError`);
- a connection error or timeout (any `httpx.TransportError`) is retried while retries are left. When it says the
  server is not there (refused, reset, DNS, connect timeout) that server cools down (skipped by round robin for
  SERVER_COOLDOWN seconds, doubling per consecutive failure). The next try goes at once to another server when one
  is not cooling down (failover), else after backoff; a call pinned to one server always backs off;
- when no retry is left the last error is raised: the status error of the last answer, or `APITimeoutError` /
  `APIConnectionError` naming the number of tries;
- every answer (whatever its status) resets its server's failure count.

`decide` is the pure core (an outcome and a few facts in, a `Step` out); `Attempts` holds one call's state (its
request id, the retry count, the client's servers) around it.
"""

from __future__ import annotations

import email.utils
import random
import time
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC
from typing import TYPE_CHECKING

import httpx

from scalablemap.client import _constants as C
from scalablemap.client._errors import APIConnectionError, APITimeoutError, MapClientError, make_status_error

if TYPE_CHECKING:  # pragma: no cover
    from scalablemap.client._base import BaseMapClient, _Server

# The jitter source (tests replace it to compare delays exactly).
_rand = random.random

# Connection-level failures that say the server is not there (vs. a slow answer): the server cools down.
SERVER_DOWN_ERRORS: tuple[type[Exception], ...] = (
    httpx.ConnectError,
    httpx.ConnectTimeout,
    httpx.RemoteProtocolError,
    httpx.ReadError,
    httpx.WriteError,
    httpx.NetworkError,
)


# --- the pieces ---------------------------------------------------------------------------------------------------
def should_retry_status(status_code: int) -> bool:
    """Whether an answer with this status is worth another try: 429 and 503 only (`_constants.RETRY_STATUSES`)."""
    return status_code in C.RETRY_STATUSES


def is_server_down(exc: BaseException) -> bool:
    """Whether a transport error says the server is not there (it then cools down), rather than being slow."""
    return isinstance(exc, SERVER_DOWN_ERRORS)


def parse_retry_after(headers: Mapping[str, str] | None, now: float | None = None) -> float | None:
    """Seconds to wait from `retry-after-ms`, or `Retry-After` as delta-seconds or an HTTP-date; None if absent or
    unparseable. `now` (Unix time) is the reference of an HTTP-date."""
    if not headers:
        return None
    ms = headers.get("retry-after-ms")
    if ms is not None:
        try:
            return float(ms) / 1000.0
        except ValueError:
            pass
    ra = headers.get("retry-after")
    if ra is None:
        return None
    ra = ra.strip()
    try:
        return float(ra)
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(ra)
    except (TypeError, ValueError, IndexError):
        return None
    if when is None:
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    now = time.time() if now is None else now
    return when.timestamp() - now


def retry_delay(
    retries_done: int,
    headers: Mapping[str, str] | None = None,
    *,
    rand: float | None = None,
    now: float | None = None,
) -> float:
    """Seconds to sleep before retry number `retries_done + 1`: the server's Retry-After when it lies in
    (0, MAX_RETRY_AFTER], else INITIAL_RETRY_DELAY * 2**retries_done capped at MAX_RETRY_DELAY, times a jitter
    factor 1 - RETRY_JITTER * rand (rand uniform in [0, 1], drawn when not given)."""
    retry_after = parse_retry_after(headers, now=now)
    if retry_after is not None and 0 < retry_after <= C.MAX_RETRY_AFTER:
        return retry_after
    delay = min(C.INITIAL_RETRY_DELAY * (2.0**retries_done), C.MAX_RETRY_DELAY)
    r = _rand() if rand is None else rand
    return delay * (1.0 - C.RETRY_JITTER * r)


def connection_error(exc: BaseException, request: httpx.Request, tries: int) -> APIConnectionError:
    """The error raised when the last try got no answer: `APITimeoutError` for a timeout, else
    `APIConnectionError`."""
    where = f"{request.method} {request.url}"
    if isinstance(exc, httpx.TimeoutException):
        return APITimeoutError(f"request timed out after {tries} tries ({where}): {exc!r}", request=request)
    return APIConnectionError(f"connection failed after {tries} tries ({where}): {exc!r}", request=request)


# --- the decision -------------------------------------------------------------------------------------------------
RETURN = "return"
RETRY = "retry"
RAISE = "raise"


@dataclass(frozen=True)
class Step:
    """What the send loop does after one try.

    action: RETURN the response, RETRY after sleeping `delay` seconds, or RAISE `error`.
    server_down: the server that was tried failed at the connection level and must cool down.
    server_ok: the server answered (any status); its failure count is reset.
    """

    action: str
    delay: float = 0.0
    error: MapClientError | None = None
    server_down: bool = False
    server_ok: bool = False


def decide(
    *,
    retries_done: int,
    max_retries: int,
    response: httpx.Response | None = None,
    exc: BaseException | None = None,
    request: httpx.Request | None = None,
    raise_for_status: bool = True,
    can_fail_over: bool = False,
    rand: float | None = None,
    now: float | None = None,
) -> Step:
    """The decision after one try, from its outcome: `response` (an answer) or `exc` (an `httpx.TransportError`,
    with the `request` it was for). `retries_done` retries were made before this try, `max_retries` are allowed.
    `can_fail_over`: another server is available for the next try (and the call is not pinned to one server).
    `rand` / `now` fix the jitter draw and the clock of an HTTP-date `Retry-After` (drawn / read when not given).
    """
    if (response is None) == (exc is None):
        raise ValueError("decide() needs exactly one of response and exc")
    can_retry = retries_done < max_retries
    if exc is not None:
        down = is_server_down(exc)
        if not can_retry:
            if request is None:
                raise ValueError("decide() needs the request of a failed try")
            return Step(RAISE, error=connection_error(exc, request, retries_done + 1), server_down=down)
        delay = 0.0 if can_fail_over else retry_delay(retries_done, rand=rand, now=now)
        return Step(RETRY, delay=delay, server_down=down)
    if response.is_success or not raise_for_status:
        return Step(RETURN, server_ok=True)
    if can_retry and should_retry_status(response.status_code):
        return Step(RETRY, delay=retry_delay(retries_done, response.headers, rand=rand, now=now), server_ok=True)
    return Step(RAISE, error=make_status_error(response), server_ok=True)


class Attempts:
    """The retry and failover state of one call: its request id (kept across retries), the retries made so far, and
    the client's servers. The send loop calls `next_server()` before each try and `after_response()` or
    `after_error()` after it; both apply the step's server bookkeeping and count the retry.

    `server` pins the call to one server (no round robin, no failover); `max_retries` overrides the client's.
    """

    def __init__(
        self,
        client: BaseMapClient,
        *,
        max_retries: int | None = None,
        server: _Server | None = None,
        raise_for_status: bool = True,
        request_id: str | None = None,
    ):
        self.client = client
        self.max_retries = client.max_retries if max_retries is None else int(max_retries)
        self.pinned = server
        self.raise_for_status = raise_for_status
        self.request_id = request_id or client._new_request_id()
        self.retries = 0

    def next_server(self) -> _Server:
        """The server of the next try: the pinned one, else the client's round robin that skips cooling servers."""
        return self.pinned or self.client._pick_server()

    def after_response(self, server: _Server, response: httpx.Response) -> Step:
        step = decide(
            retries_done=self.retries,
            max_retries=self.max_retries,
            response=response,
            raise_for_status=self.raise_for_status,
        )
        return self._apply(server, step)

    def after_error(self, server: _Server, request: httpx.Request, exc: BaseException) -> Step:
        # Whether another server is up does not depend on this one, so asking before marking it down is the same.
        can_fail_over = self.pinned is None and self.client._other_server_available(server)
        step = decide(
            retries_done=self.retries,
            max_retries=self.max_retries,
            exc=exc,
            request=request,
            can_fail_over=can_fail_over,
        )
        return self._apply(server, step)

    def _apply(self, server: _Server, step: Step) -> Step:
        if step.server_down:
            self.client._server_failed(server)
        if step.server_ok:
            self.client._server_ok(server)
        if step.action == RETRY:
            self.retries += 1
        return step


__all__ = [
    "RAISE",
    "RETRY",
    "RETURN",
    "Attempts",
    "Step",
    "connection_error",
    "decide",
    "is_server_down",
    "parse_retry_after",
    "retry_delay",
    "should_retry_status",
]
