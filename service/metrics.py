"""Prometheus metrics, one registry per app (so several apps can live in one test process).

Names (the HPA uses `scalablemap_queue_depth`):
- scalablemap_http_requests_total{route, method, status}: status 499 is a client that went away (mid-upload,
  queued or running; see service/predict.py), never counted as a 5xx
- scalablemap_http_request_duration_seconds{route} (histogram)
- scalablemap_stage_duration_seconds{stage} (histogram): parse, decode, preprocess, queue_wait, inference,
  serialise
- scalablemap_batch_size (histogram), scalablemap_batch_exec_seconds (histogram)
- scalablemap_queue_depth, scalablemap_inflight_requests, scalablemap_ready (gauges)
- scalablemap_uploads_in_flight, scalablemap_upload_bytes_reserved (gauges: the upload budget's use,
  service/admission.py), scalablemap_memory_bound_bytes (the documented worst-case RSS for these settings)
- scalablemap_rejected_total{reason}: queue_full, deadline_unmeetable, deadline (expired in the queue),
  cancelled (skipped by the batcher), client_disconnected (every 499), not_ready, draining, unauthorized, invalid_input,
  too_large, backend_error, uploads_full (503 at arrival: max_uploads / max_upload_bytes), body_timeout (408)
- scalablemap_model_info{preset, checkpoint_sha256, device, batch_mode} = 1
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics
from prometheus_client.exposition import CONTENT_TYPE_LATEST, generate_latest

STAGES = ("parse", "decode", "preprocess", "queue_wait", "inference", "serialise")
REJECT_REASONS = (
    "queue_full",
    "deadline_unmeetable",
    "deadline",
    "cancelled",
    "client_disconnected",
    "not_ready",
    "draining",
    "unauthorized",
    "invalid_input",
    "too_large",
    "backend_error",
    "uploads_full",
    "body_timeout",
)
_LAT_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    def __init__(self, max_batch_size: int = 64):
        disable_created_metrics()  # no `*_created` series: half the scrape size, nothing we alert on
        self.registry = CollectorRegistry(auto_describe=True)
        self._request_metrics(self.registry, max_batch_size)
        self._state_metrics(self.registry)
        # Create every label set up front: series exist (at 0) before the first request.
        for st in STAGES:
            self.stage.labels(st)
        for reason in REJECT_REASONS:
            self.rejected.labels(reason)
        for route in ("/v1/predict",):
            self.request_latency.labels(route)

    def _request_metrics(self, r: CollectorRegistry, max_batch_size: int) -> None:
        """Requests, their latency and stages, and the batches they ran in."""
        self.requests = Counter(
            "scalablemap_http_requests",
            "HTTP requests by route, method and status",
            ["route", "method", "status"],
            registry=r,
        )
        self.request_latency = Histogram(
            "scalablemap_http_request_duration_seconds",
            "End-to-end HTTP request latency",
            ["route"],
            buckets=_LAT_BUCKETS,
            registry=r,
        )
        self.stage = Histogram(
            "scalablemap_stage_duration_seconds",
            "Per-stage latency of prediction requests",
            ["stage"],
            buckets=_LAT_BUCKETS,
            registry=r,
        )
        bs = sorted({1, 2, 4, 8, 16, 32, 64, 128, 256, max_batch_size})
        self.batch_size = Histogram(
            "scalablemap_batch_size",
            "Requests per executed batch",
            buckets=[b for b in bs if b <= max_batch_size],
            registry=r,
        )
        self.batch_exec = Histogram(
            "scalablemap_batch_exec_seconds", "Execution time of one batch", buckets=_LAT_BUCKETS, registry=r
        )

    def _state_metrics(self, r: CollectorRegistry) -> None:
        """What the service holds now: queue, requests and uploads in flight, memory bound, readiness, rejections,
        the loaded model."""
        self.queue_depth = Gauge(
            "scalablemap_queue_depth", "Prediction requests waiting in the batcher queue", registry=r
        )
        self.inflight = Gauge(
            "scalablemap_inflight_requests", "Admitted prediction requests not yet answered", registry=r
        )
        self.uploads = Gauge(
            "scalablemap_uploads_in_flight", "Prediction uploads admitted and still receiving or decoding", registry=r
        )
        self.upload_bytes = Gauge(
            "scalablemap_upload_bytes_reserved", "Body bytes reserved by the uploads in flight", registry=r
        )
        self.memory_bound = Gauge(
            "scalablemap_memory_bound_bytes",
            "Documented worst-case resident memory for these settings (docs/security.md), 0 until the model is warm",
            registry=r,
        )
        self.ready = Gauge("scalablemap_ready", "1 when loaded, warm and not draining", registry=r)
        self.rejected = Counter(
            "scalablemap_rejected", "Prediction requests not served, by reason", ["reason"], registry=r
        )
        self.model_info = Gauge(
            "scalablemap_model_info",
            "Loaded model (value 1)",
            ["preset", "checkpoint_sha256", "device", "batch_mode"],
            registry=r,
        )

    def observe_stages(self, **seconds: float) -> None:
        for k, v in seconds.items():
            self.stage.labels(k).observe(v)

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST


__all__ = ["Metrics"]
