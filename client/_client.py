"""`MapClient`: the synchronous client (the I/O loop over `BaseMapClient`)."""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import httpx

from scalablemap.client._base import NOT_GIVEN, BaseMapClient, PreparedRequest, TimeoutTypes, _Server
from scalablemap.client._errors import InvalidInputError, MapClientError
from scalablemap.client._retry import RAISE, RETURN
from scalablemap.client._types import MapPrediction, ModelInfo


class MapClient(BaseMapClient):
    """Synchronous client of the ScalableMap service. Thread-safe; pooled keep-alive connections.

    Example::

        with MapClient(["http://gpu-a:8000", "http://gpu-b:8000"]) as client:
            pred = client.predict({"CAM_FRONT": "front.jpg", ...}, calibration)
            pred.elements  # in the ego frame: x forward, y left, metres

    Args:
        base_url: one URL or several (round robin, failover on connection errors).
        api_key: sent as `Authorization: Bearer <key>`.
        timeout: per-try timeout in seconds (or an httpx.Timeout; None = no timeout).
        max_retries: retries after the first try on connection errors, timeouts, 429 and 503.
        image_format, jpeg_quality: how images that are not JPEG or PNG files (arrays, PIL images, other formats)
            are encoded for upload (JPEG quality 1..100).
        headers: extra headers sent with every request.
        transport: an httpx transport (e.g. httpx.MockTransport in tests).
        light_uploads: downscale each image to the served model's input size (`input_size` of GET /v1/model, asked
            once) before uploading, and scale the intrinsics sent to match (docs/geo-and-uploads.md).
        upload_size: (height, width) to downscale to instead of asking the server (implies light_uploads).
        light_image_format, light_jpeg_quality: how light uploads are re-encoded (default JPEG quality 90).
        http_client: an httpx.Client to use instead of the client's own (not closed by `close()`).
    """

    # the constructor is BaseMapClient's (one definition for both clients)
    def _open_http(self, transport, http_client) -> httpx.Client:
        if http_client is not None and not isinstance(http_client, httpx.Client):
            raise InvalidInputError(
                f"http_client must be an httpx.Client for MapClient (httpx.AsyncClient is for AsyncMapClient), "
                f"got {type(http_client).__name__}"
            )
        return http_client or httpx.Client(
            transport=transport, limits=self._limits(), timeout=self._httpx_timeout(NOT_GIVEN)
        )

    # --- lifecycle ---------------------------------------------------------------------------------------------
    def close(self) -> None:
        if self._owns_http:
            self._http.close()

    def __enter__(self) -> MapClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- I/O loop ----------------------------------------------------------------------------------------------
    def _sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def _send(
        self,
        prepared: PreparedRequest,
        *,
        max_retries: Any = NOT_GIVEN,
        server: _Server | None = None,
        raise_for_status: bool = True,
    ):
        """Send with retries and failover. Returns (response, server, request_id, elapsed_ms of the last try).
        What to do after each try is `_retry.Attempts`'s decision; this loop only sends and sleeps."""
        call = self._attempts(max_retries=max_retries, server=server, raise_for_status=raise_for_status)
        while True:
            srv = call.next_server()
            req = self._build_httpx_request(self._http, prepared, srv, call.request_id, call.retries)
            t0 = time.perf_counter()
            try:
                resp = self._http.send(req)
            except httpx.TransportError as e:
                step = call.after_error(srv, req, e)
                if step.action == RAISE:
                    raise step.error from e
            else:
                elapsed_ms = (time.perf_counter() - t0) * 1000.0
                step = call.after_response(srv, resp)
                if step.action == RETURN:
                    return resp, srv, call.request_id, elapsed_ms
                if step.action == RAISE:
                    raise step.error
            self._sleep(step.delay)

    # --- API ---------------------------------------------------------------------------------------------------
    def predict(
        self,
        images: Mapping[str, Any],
        calibration: Any,
        *,
        score_threshold: float | None = None,
        max_elements: int | None = None,
        timeout: TimeoutTypes = NOT_GIVEN,
        sample_id: str | None = None,
        max_retries: Any = NOT_GIVEN,
        traceparent: str | None = None,
        tracestate: str | None = None,
    ) -> MapPrediction:
        """The vectorized map (ego frame) of one sample.

        Args:
            images: camera name -> file path, bytes (JPEG/PNG), PIL image or uint8 (H, W, 3) RGB array; all six.
            calibration: a `Calibration` (or its dict, or a `ManifestSample`); intrinsics of the images as sent.
            score_threshold, max_elements: server-side filtering (None = the server's default).
            timeout: per-try timeout in seconds (default: the client's).
            sample_id: echoed back in the prediction (overrides calibration.sample_id).
            traceparent, tracestate: the W3C trace context to send (the server's request span becomes a child of
                that span); default: the current OpenTelemetry context when opentelemetry-api is installed.
        """
        prepared = self._prepare_predict(
            images,
            calibration,
            score_threshold=score_threshold,
            max_elements=max_elements,
            timeout=timeout,
            sample_id=sample_id,
            upload_size=self._resolve_upload_size(timeout),
            traceparent=traceparent,
            tracestate=tracestate,
        )
        resp, srv, rid, ms = self._send(prepared, max_retries=max_retries)
        return self._parse_prediction(resp, prepared, srv, rid, ms)

    def _resolve_upload_size(self, timeout: TimeoutTypes) -> tuple[int, int] | None:
        """(H, W) for a light upload, asking GET /v1/model once (one try; a failed lookup means full resolution
        for now, asked again later)."""
        if self._upload_size_needed():
            try:
                resp, _, _, _ = self._send(self._prepare_get("/v1/model", timeout), max_retries=0)
                info = self._parse_model_info(resp)
            except MapClientError:
                info = None
            self._set_upload_size(info)
        return self.upload_size

    def health(self, *, timeout: TimeoutTypes = NOT_GIVEN) -> dict:
        """`GET /healthz` of the next server (failover on connection errors); raises APIStatusError if not live."""
        resp, srv, _, _ = self._send(self._prepare_get("/healthz", timeout))
        out = self._parse_health(resp)
        out["server"] = srv.url
        return out

    def ready(self, *, timeout: TimeoutTypes = NOT_GIVEN) -> bool:
        """`GET /readyz` of the next server: True if it answers 2xx, False otherwise (no retry on 503)."""
        resp, _, _, _ = self._send(self._prepare_get("/readyz", timeout), raise_for_status=False)
        return resp.is_success

    def model_info(self, *, timeout: TimeoutTypes = NOT_GIVEN) -> ModelInfo:
        """`GET /v1/model`: name, version, sha256, config hash, ranges of the served model."""
        resp, _, _, _ = self._send(self._prepare_get("/v1/model", timeout))
        return self._parse_model_info(resp)


__all__ = ["MapClient"]
