"""`AsyncMapClient`: the asyncio client (the I/O loop over `BaseMapClient`)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Mapping
from typing import Any

import httpx

from scalablemap.client._base import NOT_GIVEN, BaseMapClient, PreparedRequest, TimeoutTypes, _Server
from scalablemap.client._errors import InvalidInputError, MapClientError
from scalablemap.client._retry import RAISE, RETURN
from scalablemap.client._types import MapPrediction, ModelInfo


class AsyncMapClient(BaseMapClient):
    """asyncio client of the ScalableMap service (one event loop); pooled keep-alive connections.

    Example::

        async with AsyncMapClient(["http://gpu-a:8000", "http://gpu-b:8000"]) as client:
            pred = await client.predict({"CAM_FRONT": "front.jpg", ...}, calibration)
            pred.elements  # in the ego frame: x forward, y left, metres

    Args:
        base_url: one URL or several (round robin, failover on connection errors).
        api_key: sent as `Authorization: Bearer <key>`.
        timeout: per-try timeout in seconds (or an httpx.Timeout; None = no timeout).
        max_retries: retries after the first try on connection errors, timeouts, 429 and 503.
        image_format, jpeg_quality: how images that are not JPEG or PNG files (arrays, PIL images, other formats)
            are encoded for upload (JPEG quality 1..100).
        headers: extra headers sent with every request.
        transport: an httpx async transport (e.g. httpx.MockTransport in tests).
        light_uploads: downscale each image to the served model's input size (`input_size` of GET /v1/model, asked
            once) before uploading, and scale the intrinsics sent to match (docs/geo-and-uploads.md).
        upload_size: (height, width) to downscale to instead of asking the server (implies light_uploads).
        light_image_format, light_jpeg_quality: how light uploads are re-encoded (default JPEG quality 90).
        http_client: an httpx.AsyncClient to use instead of the client's own (not closed by `close()`).
    """

    # the constructor is BaseMapClient's (one definition for both clients)
    def _open_http(self, transport, http_client) -> httpx.AsyncClient:
        self._upload_size_lock: asyncio.Lock | None = None
        if http_client is not None and not isinstance(http_client, httpx.AsyncClient):
            raise InvalidInputError(
                f"http_client must be an httpx.AsyncClient for AsyncMapClient (httpx.Client is for MapClient), "
                f"got {type(http_client).__name__}"
            )
        return http_client or httpx.AsyncClient(
            transport=transport, limits=self._limits(), timeout=self._httpx_timeout(NOT_GIVEN)
        )

    # --- lifecycle ---------------------------------------------------------------------------------------------
    async def aclose(self) -> None:
        if self._owns_http:
            await self._http.aclose()

    async def __aenter__(self) -> AsyncMapClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    # --- I/O loop ----------------------------------------------------------------------------------------------
    async def _sleep(self, seconds: float) -> None:
        if seconds > 0:
            await asyncio.sleep(seconds)

    async def _send(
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
                resp = await self._http.send(req)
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
            await self._sleep(step.delay)

    # --- API ---------------------------------------------------------------------------------------------------
    async def predict(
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
        # Reading and encoding images is CPU/disk work: keep it off the event loop.
        upload_size = await self._resolve_upload_size(timeout)
        prepared = await asyncio.to_thread(
            self._prepare_predict,
            images,
            calibration,
            score_threshold=score_threshold,
            max_elements=max_elements,
            timeout=timeout,
            sample_id=sample_id,
            upload_size=upload_size,
            traceparent=traceparent,
            tracestate=tracestate,
        )
        resp, srv, rid, ms = await self._send(prepared, max_retries=max_retries)
        return self._parse_prediction(resp, prepared, srv, rid, ms)

    async def _resolve_upload_size(self, timeout: TimeoutTypes) -> tuple[int, int] | None:
        """(H, W) for a light upload, asking GET /v1/model once for all concurrent calls (one try; a failed
        lookup means full resolution for now, asked again later)."""
        if self._upload_size_needed():
            if self._upload_size_lock is None:
                self._upload_size_lock = asyncio.Lock()
            async with self._upload_size_lock:
                if self._upload_size_needed():  # another call may have asked meanwhile
                    try:
                        resp, _, _, _ = await self._send(self._prepare_get("/v1/model", timeout), max_retries=0)
                        info = self._parse_model_info(resp)
                    except MapClientError:
                        info = None
                    self._set_upload_size(info)
        return self.upload_size

    async def health(self, *, timeout: TimeoutTypes = NOT_GIVEN) -> dict:
        """`GET /healthz` of the next server (failover on connection errors); raises APIStatusError if not live."""
        resp, srv, _, _ = await self._send(self._prepare_get("/healthz", timeout))
        out = self._parse_health(resp)
        out["server"] = srv.url
        return out

    async def ready(self, *, timeout: TimeoutTypes = NOT_GIVEN) -> bool:
        """`GET /readyz` of the next server: True if it answers 2xx, False otherwise (no retry on 503)."""
        resp, _, _, _ = await self._send(self._prepare_get("/readyz", timeout), raise_for_status=False)
        return resp.is_success

    async def model_info(self, *, timeout: TimeoutTypes = NOT_GIVEN) -> ModelInfo:
        """`GET /v1/model`: name, version, sha256, config hash, ranges of the served model."""
        resp, _, _, _ = await self._send(self._prepare_get("/v1/model", timeout))
        return self._parse_model_info(resp)


__all__ = ["AsyncMapClient"]
