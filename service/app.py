"""The FastAPI application: `create_app(settings, predictor_factory=None)`.

Routes: POST /v1/predict (service/predict.py), GET /v1/model, GET /healthz (liveness), GET /readyz
(readiness), GET /metrics (Prometheus), GET /docs and /openapi.json.

The model loads in a background thread started by the lifespan, so the socket is bound (and /healthz
answers) while weights load and warm up; /readyz is 503 until then. All outputs are in the nuScenes ego
frame (x forward, y left, z up, metres, origin at the rear axle on the ground).
"""

from __future__ import annotations

import logging
import re
import time
import uuid
from contextlib import asynccontextmanager
from typing import Callable, Optional

import orjson
from fastapi import FastAPI
from starlette.responses import Response

from scalablemap import __version__
from scalablemap.geometry import EGO_FRAME

from .config import Settings
from .deps import PredictorDep, RuntimeDep
from .errors import install_handlers
from .logs import request_id_var
from .metrics import Metrics
from .parsing import Limits
from .predict import router as predict_router
from .runtime import Runtime

log = logging.getLogger("scalablemap.service")
access_log = logging.getLogger("scalablemap.access")

_ROUTES = {"/v1/predict", "/v1/model", "/healthz", "/readyz", "/metrics", "/docs", "/openapi.json", "/"}
_RID_OK = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")


class JSONResponse(Response):
    media_type = "application/json"

    def render(self, content) -> bytes:
        return orjson.dumps(content)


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
            route = path if path in _ROUTES else "other"
            status = status_holder[0]
            self.metrics.requests.labels(route, scope.get("method", "?"), str(status)).inc()
            self.metrics.request_latency.labels(route).observe(dt)
            if route not in ("/healthz", "/readyz", "/metrics"):
                access_log.info(
                    "%s %s %d", scope.get("method"), path, status,
                    extra={"method": scope.get("method"), "path": path, "status": status,
                           "duration_ms": round(dt * 1e3, 3), "request_id": rid},
                )
            request_id_var.reset(token)


def create_app(settings: Optional[Settings] = None, predictor_factory: Optional[Callable] = None) -> FastAPI:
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

    def model_member(predictor) -> dict:
        """The `model` foreign member of a prediction (cached per predictor object)."""
        cache = app.state.__dict__.setdefault("_model_member", {})
        key = id(predictor)
        if key not in cache:
            info = runtime.model_info if predictor is runtime.predictor else dict(predictor.info())
            cache[key] = {
                "preset": info.get("preset"),
                "checkpoint_sha256": info.get("checkpoint_sha256"),
                "weights": info.get("weights", "checkpoint"),
                "config_sha256": info.get("config_sha256"),
                "version": __version__,
            }
        return cache[key]

    app.state.model_member = model_member
    install_handlers(app)
    app.add_middleware(RequestContextMiddleware, metrics=metrics)
    app.include_router(predict_router)

    @app.get("/healthz", summary="Liveness (cheap, never blocked by the model)")
    async def healthz(rt: RuntimeDep):
        b = rt.batcher
        if rt.state == "failed":
            return JSONResponse({"status": "failed", "reason": rt.reason}, status_code=503)
        if b is not None and not b.alive and not rt.draining:
            return JSONResponse({"status": "dead", "reason": "inference worker stopped"}, status_code=503)
        return JSONResponse({"status": "alive", "state": rt.state, "draining": rt.draining})

    @app.get("/readyz", summary="Readiness: loaded, warm and not draining")
    async def readyz(rt: RuntimeDep):
        ok, reason = rt.readiness()
        if ok:
            return JSONResponse({"status": "ready"})
        return JSONResponse({"status": "not_ready", "reason": reason}, status_code=503,
                            headers={"Retry-After": "1" if reason == "draining" else "5"})

    @app.get("/metrics", summary="Prometheus metrics")
    async def metrics_route():
        body, ctype = metrics.render()
        return Response(body, media_type=ctype)

    @app.get("/v1/model", summary="The served model: preset, classes, ranges, cameras, checkpoint, frame")
    async def model_route(rt: RuntimeDep, predictor: PredictorDep):
        info = dict(rt.model_info) if predictor is rt.predictor else dict(predictor.info())
        info["frame"] = EGO_FRAME
        s = rt.settings
        info["service"] = {
            "version": __version__,
            "max_batch_size": s.max_batch_size,
            "max_wait_ms": s.effective_max_wait_ms(info.get("batch_mode", "batched")),
            "max_queue": s.max_queue,
            "max_body_bytes": s.max_body_bytes,
            "max_image_bytes": s.max_image_bytes,
            "max_image_pixels": s.max_image_pixels,
            "auth": bool(s.api_keys),
        }
        return JSONResponse(info)

    @app.get("/", include_in_schema=False)
    async def root():
        return JSONResponse({"service": "scalablemap-serve", "version": __version__, "docs": "/docs",
                             "frame": EGO_FRAME})

    return app


__all__ = ["create_app"]
