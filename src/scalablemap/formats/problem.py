"""The error body of every non-2xx answer: RFC 9457 problem details, `application/problem+json`.

Shape (members in this order): `{type, title, status, detail, instance, request_id (when known), errors,
errors_total (only when errors were left off)}`, where `type` is `https://scalablemap.dev/problems/<slug>` and
`errors` is a list of at most MAX_ERRORS (20) `{field, message}`. `field` names the
offending input: a multipart part (`CAM_FRONT`, `calibration`), a path inside the calibration JSON
(`calibration.cameras.CAM_BACK.intrinsics`), a query parameter (`query.score_threshold`), a header
(`header.X-Request-Timeout-Ms`) or `body`.

Built here for the service and the client's stand-in server, read here for the client (`parse_problem`).
Standard library only (orjson, when installed, only for `problem_bytes`'s exact service bytes).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any

PROBLEM_TYPE_BASE = "https://scalablemap.dev/problems/"
PROBLEM_MEDIA_TYPE = "application/problem+json"
MAX_ERRORS = 20
"""A body lists the first MAX_ERRORS entries of `errors`; when there were more, `errors_total` (after `errors`)
says how many (so a request of 20,000 bad parts or keys gets a small answer)."""

TITLES = {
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


def title_for(status: int) -> str:
    return TITLES.get(status, "Error")


def field_error(field: str, message: str) -> dict:
    """One entry of `errors`."""
    return {"field": field, "message": message}


def _loc_to_field(loc) -> str:
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("query", "header", "path", "cookie"):
        return ".".join(parts)
    if parts and parts[0] == "body":
        return ".".join(parts) if len(parts) > 1 else "body"
    return ".".join(parts) or "request"


def pydantic_errors(errors: Iterable[dict], prefix: str = "") -> list[dict]:
    """pydantic / FastAPI error dicts -> [{field, message}] with dotted field paths (`prefix.` + the location when
    a prefix is given, e.g. `calibration`)."""
    out = []
    for e in errors:
        loc = list(e.get("loc", ()))
        ctx = e.get("ctx")
        if isinstance(ctx, dict) and isinstance(ctx.get("path"), tuple):  # a path below the field (schema bounds)
            loc += list(ctx["path"])
        field = _loc_to_field(loc) if not prefix else ".".join([prefix] + [str(p) for p in loc])
        msg = str(e.get("msg", "invalid value"))
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        out.append(field_error(field, msg))
    return out


def problem_document(
    status: int,
    slug: str,
    detail: str,
    instance: str = "",
    errors: list | None = None,
    title: str | None = None,
    request_id: str | None = None,
) -> dict:
    """The problem body as a dict, members in the wire order."""
    body: dict[str, Any] = {
        "type": PROBLEM_TYPE_BASE + slug,
        "title": title or title_for(status),
        "status": status,
        "detail": detail,
        "instance": instance,
    }
    if request_id:
        body["request_id"] = request_id
    errors = errors or []
    body["errors"] = errors[:MAX_ERRORS]
    if len(errors) > MAX_ERRORS:
        body["errors_total"] = len(errors)
    return body


def problem_bytes(
    status: int,
    slug: str,
    detail: str,
    instance: str = "",
    errors: list | None = None,
    title: str | None = None,
    request_id: str | None = None,
) -> bytes:
    """The body's bytes (orjson when installed, as the service sends them; compact stdlib JSON otherwise)."""
    doc = problem_document(status, slug, detail, instance, errors, title, request_id)
    try:
        import orjson
    except ImportError:  # the client-only install: same document, stdlib encoder
        return json.dumps(doc, ensure_ascii=False, separators=(",", ":")).encode("utf-8")
    return orjson.dumps(doc)


def parse_problem(body: bytes) -> dict:
    """A non-2xx body -> the problem dict. Empty -> {}; not JSON -> {"detail": the first 500 bytes as text};
    JSON that is not an object -> {"detail": that value}."""
    if not body:
        return {}
    try:
        doc: Any = json.loads(body)
    except (ValueError, UnicodeDecodeError):
        return {"detail": body[:500].decode("utf-8", "replace")}
    return doc if isinstance(doc, dict) else {"detail": doc}


def problem_errors(problem: dict) -> list:
    """The `errors` member of a parsed problem as a list (a single entry is wrapped, a missing one is [])."""
    errs = problem.get("errors")
    return list(errs) if isinstance(errs, list) else ([] if errs is None else [errs])


__all__ = [
    "MAX_ERRORS",
    "PROBLEM_MEDIA_TYPE",
    "PROBLEM_TYPE_BASE",
    "TITLES",
    "field_error",
    "parse_problem",
    "problem_bytes",
    "problem_document",
    "problem_errors",
    "pydantic_errors",
    "title_for",
]
