"""FastAPI dependency aliases (the full-stack-fastapi-template pattern).

`PredictorDep` is the seam for tests: `app.dependency_overrides[get_predictor] = lambda: fake` makes the
prediction route (and its batch) use `fake`, a `scalablemap.service.protocol.Predictor` (as
`scalablemap.service.testing.FakePredictor` is).
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request

from .config import Settings
from .errors import ProblemError, field_error
from .protocol import Predictor
from .runtime import Runtime


def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


def get_settings(request: Request) -> Settings:
    return request.app.state.runtime.settings


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


def get_predictor(runtime: RuntimeDep) -> Predictor:
    """The loaded predictor, or 503 (with Retry-After) while loading, warming, failed."""
    ok, reason = runtime.readiness()
    if runtime.predictor is None or (not ok and reason != "draining"):
        runtime.metrics.rejected.labels("not_ready").inc()
        raise ProblemError(503, "not-ready", f"the model is not ready: {reason}", headers={"Retry-After": "5"})
    return runtime.predictor


PredictorDep = Annotated[Predictor, Depends(get_predictor)]


def require_api_key(request: Request, settings: SettingsDep) -> None:
    """Bearer-token check against `settings.api_keys` (no-op when empty); constant-time comparison."""
    keys = settings.api_keys
    if not keys:
        return
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    ok = False
    if scheme.lower() == "bearer" and token:
        tok = token.strip().encode()
        for k in keys:  # compare against every key: no early exit
            ok |= hmac.compare_digest(tok, k.encode())
    if not ok:
        request.app.state.runtime.metrics.rejected.labels("unauthorized").inc()
        raise ProblemError(
            401,
            "unauthorized",
            "a valid API key is required (Authorization: Bearer <key>)",
            [field_error("header.Authorization", "missing or invalid bearer token")],
            headers={"WWW-Authenticate": 'Bearer realm="scalablemap"'},
        )


AuthDep = Annotated[None, Depends(require_api_key)]

__all__ = [
    "AuthDep",
    "PredictorDep",
    "RuntimeDep",
    "SettingsDep",
    "get_predictor",
    "get_runtime",
    "get_settings",
    "require_api_key",
]
