"""OpenTelemetry traces of the service: off unless the [otel] extra is installed and OTEL_* asks for traces.

When they are off nothing here imports `opentelemetry`, no middleware is added and the request path is the same
code as without this module (FastAPI itself may import `opentelemetry-api`; it stays unconfigured).

The rule (`trace_config`, a pure function of the environment; the names and meanings are the OpenTelemetry
SDK's environment variables):

- `OTEL_SDK_DISABLED=true` (any case): off, whatever else is set.
- `OTEL_TRACES_EXPORTER` set: a comma-separated list of `otlp` (OTLP over HTTP/protobuf), `console` (spans as
  JSON on stdout) and `none`; `none` alone is off, any other name is a startup error naming the variable.
- `OTEL_TRACES_EXPORTER` unset: on, with `otlp`, when `OTEL_EXPORTER_OTLP_TRACES_ENDPOINT` or
  `OTEL_EXPORTER_OTLP_ENDPOINT` is set; off otherwise. (The specification's default exporter is `otlp` to
  localhost:4318; the service sends nothing anywhere unless it is told where.)
- `OTEL_EXPORTER_OTLP_TRACES_PROTOCOL` / `OTEL_EXPORTER_OTLP_PROTOCOL`: `http/protobuf` only (the [otel] extra
  carries no gRPC stack); another value is a startup error.
- `OTEL_TRACES_SAMPLER` / `OTEL_TRACES_SAMPLER_ARG`: `always_on`, `always_off`, `traceidratio`,
  `parentbased_always_on` (the default), `parentbased_always_off`, `parentbased_traceidratio`; the ratio in
  [0, 1] (default 1). Another name or ratio is a startup error.
- `OTEL_SERVICE_NAME` (or `service.name` in `OTEL_RESOURCE_ATTRIBUTES`): default `scalablemap-serve`.
- Everything else (the endpoint's URL rules, `OTEL_EXPORTER_OTLP_HEADERS`, timeouts, compression, `OTEL_BSP_*`,
  `OTEL_PROPAGATORS`, `OTEL_RESOURCE_ATTRIBUTES`) is read by the SDK itself, with the SDK's defaults.
- On, but the [otel] extra is not installed: one warning at startup, and the service runs without traces.

The service keeps its TracerProvider to itself (it does not set the global one), so FastAPI's own
instrumentation stays off and each request has exactly one server span: `TracingMiddleware` starts it from
the incoming W3C `traceparent`/`tracestate` (the remote parent), names it `METHOD /route/template`, sets the
HTTP semantic-convention attributes and ends it when the response is sent. The request's stages are children
recorded afterwards with the start and end times that the stage timing (`Server-Timing`) already measured,
so the hot path runs the same code with tracing on: `record_stages` for /v1/predict (receive, decode,
preprocess, queue, forward, encode) and `RequestTrace.stage` for any other route that measures its stages.
While a request is handled, its trace and span ids are in `scalablemap.service.logs.trace_ids_var` (JSON log
lines carry them as `trace_id` and `span_id`).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from scalablemap import __version__

from .logs import trace_ids_var

if TYPE_CHECKING:
    from .predict import Inferred, Received

log = logging.getLogger("scalablemap.service")

DEFAULT_SERVICE_NAME = "scalablemap-serve"
EXPORTERS = ("otlp", "console", "none")
SAMPLERS = (
    "always_on",
    "always_off",
    "traceidratio",
    "parentbased_always_on",
    "parentbased_always_off",
    "parentbased_traceidratio",
)
PROTOCOL = "http/protobuf"
# probes and scrapes are not traced (a span every few seconds per replica says nothing); the access log skips them too
UNTRACED_PATHS = frozenset({"/healthz", "/readyz", "/metrics", "/v2/health/live", "/v2/health/ready"})
SHUTDOWN_FLUSH_S = 3.0  # at most this long exporting the last spans at shutdown (inside the drain's margin)
SCOPE_KEY = "otel_trace"  # the request's RequestTrace in scope["state"]
_PROPAGATED = (b"traceparent", b"tracestate", b"baggage")


class TracingConfigError(ValueError):
    """An OTEL_* variable asks for something the service cannot do; the message names the variable."""


@dataclass(frozen=True)
class TraceConfig:
    """What the environment asks for (see the module docstring for the rule)."""

    exporters: tuple[str, ...]  # "otlp" and/or "console"
    sampler: str
    sampler_arg: float | None  # the ratio of the traceidratio samplers


def _truthy(value: str | None) -> bool:
    return (value or "").strip().lower() == "true"


def _exporters(environ: Mapping[str, str]) -> tuple[str, ...]:
    raw = environ.get("OTEL_TRACES_EXPORTER")
    if raw is None or not raw.strip():
        endpoint = environ.get("OTEL_EXPORTER_OTLP_TRACES_ENDPOINT") or environ.get("OTEL_EXPORTER_OTLP_ENDPOINT")
        return ("otlp",) if endpoint else ()
    names = [n.strip().lower() for n in raw.split(",") if n.strip()]
    unknown = [n for n in names if n not in EXPORTERS]
    if unknown:
        raise TracingConfigError(
            f"OTEL_TRACES_EXPORTER={raw!r}: unknown exporter(s) {unknown}; this service exports to "
            f"{', '.join(EXPORTERS)} (otlp is OTLP over HTTP/protobuf)"
        )
    return tuple(dict.fromkeys(n for n in names if n != "none"))


def _sampler(environ: Mapping[str, str]) -> tuple[str, float | None]:
    name = (environ.get("OTEL_TRACES_SAMPLER") or "parentbased_always_on").strip().lower()
    if name not in SAMPLERS:
        raise TracingConfigError(f"OTEL_TRACES_SAMPLER={name!r} is not one of {', '.join(SAMPLERS)}")
    if not name.endswith("traceidratio"):
        return name, None
    raw = environ.get("OTEL_TRACES_SAMPLER_ARG")
    if raw is None or not raw.strip():
        return name, 1.0
    try:
        ratio = float(raw)
        if not 0.0 <= ratio <= 1.0:
            raise ValueError
    except ValueError:
        raise TracingConfigError(
            f"OTEL_TRACES_SAMPLER_ARG={raw!r}: {name} needs a sampling ratio between 0 and 1"
        ) from None
    return name, ratio


def trace_config(environ: Mapping[str, str] | None = None) -> TraceConfig | None:
    """The traces the environment asks for, or None (off); TracingConfigError names a variable that asks for
    something this service cannot do."""
    env = os.environ if environ is None else environ
    if _truthy(env.get("OTEL_SDK_DISABLED")):
        return None
    exporters = _exporters(env)
    if not exporters:
        return None
    if "otlp" in exporters:
        for var in ("OTEL_EXPORTER_OTLP_TRACES_PROTOCOL", "OTEL_EXPORTER_OTLP_PROTOCOL"):
            value = (env.get(var) or "").strip()
            if value:
                if value != PROTOCOL:
                    raise TracingConfigError(f"{var}={value!r}: this service exports OTLP as {PROTOCOL} only")
                break
    sampler, arg = _sampler(env)
    return TraceConfig(exporters, sampler, arg)


def config_problem(environ: Mapping[str, str] | None = None) -> str | None:
    """A sentence for `scalablemap serve` to print before it starts, or None."""
    try:
        trace_config(environ)
    except TracingConfigError as e:
        return str(e)
    return None


# --- the SDK side: only imported when traces are on -----------------------------------------------------------------
class Tracing:
    """The service's TracerProvider (not the global one), its tracer and the propagator's `extract`."""

    def __init__(self, config: TraceConfig):
        from opentelemetry import propagate
        from opentelemetry.sdk.resources import SERVICE_NAME, SERVICE_VERSION, Resource
        from opentelemetry.sdk.trace import TracerProvider

        resource = Resource.create({SERVICE_VERSION: __version__})
        if str(resource.attributes.get(SERVICE_NAME, "")).startswith("unknown_service"):
            resource = resource.merge(Resource({SERVICE_NAME: DEFAULT_SERVICE_NAME}))
        self.config = config
        # flushed by the app's lifespan end (bounded), not by an unbounded atexit handler
        self.provider = TracerProvider(resource=resource, sampler=_make_sampler(config), shutdown_on_exit=False)
        for processor in _processors(config):
            self.provider.add_span_processor(processor)
        self.tracer = self.provider.get_tracer("scalablemap.service", __version__)
        self.extract = propagate.extract
        self._closed = False

    def summary(self) -> dict:
        """What the log and /v1/model say of the traces: on, the exporters, the sampler (and its ratio)."""
        out = {"enabled": True, "exporters": list(self.config.exporters), "sampler": self.config.sampler}
        if self.config.sampler_arg is not None:
            out["sampler_ratio"] = self.config.sampler_arg
        return out

    def shutdown(self, wait_s: float | None = None) -> bool:
        """Export what is buffered and stop (once; the app's lifespan end calls it). Waits at most `wait_s`
        (default SHUTDOWN_FLUSH_S), so an unreachable collector cannot eat the drain's time budget; False when
        the export had not finished by then (the rest is dropped with the process)."""
        if self._closed:
            return True
        self._closed = True
        worker = threading.Thread(target=self.provider.shutdown, name="otel-shutdown", daemon=True)
        worker.start()
        worker.join(SHUTDOWN_FLUSH_S if wait_s is None else wait_s)
        if worker.is_alive():
            log.warning("traces: the last spans were not exported within %.0f s of shutdown", SHUTDOWN_FLUSH_S)
            return False
        return True


def _make_sampler(config: TraceConfig):
    from opentelemetry.sdk.trace import sampling

    return {
        "always_on": lambda: sampling.ALWAYS_ON,
        "always_off": lambda: sampling.ALWAYS_OFF,
        "traceidratio": lambda: sampling.TraceIdRatioBased(config.sampler_arg),
        "parentbased_always_on": lambda: sampling.ParentBased(sampling.ALWAYS_ON),
        "parentbased_always_off": lambda: sampling.ParentBased(sampling.ALWAYS_OFF),
        "parentbased_traceidratio": lambda: sampling.ParentBased(sampling.TraceIdRatioBased(config.sampler_arg)),
    }[config.sampler]()


def _processors(config: TraceConfig) -> list:
    from opentelemetry.sdk.trace.export import BatchSpanProcessor, ConsoleSpanExporter, SimpleSpanProcessor

    out = []
    if "otlp" in config.exporters:  # endpoint, headers, timeout, compression and OTEL_BSP_* from the environment
        from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter

        out.append(BatchSpanProcessor(OTLPSpanExporter()))
    if "console" in config.exporters:
        out.append(SimpleSpanProcessor(ConsoleSpanExporter()))
    return out


def tracing_from_environment(environ: Mapping[str, str] | None = None) -> Tracing | None:
    """The service's Tracing when the environment asks for traces and the SDK is installed; None otherwise (a
    warning says so when traces were asked for without the [otel] extra)."""
    config = trace_config(environ)
    if config is None:
        return None
    try:
        return Tracing(config)
    except ImportError as e:
        log.warning(
            "OTEL_* asks for traces, but %s is not installed; serving without traces "
            "(pip install 'scalablemap-serve[otel]')",
            e.name or "opentelemetry-sdk",
        )
        return None


# --- one request's trace -------------------------------------------------------------------------------------------
class RequestTrace:
    """The server span of one request and the clocks' anchors: stage times measured with time.perf_counter()
    or time.monotonic() (the batcher's clock) become the span's epoch nanoseconds."""

    def __init__(self, tracing: Tracing, span, wall_ns: int, perf: float, mono: float):
        from opentelemetry import trace

        self.tracing = tracing
        self.span = span
        self.context = trace.set_span_in_context(span)
        self.wall_ns, self.perf, self.mono = wall_ns, perf, mono

    def ns(self, perf: float) -> int:
        """time.perf_counter() seconds -> epoch nanoseconds."""
        return self.wall_ns + int(round((perf - self.perf) * 1e9))

    def perf_from_monotonic(self, mono: float) -> float:
        return self.perf + (mono - self.mono)

    def stage(self, name: str, start: float, end: float, attributes: Mapping[str, Any] | None = None) -> None:
        """A child span of the server span from `start` to `end` (time.perf_counter() seconds)."""
        child = self.tracing.tracer.start_span(
            name, context=self.context, attributes=dict(attributes or {}), start_time=self.ns(start)
        )
        child.end(end_time=self.ns(max(start, end)))


def request_trace(scope: Mapping[str, Any]) -> RequestTrace | None:
    """The request's trace, or None when traces are off (or the request is not traced)."""
    state = scope.get("state")
    return state.get(SCOPE_KEY) if state else None


def record_stages(scope: Mapping[str, Any], received: Received, inferred: Inferred, t_end: float) -> None:
    """The stage spans of one prediction (service/predict.py's figures): receive (the multipart body, with the
    decodes it overlaps), decode (end of the body -> last image), preprocess, queue (waiting for a batch),
    forward (the batch's network call, with its size and id: a batch serves several requests, each trace gets
    its own forward span naming the same `scalablemap.batch.id`) and encode (the JSON or PNG answer)."""
    trace = request_trace(scope)
    if trace is None:
        return
    if received.finished:
        t3 = received.finished
        t2 = t3 - received.preprocess_s
        t1 = t2 - received.decode_s
        trace.stage("receive", t1 - received.parse_s, t1)
        trace.stage("decode", t1, t2)
        trace.stage("preprocess", t2, t3)
    if inferred.started:
        f0 = trace.perf_from_monotonic(inferred.started)
        trace.stage("queue", f0 - inferred.queue_s, f0)
        batch = {"scalablemap.batch.size": inferred.batch_size, "scalablemap.batch.id": inferred.batch_id}
        trace.stage("forward", f0, f0 + inferred.inference_s, batch)
    trace.stage("encode", inferred.done, t_end)


# --- the middleware: one SERVER span per request --------------------------------------------------------------------
def _headers(scope) -> dict[str, str]:
    return {k.decode("latin-1"): v.decode("latin-1") for k, v in scope.get("headers", ()) if k in _PROPAGATED}


def _server_attributes(scope) -> dict[str, Any]:
    """HTTP server semantic-convention attributes known when the request arrives."""
    attrs: dict[str, Any] = {
        "http.request.method": scope.get("method", "_OTHER"),
        "url.path": scope.get("path", ""),
        "url.scheme": scope.get("scheme", "http"),
        "network.protocol.version": scope.get("http_version", "1.1"),
    }
    host = next((v.decode("latin-1") for k, v in scope.get("headers", ()) if k == b"host"), None)
    server = scope.get("server") or (None, None)
    if host:
        name, _, port = host.rpartition(":") if not host.endswith("]") else (host, "", "")
        attrs["server.address"] = name if port.isdigit() else host
        if port.isdigit():
            attrs["server.port"] = int(port)
    elif server[0]:
        attrs["server.address"], attrs["server.port"] = server[0], server[1]
    client = scope.get("client")
    if client:
        attrs["client.address"] = client[0]
    agent = next((v.decode("latin-1") for k, v in scope.get("headers", ()) if k == b"user-agent"), None)
    if agent:
        attrs["user_agent.original"] = agent
    return attrs


class TracingMiddleware:
    """Pure ASGI, outermost: the server span of each traced request (child of an incoming `traceparent`), the
    context attached while the request runs (log lines carry its ids), and the provider's flush at shutdown."""

    def __init__(self, app, tracing: Tracing):
        self.app = app
        self.tracing = tracing

    async def __call__(self, scope, receive, send):
        if scope["type"] == "lifespan":
            return await self.app(scope, receive, self._lifespan_send(send))
        if scope["type"] != "http" or scope.get("path") in UNTRACED_PATHS:
            return await self.app(scope, receive, send)
        from opentelemetry import context as otel_context
        from opentelemetry.trace import SpanKind

        wall_ns, perf, mono = time.time_ns(), time.perf_counter(), time.monotonic()
        method = scope.get("method", "_OTHER")
        span = self.tracing.tracer.start_span(
            method,
            context=self.tracing.extract(_headers(scope)),
            kind=SpanKind.SERVER,
            attributes=_server_attributes(scope),
            start_time=wall_ns,
        )
        trace = RequestTrace(self.tracing, span, wall_ns, perf, mono)
        scope.setdefault("state", {})[SCOPE_KEY] = trace
        status = [500]

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        token = otel_context.attach(trace.context)
        ids = trace_ids_var.set(_ids(span)) if span.get_span_context().is_valid else None
        try:
            await self.app(scope, receive, send_wrapper)
        except BaseException as e:
            span.record_exception(e)
            raise
        finally:
            _finish(span, scope, method, status[0])
            if ids is not None:
                trace_ids_var.reset(ids)
            otel_context.detach(token)

    def _lifespan_send(self, send):
        async def wrapped(message):
            if message["type"] in ("lifespan.shutdown.complete", "lifespan.shutdown.failed"):
                self.tracing.shutdown()
            await send(message)

        return wrapped


def _ids(span) -> tuple[str, str]:
    ctx = span.get_span_context()
    return format(ctx.trace_id, "032x"), format(ctx.span_id, "016x")


def _finish(span, scope, method: str, status: int) -> None:
    """The span's name from the matched route's template, the response's status, and its end."""
    from opentelemetry.trace import Status, StatusCode

    route = getattr(scope.get("route"), "path", None)
    if route:
        span.update_name(f"{method} {route}")
        span.set_attribute("http.route", route)
    span.set_attribute("http.response.status_code", status)
    rid = (scope.get("state") or {}).get("request_id")
    if rid:
        span.set_attribute("scalablemap.request_id", rid)
    if status >= 500 and status != 499:  # 4xx is the client's; 499 is a client that left
        span.set_attribute("error.type", str(status))
        span.set_status(Status(StatusCode.ERROR))
    span.end()


__all__ = [
    "DEFAULT_SERVICE_NAME",
    "RequestTrace",
    "TraceConfig",
    "Tracing",
    "TracingConfigError",
    "TracingMiddleware",
    "config_problem",
    "record_stages",
    "request_trace",
    "trace_config",
    "tracing_from_environment",
]
