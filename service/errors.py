"""RFC 9457 problem details (application/problem+json) for every error the service returns.

Body: {type, title, status, detail, instance, request_id, errors: [{field, message}]}. `field` names the
offending input: a multipart part (`CAM_FRONT`, `calibration`), a path inside the calibration JSON
(`calibration.cameras.CAM_BACK.intrinsics`), a query parameter (`query.score_threshold`), a header
(`header.X-Request-Timeout-Ms`) or `body`.
"""

from __future__ import annotations

import logging
from typing import Iterable, Optional

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

log = logging.getLogger("scalablemap.service")

PROBLEM_TYPE_BASE = "https://scalablemap.dev/problems/"
PROBLEM_MEDIA_TYPE = "application/problem+json"

_TITLES = {
    400: "Bad Request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not Found",
    405: "Method Not Allowed",
    406: "Not Acceptable",
    408: "Request Timeout",
    413: "Content Too Large",
    415: "Unsupported Media Type",
    422: "Unprocessable Content",
    500: "Internal Server Error",
    503: "Service Unavailable",
    504: "Gateway Timeout",
}


class ProblemError(Exception):
    """Raise anywhere in a request to answer with a problem+json body."""

    def __init__(
        self,
        status: int,
        slug: str,
        detail: str,
        errors: Optional[Iterable[dict]] = None,
        headers: Optional[dict] = None,
        title: Optional[str] = None,
    ):
        self.status = status
        self.slug = slug
        self.detail = detail
        self.errors = list(errors or [])
        self.headers = dict(headers or {})
        self.title = title or _TITLES.get(status, "Error")
        super().__init__(detail)


def field_error(field: str, message: str) -> dict:
    return {"field": field, "message": message}


def problem_body(
    status: int,
    slug: str,
    detail: str,
    instance: str = "",
    errors: Optional[list] = None,
    title: Optional[str] = None,
    request_id: Optional[str] = None,
) -> bytes:
    body = {
        "type": PROBLEM_TYPE_BASE + slug,
        "title": title or _TITLES.get(status, "Error"),
        "status": status,
        "detail": detail,
        "instance": instance,
    }
    if request_id:
        body["request_id"] = request_id
    body["errors"] = errors or []
    return orjson.dumps(body)


def problem_response(
    status: int,
    slug: str,
    detail: str,
    request: Optional[Request] = None,
    errors: Optional[list] = None,
    headers: Optional[dict] = None,
    title: Optional[str] = None,
) -> Response:
    instance = request.url.path if request is not None else ""
    rid = getattr(request.state, "request_id", None) if request is not None else None
    return Response(
        problem_body(status, slug, detail, instance, errors, title, rid),
        status_code=status,
        media_type=PROBLEM_MEDIA_TYPE,
        headers=headers,
    )


def _loc_to_field(loc) -> str:
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("query", "header", "path", "cookie"):
        return ".".join(parts)
    if parts and parts[0] == "body":
        return ".".join(parts) if len(parts) > 1 else "body"
    return ".".join(parts) or "request"


def pydantic_errors(errors, prefix: str = "") -> list[dict]:
    """pydantic / FastAPI error dicts -> [{field, message}] with dotted field paths."""
    out = []
    for e in errors:
        loc = list(e.get("loc", ()))
        field = _loc_to_field(loc) if not prefix else ".".join([prefix] + [str(p) for p in loc])
        msg = str(e.get("msg", "invalid value"))
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        out.append(field_error(field, msg))
    return out


def install_handlers(app: FastAPI) -> None:
    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError):
        return problem_response(exc.status, exc.slug, exc.detail, request, exc.errors, exc.headers, exc.title)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = pydantic_errors(exc.errors())
        fields = ", ".join(e["field"] for e in errors)
        return problem_response(422, "validation-error", f"invalid request parameter(s): {fields}", request, errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        slug = {404: "not-found", 405: "method-not-allowed"}.get(exc.status_code, "http-error")
        return problem_response(
            exc.status_code, slug, str(exc.detail), request, headers=getattr(exc, "headers", None)
        )

    @app.exception_handler(Exception)
    async def _unhandled(request: Request, exc: Exception):  # pragma: no cover - defensive
        log.exception("unhandled error")
        return problem_response(500, "internal-error", "internal server error", request)


__all__ = [
    "PROBLEM_MEDIA_TYPE",
    "ProblemError",
    "field_error",
    "install_handlers",
    "problem_body",
    "problem_response",
    "pydantic_errors",
]
