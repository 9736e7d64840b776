"""POST /v1/predict: six camera images + calibration (multipart) -> map elements (FeatureCollection or PNG).

Stages (each timed, reported in the body's `timing` member, the `Server-Timing` / `X-Timing` headers and the
stage histograms):
parse (stream the multipart body with limits) -> decode (each image in its own thread, started as soon as its
part has arrived: reduced-scale JPEG decode, then resize/normalise straight into the network's input buffer)
-> preprocess (the ego->image matrices) -> queue wait -> inference (the batch) -> serialise.
`decode_ms` counts from the end of the body to the last image done; decoding that overlaps the upload is
hidden in `parse_ms`.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Optional

import orjson
from fastapi import APIRouter, Query, Request
from starlette.responses import Response

from scalablemap.geometry import CAMERA_ORDER

from .batcher import BatcherStopped, DeadlineExceeded, QueueFull
from .deps import AuthDep, PredictorDep, RuntimeDep
from .errors import ProblemError, field_error
from .geojson import dumps, feature_collection
from .parsing import Limits, decode_into, parse_calibration, read_multipart
from .runtime import WorkItem, input_builder

log = logging.getLogger("scalablemap.service")
router = APIRouter()

_OPENAPI_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": list(CAMERA_ORDER) + ["calibration"],
                    "properties": {
                        **{c: {"type": "string", "format": "binary", "description": f"{c} image, JPEG or PNG"}
                           for c in CAMERA_ORDER},
                        "calibration": {
                            "type": "string",
                            "format": "binary",
                            "description": 'JSON: {"cameras": {CAMERA: {"intrinsics": 3x3, "sensor2ego": '
                            '{"translation": [x,y,z], "rotation": [w,x,y,z]}}}, "ego_pose": optional ego->global, '
                            '"sample_id": optional}',
                        },
                    },
                }
            }
        },
    },
    "responses": {
        "200": {
            "description": "FeatureCollection in the ego frame (metres), or a PNG with Accept: image/png. "
            "Timings are in the `timing` member (the last one; omitted with timing=false, which makes the body "
            "byte-identical for identical requests) and in the Server-Timing and X-Timing headers.",
            "content": {"application/json": {}, "image/png": {}},
        },
        "401": {"description": "missing/invalid API key", "content": {"application/problem+json": {}}},
        "413": {"description": "body, part or image too large", "content": {"application/problem+json": {}}},
        "415": {"description": "not multipart/form-data", "content": {"application/problem+json": {}}},
        "422": {"description": "invalid parts, images or calibration", "content": {"application/problem+json": {}}},
        "503": {"description": "queue full, not ready or draining (Retry-After)",
                "content": {"application/problem+json": {}}},
        "504": {"description": "X-Request-Timeout-Ms passed before execution",
                "content": {"application/problem+json": {}}},
    },
}


def negotiate(accept: Optional[str]) -> Optional[str]:
    """'application/json' | 'image/png' | None (nothing acceptable). JSON wins ties and wildcards."""
    if not accept:
        return "application/json"
    best, best_q = None, 0.0
    offers = ("application/json", "image/png")
    for item in accept.split(","):
        mt, *params = [p.strip() for p in item.split(";")]
        q = 1.0
        for p in params:
            if p.startswith("q="):
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
        mt = mt.lower()
        for offer in offers:
            typ, sub = offer.split("/")
            if mt in (offer, f"{typ}/*", "*/*") or (mt == "application/geo+json" and offer == "application/json"):
                # exact matches beat wildcards at equal q; JSON first among wildcards
                rank = q + (0.0001 if mt == offer else 0.0) + (0.00001 if offer == "application/json" else 0.0)
                if q > 0 and rank > best_q:
                    best, best_q = offer, rank
    return best


def _deadline(request: Request, max_ms: int) -> Optional[float]:
    raw = request.headers.get("x-request-timeout-ms")
    if raw is None:
        return None
    try:
        ms = float(raw)
        if not (0 < ms <= max_ms):
            raise ValueError
    except ValueError:
        raise ProblemError(
            400, "bad-request", "X-Request-Timeout-Ms must be a number of milliseconds in (0, %d]" % max_ms,
            [field_error("header.X-Request-Timeout-Ms", f"expected 0 < ms <= {max_ms}")],
        ) from None
    return request.state.t_mono + ms / 1000.0  # time.monotonic() base, as the batcher


async def _wait_disconnect(request: Request) -> None:
    """Return when the client goes away (the body is fully read, so the next message is a disconnect)."""
    while True:
        msg = await request.receive()
        if msg["type"] == "http.disconnect":
            return


def _merge_problems(problems: list[ProblemError]) -> ProblemError:
    if len(problems) == 1:
        return problems[0]
    status = 413 if any(p.status == 413 for p in problems) else 422
    errors = [e for p in problems for e in p.errors]
    return ProblemError(status, problems[0].slug if status != 413 else "image-too-large",
                        "; ".join(p.detail for p in problems), errors)


@router.post("/v1/predict", openapi_extra=_OPENAPI_BODY, summary="Predict the vectorized map of one sample")
async def predict(
    request: Request,
    runtime: RuntimeDep,
    _auth: AuthDep,
    predictor: PredictorDep,
    score_threshold: Optional[float] = Query(None, ge=0.0, le=1.0, description="default: the model's"),
    max_elements: Optional[int] = Query(None, ge=0, le=1000, description="default: the model's max_dets"),
    timing: bool = Query(True, description="include the `timing` member; false gives byte-identical bodies "
                         "for identical requests"),
) -> Response:
    settings = runtime.settings
    metrics = runtime.metrics
    media = negotiate(request.headers.get("accept"))
    if media is None:
        raise ProblemError(406, "not-acceptable", "acceptable responses: application/json, image/png",
                           [field_error("header.Accept", "expected application/json or image/png")])
    deadline = _deadline(request, settings.max_request_timeout_ms)
    if not runtime.admitting:
        metrics.rejected.labels("draining").inc()
        raise ProblemError(503, "draining", "the server is shutting down; retry on another replica",
                           headers={"Retry-After": "1", "Connection": "close"})
    runtime.admit()
    try:
        return await _predict(request, runtime, predictor, media, deadline, score_threshold, max_elements, timing)
    finally:
        runtime.release()


async def _predict(request, runtime, predictor, media, deadline, score_threshold, max_elements,
                   with_timing: bool = True) -> Response:
    settings, metrics = runtime.settings, runtime.metrics
    loop = asyncio.get_running_loop()
    limits: Limits = request.app.state.limits
    t_start = request.state.t_start

    # --- parse: stream the body with limits; each camera's decode starts as soon as its part is complete
    target = tuple(predictor.cfg.image_size)
    pool = runtime.decode_pool
    builder = input_builder(predictor)
    pending: dict[str, asyncio.Future] = {}

    def on_image(cam: str, data: bytes) -> None:
        pending[cam] = loop.run_in_executor(pool, decode_into, builder, cam, data, limits, target)

    t0 = time.perf_counter()
    try:
        raw = await read_multipart(request.headers, request.stream(), limits, on_image=on_image)
        calib = parse_calibration(raw.calibration)
    except ProblemError as e:
        await _discard(pending)
        metrics.rejected.labels("too_large" if e.status == 413 else "invalid_input").inc()
        if e.status == 413:
            e.headers.setdefault("Connection", "close")  # the rest of the body is not read
        raise
    except BaseException:
        await _discard(pending)
        raise
    del raw  # the encoded bytes are no longer needed (the decode tasks hold their own part)
    t1 = time.perf_counter()

    # --- decode: wait for the six images (parallel threads; PIL and NumPy release the GIL)
    results = await asyncio.gather(*(pending[cam] for cam in CAMERA_ORDER), return_exceptions=True)
    problems = [r for r in results if isinstance(r, ProblemError)]
    others = [r for r in results if isinstance(r, BaseException) and not isinstance(r, ProblemError)]
    if others:
        raise others[0]
    if problems:
        metrics.rejected.labels("too_large" if any(p.status == 413 for p in problems) else "invalid_input").inc()
        raise _merge_problems(problems)
    t2 = time.perf_counter()

    # --- preprocess: the ego->image matrices of the resized images (the pixels are already in place)
    try:
        if getattr(builder, "inline_finish", True):
            prepared = builder.finish(calib)
        else:
            prepared = await loop.run_in_executor(pool, builder.finish, calib)
    except ValueError as e:
        metrics.rejected.labels("invalid_input").inc()
        raise ProblemError(422, "invalid-input", f"preprocessing failed: {e}", [field_error("body", str(e))]) from None
    del builder
    t3 = time.perf_counter()

    # --- queue + inference on the single worker thread
    batcher = runtime.batcher
    if batcher is None:
        raise ProblemError(503, "not-ready", "the model is not ready", headers={"Retry-After": "5"})
    item = WorkItem(predictor, prepared, score_threshold, max_elements)
    try:
        job = batcher.enqueue(item, deadline=deadline)
    except QueueFull as e:
        metrics.rejected.labels(e.reason).inc()
        raise ProblemError(
            503, "overloaded",
            f"{'the queue is full' if e.reason == 'queue_full' else 'the deadline cannot be met'} "
            f"({e.depth} queued); retry after {int(e.retry_after_s)} s",
            headers={"Retry-After": str(int(e.retry_after_s))},
        ) from None
    except DeadlineExceeded:
        metrics.rejected.labels("deadline").inc()
        raise ProblemError(504, "deadline-exceeded", "X-Request-Timeout-Ms passed before execution") from None
    except BatcherStopped:
        metrics.rejected.labels("draining").inc()
        raise ProblemError(503, "draining", "the inference worker is stopping",
                           headers={"Retry-After": "1"}) from None
    watcher = asyncio.ensure_future(_wait_disconnect(request))
    try:
        done, _ = await asyncio.wait({job.future, watcher}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        if not watcher.done():
            watcher.cancel()
    if job.future not in done:  # the client went away: skip (the worker drops done futures)
        job.future.cancel()  # counted as "cancelled" by the batcher when it skips the job
        metrics.rejected.labels("client_disconnected").inc()
        log.info("client disconnected before inference finished; request dropped")
        return Response(status_code=499)
    try:
        elements = job.future.result()
    except DeadlineExceeded:
        raise ProblemError(504, "deadline-exceeded",
                           "X-Request-Timeout-Ms passed while queued; the request was not executed") from None
    except Exception as e:
        metrics.rejected.labels("backend_error").inc()
        log.error("inference failed: %s", e)
        raise ProblemError(500, "inference-failed", f"inference failed: {type(e).__name__}") from None
    t4 = time.perf_counter()
    queue_s = max(0.0, job.started - job.enqueued)

    # --- serialise
    doc = feature_collection(
        elements,
        model_info=request.app.state.model_member(predictor),
        sample_id=calib.sample_id,
        ego_pose=calib.ego_pose,
    )
    if with_timing:  # last member: the bytes before it are identical for identical requests
        doc["timing"] = {
            "queue_ms": round(queue_s * 1e3, 3),
            "inference_ms": round(job.exec_s * 1e3, 3),
            "total_ms": round((t4 - t_start) * 1e3, 3),  # request start -> inference done (serialisation excluded)
            "parse_ms": round((t1 - t0) * 1e3, 3),
            "decode_ms": round((t2 - t1) * 1e3, 3),
            "preprocess_ms": round((t3 - t2) * 1e3, 3),
            "batch_size": job.batch_size,
        }
    if media == "image/png":
        body = await _render_png(loop, pool, doc)
        media_type = "image/png"
    else:
        body = dumps(doc)
        media_type = "application/json"
    t5 = time.perf_counter()

    timing = {
        "parse_ms": (t1 - t0) * 1e3,
        "decode_ms": (t2 - t1) * 1e3,
        "preprocess_ms": (t3 - t2) * 1e3,
        "queue_ms": queue_s * 1e3,
        "inference_ms": job.exec_s * 1e3,
        "serialise_ms": (t5 - t4) * 1e3,
        "total_ms": (t5 - t_start) * 1e3,
        "batch_size": job.batch_size,
    }
    metrics.observe_stages(
        parse=t1 - t0, decode=t2 - t1, preprocess=t3 - t2, queue_wait=queue_s, inference=job.exec_s,
        serialise=t5 - t4,
    )
    headers = {
        "Server-Timing": ", ".join(
            f"{k[:-3]};dur={v:.2f}" for k, v in timing.items() if k.endswith("_ms")
        ),
        "X-Timing": orjson.dumps({k: (round(v, 3) if k.endswith("_ms") else v) for k, v in timing.items()}).decode(),
        "X-Model-Sha256": str(doc["model"].get("checkpoint_sha256")),
    }
    return Response(body, media_type=media_type, headers=headers)


async def _discard(pending: dict) -> None:
    """A request failed after some decodes started: cancel those not yet running and collect the outcome of
    the rest (errors are irrelevant now; nothing goes unretrieved). A decode already running finishes into a
    buffer that nobody reads."""
    for fut in pending.values():
        fut.cancel()
    if pending:
        await asyncio.gather(*pending.values(), return_exceptions=True)


async def _render_png(loop, pool, doc: dict) -> bytes:
    try:  # the client's renderer (PIL only); imported lazily, the JSON path never needs it
        from scalablemap.client.render import render_bev_png
    except ImportError as e:
        raise ProblemError(406, "not-acceptable", f"PNG rendering is unavailable ({e}); ask for application/json",
                           [field_error("header.Accept", "image/png unavailable")]) from None
    return await loop.run_in_executor(pool, render_bev_png, doc)


__all__ = ["negotiate", "router"]
