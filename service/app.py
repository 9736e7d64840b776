"""The FastAPI application: `create_app(settings, predictor_factory=None)`.

Routes, one router per concern (this module builds the app, its middleware and lifespan; it holds no route):
- POST /v1/predict (service/predict.py);
- GET /healthz (liveness) and GET /readyz (readiness) (service/routes/health.py);
- GET /metrics (Prometheus, service/routes/metrics.py);
- GET /v1/model and GET / (service/routes/info.py);
- the Open Inference Protocol v2 (service/routes/v2.py): GET /v2, its probes GET /v2/health/live and GET
  /v2/health/ready, and GET /v2/models/{name}, GET .../ready and POST .../infer (also under
  /v2/models/{name}/versions/{version});
- GET /docs and /openapi.json (FastAPI).

`UploadAdmissionMiddleware` (service/admission.py) admits prediction uploads when they arrive (503 when the upload
budget is full) and times their bodies (408). With `api_keys` set, `AuthMiddleware` (service/deps.py) protects every
route except the four probes (`PUBLIC_PATHS`: /healthz, /readyz, /v2/health/live, /v2/health/ready), and the
OpenAPI document names the bearer scheme. With OTEL_* asking for traces (and the [otel] extra installed),
`TracingMiddleware` (service/tracing.py), outermost, gives each request its OpenTelemetry server span; otherwise it
is not added.

The model loads in a background thread started by the lifespan, so the socket is bound (and /healthz
answers) while weights load and warm up; /readyz is 503 until then. All outputs are in the nuScenes ego
frame (x forward, y left, z up, metres, origin at the rear axle on the ground).
"""

from __future__ import annotations

import logging
import re
import time
import uuid
from collections.abc import Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI

from scalablemap import __version__

from .admission import UploadAdmissionMiddleware
from .config import Settings
from .contract import add_components
from .deps import AuthMiddleware, bearer_declaration
from .errors import install_handlers
from .logs import request_id_var
from .metrics import Metrics
from .parsing import Limits
from .predict import predict_router
from .protocol import Predictor
from .routes import JSONResponse, health, info, v2
from .routes import metrics as metrics_routes
from .runtime import Runtime
from .tracing import TracingMiddleware, tracing_from_environment

log = logging.getLogger("scalablemap.service")
access_log = logging.getLogger("scalablemap.access")

_ROUTES = {"/v1/predict", "/v1/model", "/healthz", "/readyz", "/metrics", "/docs", "/openapi.json", "/"}
_RID_OK = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")


class RequestContextMiddleware:
    """Pure ASGI: request id (honour X-Request-Id or make one, echo it), timing, metrics, access log."""

    def __init__(self, app, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        rid = None
        for k, v in scope.get("headers", ()):
            if k == b"x-request-id":
                cand = v.decode("latin-1")
                if _RID_OK.match(cand):
                    rid = cand
                break
        rid = rid or uuid.uuid4().hex
        state = scope.setdefault("state", {})
        state["request_id"] = rid
        state["t_start"] = t0
        state["t_mono"] = time.monotonic()
        token = request_id_var.set(rid)
        status_holder = [500]
        rid_b = rid.encode()

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status_holder[0] = message["status"]
                message.setdefault("headers", [])
                message["headers"] = list(message["headers"]) + [(b"x-request-id", rid_b)]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            dt = time.perf_counter() - t0
            path = scope.get("path", "")
            route = path if path in _ROUTES else (v2.route_label(path) or "other")
            status = status_holder[0]
            self.metrics.requests.labels(route, scope.get("method", "?"), str(status)).inc()
            self.metrics.request_latency.labels(route).observe(dt)
            if route not in ("/healthz", "/readyz", "/metrics"):
                access_log.info(
                    "%s %s %d",
                    scope.get("method"),
                    path,
                    status,
                    extra={
                        "method": scope.get("method"),
                        "path": path,
                        "status": status,
                        "duration_ms": round(dt * 1e3, 3),
                        "request_id": rid,
                    },
                )
            request_id_var.reset(token)


def _include_routers(app: FastAPI, settings: Settings) -> None:
    """The routers, one per concern; with keys, the protected ones declare the bearer scheme in the OpenAPI
    document (named only when it is enforced)."""
    predict = predict_router(app.state.limits, settings.max_request_timeout_ms)
    protected = bearer_declaration() if settings.api_keys else {}
    for router, declared in (
        (predict, protected),
        (health.router, {}),
        (metrics_routes.router, protected),
        (info.router, protected),
        (v2.router, {}),  # the Open Inference Protocol (service/routes/v2.py): not in the OpenAPI document
    ):
        app.include_router(router, **declared)


def create_app(
    settings: Settings | None = None, predictor_factory: Callable[[Settings], Predictor] | None = None
) -> FastAPI:
    """Build the app. `predictor_factory(settings) -> predictor` is the test seam (default: the real model)."""
    settings = settings or Settings()
    metrics = Metrics(settings.max_batch_size)
    runtime = Runtime(settings, metrics, predictor_factory)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        runtime.start_loading()  # background thread: the socket binds now, readiness follows the load
        try:
            yield
        finally:
            runtime.close()

    app = FastAPI(
        title="ScalableMap Serve",
        version=__version__,
        description="Vectorized HD-map construction from six surround-view cameras (ScalableMap, CoRL 2023). "
        "Every coordinate is in the nuScenes ego frame: x forward, y left, z up, metres, origin at the rear "
        "axle on the ground.",
        lifespan=lifespan,
        default_response_class=JSONResponse,
        root_path=settings.root_path,
    )
    app.state.runtime = runtime
    app.state.metrics = metrics
    app.state.limits = Limits.from_settings(settings)

    install_handlers(app)
    # innermost: uploads are admitted (and their bodies timed) after the auth check, before any body byte is read
    app.add_middleware(UploadAdmissionMiddleware, runtime=runtime)
    if settings.api_keys:  # every route but /healthz and /readyz needs a key (checked before the body is read)
        app.add_middleware(AuthMiddleware, keys=settings.api_keys, metrics=metrics)
    app.add_middleware(RequestContextMiddleware, metrics=metrics)
    tracing = tracing_from_environment()  # OTEL_* (service/tracing.py); None: off, no middleware, no import
    if tracing is not None:  # outermost: the server span covers the whole request, its ids are in every log line
        app.add_middleware(TracingMiddleware, tracing=tracing)
        runtime.tracing = tracing.summary()
    _include_routers(app, settings)
    _base_openapi = app.openapi

    def _openapi() -> dict:
        """FastAPI's document of the routes' declared facts (service/contract.py), the schemas they name by
        reference only, and with keys the bearer scheme (named only when it is enforced); built once."""
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = add_components(_base_openapi())
        app.openapi_schema = schema
        return schema

    app.openapi = _openapi

    return app


__all__ = ["create_app"]
