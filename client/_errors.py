"""The client's exceptions. Every error the client raises is a `MapClientError`::

    MapClientError                      base class
    ├── InvalidInputError               bad images / calibration / options, detected before sending (a ValueError)
    ├── APIConnectionError              no HTTP response (refused, reset, DNS, TLS) after every retry and server
    │   └── APITimeoutError             the last try timed out
    ├── APIResponseValidationError      a 2xx response that is not a valid prediction / health document
    └── APIStatusError                  a non-2xx response (.status_code, .response, .problem, .errors, .request_id)
        ├── BadRequestError             400
        ├── AuthenticationError         401, 403
        ├── PayloadTooLargeError        413
        ├── UnsupportedMediaTypeError   415
        ├── UnprocessableEntityError    422
        ├── RateLimitError              429 (after retries)
        ├── InternalServerError         500 and other 5xx not listed here
        │   └── GatewayTimeoutError     504 (not retried)
        └── ServiceUnavailableError     503 (after retries)

`problem` is the server's RFC 9457 problem+json body as a dict (empty when the body was not JSON); `errors` its
`errors` member (field-level validation errors) or an empty list.

`GatewayTimeoutError` subclasses `InternalServerError` because a 504 raised `InternalServerError` before it had its
own class: `except InternalServerError` keeps catching it. Which statuses are retried is `_retry.py`'s business.
"""

from __future__ import annotations

import httpx

from scalablemap.formats.problem import parse_problem, problem_errors


class MapClientError(Exception):
    """Base class of every exception raised by scalablemap.client."""


class InvalidInputError(MapClientError, ValueError):
    """The call's arguments cannot be sent (unknown camera, undecodable image, bad calibration, ...)."""


class APIConnectionError(MapClientError):
    def __init__(self, message: str = "connection error", *, request: httpx.Request | None = None):
        super().__init__(message)
        self.request = request


class APITimeoutError(APIConnectionError):
    def __init__(self, message: str = "request timed out", *, request: httpx.Request | None = None):
        super().__init__(message, request=request)


class APIResponseValidationError(MapClientError):
    def __init__(self, message: str, *, response: httpx.Response | None = None):
        super().__init__(message)
        self.response = response


class APIStatusError(MapClientError):
    """A non-2xx answer. `problem` holds the problem+json body (dict), `errors` its field errors (list)."""

    status_code: int

    def __init__(self, message: str, *, response: httpx.Response, problem: dict | None = None):
        super().__init__(message)
        self.response = response
        self.status_code = response.status_code
        self.problem: dict = dict(problem or {})
        self.errors: list = problem_errors(self.problem)
        self.request_id: str | None = response.headers.get("x-request-id") or self.problem.get("request_id")


class BadRequestError(APIStatusError):
    status_code = 400


class AuthenticationError(APIStatusError):
    status_code = 401


class PayloadTooLargeError(APIStatusError):
    status_code = 413


class UnsupportedMediaTypeError(APIStatusError):
    status_code = 415


class UnprocessableEntityError(APIStatusError):
    status_code = 422


class RateLimitError(APIStatusError):
    status_code = 429


class InternalServerError(APIStatusError):
    status_code = 500


class GatewayTimeoutError(InternalServerError):
    """504: the service's `deadline-exceeded` (the call's `X-Request-Timeout-Ms`, i.e. its per-try timeout, passed
    while the request was queued, so it never reached the model), or a proxy in front of it that gave up waiting.

    Raised at once, not retried, as 500 and 502 are: another try would send the same deadline into the same
    backlog, and an overloaded service already answers 503 with `Retry-After` (which is retried) when it sees the
    deadline cannot be met. Retry later or with a longer timeout. A subclass of `InternalServerError`, which 504
    raised before this class existed."""

    status_code = 504


class ServiceUnavailableError(APIStatusError):
    status_code = 503


_BY_STATUS: dict[int, type[APIStatusError]] = {
    400: BadRequestError,
    401: AuthenticationError,
    403: AuthenticationError,
    413: PayloadTooLargeError,
    415: UnsupportedMediaTypeError,
    422: UnprocessableEntityError,
    429: RateLimitError,
    503: ServiceUnavailableError,
    504: GatewayTimeoutError,
}


def _parse_problem(response: httpx.Response) -> dict:
    try:
        body = response.content
    except httpx.ResponseNotRead:  # pragma: no cover - we always read
        return {}
    return parse_problem(body)


def make_status_error(response: httpx.Response) -> APIStatusError:
    """The exception for a non-2xx response, with its problem+json detail attached."""
    problem = _parse_problem(response)
    code = response.status_code
    cls = _BY_STATUS.get(code) or (InternalServerError if code >= 500 else APIStatusError)
    title = problem.get("title") or response.reason_phrase or "error"
    detail = problem.get("detail")
    msg = f"HTTP {code} {title}" + (f": {detail}" if detail and detail != title else "")
    msg += f" ({response.request.method} {response.request.url})"
    return cls(msg, response=response, problem=problem)


__all__ = [
    "APIConnectionError",
    "APIResponseValidationError",
    "APIStatusError",
    "APITimeoutError",
    "AuthenticationError",
    "BadRequestError",
    "GatewayTimeoutError",
    "InternalServerError",
    "InvalidInputError",
    "MapClientError",
    "PayloadTooLargeError",
    "RateLimitError",
    "ServiceUnavailableError",
    "UnprocessableEntityError",
    "UnsupportedMediaTypeError",
    "make_status_error",
]
