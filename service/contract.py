"""The service's HTTP contract: pydantic models of every response body, and the OpenAPI facts each route declares
(`responses=`, `openapi_extra`), so that FastAPI's document says exactly what the service does.

- Bodies: `Liveness` / `LivenessFailed` (/healthz), `Ready` / `NotReady` (/readyz), `ModelInfo` (/v1/model),
  `FeatureCollection` (/v1/predict, `application/json`: the ego frame is not RFC 7946's WGS 84, so the answer
  is not `application/geo+json`), `WGS84FeatureCollection` (/v1/predict with crs=wgs84, RFC 7946 longitude/latitude,
  `application/geo+json`), `Problem` (every error,
  `application/problem+json`, `scalablemap.formats.problem`); /metrics is `text/plain` in Prometheus' text
  exposition format (its `version` parameter is the client library's).
- The prediction request: the multipart body with its six image parts and the `calibration` part (JSON, with
  the bounds `scalablemap.schema` enforces where JSON Schema can say them), the query parameters without a
  meaningless `null` alternative, and the `X-Request-Timeout-Ms` header.
- Errors: each operation lists the statuses it answers with the `Problem` schema (and `Retry-After` where it is
  always sent); FastAPI's default 422 (`HTTPValidationError` as `application/json`) is replaced, since the
  service never sends it.

tests/test_contract.py fuzzes this document against a live server with schemathesis (all checks).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from scalablemap.formats.problem import MAX_ERRORS, PROBLEM_MEDIA_TYPE
from scalablemap.geometry import CAMERA_ORDER
from scalablemap.schema import (
    FOCAL_RANGE_X_SIZE,
    MAX_GLOBAL_TRANSLATION_M,
    MAX_PIXEL_VALUE,
    MAX_RIG_TRANSLATION_M,
    MIN_FOCAL_PX,
    PRINCIPAL_POINT_MARGIN,
    QUATERNION_NORM_TOLERANCE,
    Calibration,
)

METRICS_MEDIA_TYPE = "text/plain"  # Prometheus text exposition; the answer adds version= and charset=utf-8


# --- response bodies -------------------------------------------------------------------------------------------------
class Liveness(BaseModel):
    """/healthz 200: the process and its event loop answer (the model may still be loading)."""

    status: Literal["alive"]
    state: Literal["loading", "warming", "ready", "failed"]
    draining: bool


class LivenessFailed(BaseModel):
    """/healthz 503: the model load failed or the inference worker died; restart the process."""

    status: Literal["failed", "dead"]
    reason: str


class Ready(BaseModel):
    """/readyz 200: loaded, warm, not draining."""

    status: Literal["ready"]


class NotReady(BaseModel):
    """/readyz 503 (with Retry-After): loading, warming, failed or draining."""

    status: Literal["not_ready"]
    reason: str


class FieldError(BaseModel):
    field: str = Field(description="the offending input: a part, a calibration path, query.X, header.X or body")
    message: str


class Problem(BaseModel):
    """RFC 9457 problem details, as `application/problem+json`."""

    type: str = Field(description="https://scalablemap.dev/problems/<slug>")
    title: str
    status: int = Field(ge=400, le=599)
    detail: str
    instance: str = Field(description="the request path ('' when the HTTP layer answered)")
    request_id: str | None = Field(default=None, description="X-Request-Id of the request, when known")
    errors: list[FieldError] = Field(max_length=MAX_ERRORS, description=f"at most {MAX_ERRORS} entries")
    errors_total: int | None = Field(
        default=None, ge=0, description="how many errors there were, when some were left off"
    )


class Size(BaseModel):
    height: int
    width: int


class ServiceInfo(BaseModel):
    """The limits a client must respect (`/v1/model` -> service)."""

    model_config = ConfigDict(extra="allow")

    version: str
    max_batch_size: int
    max_wait_ms: float
    max_queue: int
    max_body_bytes: int
    max_image_bytes: int
    max_image_pixels: int
    auth: bool
    max_uploads: int
    max_upload_bytes: int
    body_stall_timeout_s: float
    body_min_rate: int
    max_decode_pixels: int | None = Field(description="full-size decode cap (PNG, progressive JPEG), pixels")
    memory_bound_bytes: int | None = Field(description="worst-case resident memory for these settings (bytes)")
    tracing: dict[str, Any] | None = Field(
        None, description="OpenTelemetry traces: enabled, and when on the exporters and the sampler (OTEL_*)"
    )


class ModelInfo(BaseModel):
    """/v1/model: the served model (ranges in the ego frame, metres) and the service's limits. Members beyond
    these may be added; clients ignore what they do not know."""

    model_config = ConfigDict(extra="allow")

    preset: str | None = None
    checkpoint_sha256: str | None = None
    weights: str | None = None
    device: str | None = None
    batch_mode: str | None = None
    classes: list[str]
    camera_order: list[str]
    x_range: list[float] = Field(min_length=2, max_length=2)
    y_range: list[float] = Field(min_length=2, max_length=2)
    input_size: Size | None = Field(None, description="each camera is resized to this (a client downscales to it)")
    crop_top: int | None = Field(None, ge=0, description="rows of the resized image dropped at the top")
    padded_size: Size | None = Field(None, description="the network's input: the cropped image zero-padded")
    config_sha256: str | None = None
    model_card: dict[str, Any] | None = Field(
        None,
        description="the checkpoint's model card (scalablemap.model.card): training_data (kind synthetic | nuscenes, "
        "seeds, samples), steps, preset, heldout results (mAP and per-class APs as fractions, protocol, data), "
        "intended_use, limitations, real_model; null when the weights carry none or it is malformed "
        "(model_card_error says why)",
    )
    frame: dict[str, Any]
    service: ServiceInfo


class Geometry(BaseModel):
    type: Literal["LineString", "Polygon"]
    coordinates: list[Any] = Field(
        description="LineString: [[x, y], ...]; Polygon: [ring], the ring closed and counter-clockwise; metres"
    )


class FeatureProperties(BaseModel):
    model_config = ConfigDict(extra="allow")

    category: Literal["divider", "ped_crossing", "boundary"]
    score: float = Field(ge=0, le=1, description="the score of `category`, the query's best")
    query_id: int | None = Field(None, description="the decoder query; each comes once (answer contract 2)")
    class_scores: dict[str, float] | None = Field(
        None, description="every category's score for this query: {divider, ped_crossing, boundary}"
    )


class Feature(BaseModel):
    type: Literal["Feature"]
    id: int | str | None = None
    geometry: Geometry
    properties: FeatureProperties


class FeatureCollection(BaseModel):
    """/v1/predict 200 (application/json): map elements in the nuScenes ego frame (x forward, y left, metres,
    origin at the rear axle on the ground), best first; `timing` is last (left out with timing=false)."""

    model_config = ConfigDict(extra="allow")

    type: Literal["FeatureCollection"]
    profile: str
    frame: dict[str, Any]
    model: dict[str, Any] | None = Field(
        description="preset, checkpoint_sha256, weights, config_sha256, version and contract (2: one element per "
        "query, docs/service.md)"
    )
    sample_id: str | None
    features: list[Feature]
    dropped_non_finite: int | None = None
    global_frame: dict[str, Any] | None = None
    global_features: list[Feature] | None = None
    timing: dict[str, float] | None = None


class WGS84FeatureCollection(BaseModel):
    """/v1/predict 200 with crs=wgs84 (application/geo+json): the same elements as RFC 7946 GeoJSON, positions
    [longitude, latitude] in degrees (WGS 84), outer rings counter-clockwise; `properties` records the CRS and the
    georeference (ego pose and map origin) the conversion used."""

    model_config = ConfigDict(extra="allow")

    type: Literal["FeatureCollection"]
    profile: str
    frame: dict[str, Any]
    model: dict[str, Any] | None = None
    sample_id: str | None = None
    properties: dict[str, Any]
    features: list[Feature]
    dropped_non_finite: int | None = None
    timing: dict[str, float] | None = None


# --- the prediction request ------------------------------------------------------------------------------------------
def _num(lo: float, hi: float) -> dict:
    return {"type": "number", "minimum": lo, "maximum": hi}


def _pose_schema(max_t: float, what: str) -> dict:
    return {
        "type": "object",
        "description": what,
        "required": ["translation", "rotation"],
        "additionalProperties": False,
        "properties": {
            "translation": {
                "type": "array",
                "description": "[x, y, z] metres",
                "items": _num(-max_t, max_t),
                "minItems": 3,
                "maxItems": 3,
            },
            "rotation": {
                "type": "array",
                "description": f"unit quaternion [w, x, y, z] (norm within {QUATERNION_NORM_TOLERANCE:g} of 1; "
                "it is normalised)",
                "items": _num(-1 - QUATERNION_NORM_TOLERANCE, 1 + QUATERNION_NORM_TOLERANCE),
                "minItems": 4,
                "maxItems": 4,
            },
        },
    }


def _sample_id_schema() -> dict:
    """`Calibration.sample_id` as the schema declares it (a string of bounded length, or null)."""
    return {"anyOf": Calibration.model_json_schema()["properties"]["sample_id"]["anyOf"]}


def calibration_schema() -> dict:
    """JSON Schema of the `calibration` part: the bounds of `scalablemap.schema` that JSON Schema can state (the
    rest, such as focal lengths and principal points plausible for each image's size, are in the descriptions
    and answered 422)."""
    big = MAX_PIXEL_VALUE
    lo, hi = FOCAL_RANGE_X_SIZE
    row = {"type": "array", "minItems": 3, "maxItems": 3}
    intrinsics = {
        "type": "array",
        "description": "3x3 pinhole matrix of the image as sent, pixels: [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]; "
        f"fx, fy in [{MIN_FOCAL_PX:g}, {big:g}] and within {lo:g}-{hi:g}x the image size, |skew| <= fx, the "
        f"principal point within {PRINCIPAL_POINT_MARGIN:g} of an image's size outside the image",
        "minItems": 3,
        "maxItems": 3,
        "prefixItems": [
            {**row, "prefixItems": [_num(MIN_FOCAL_PX, big), _num(-big, big), _num(-big, big)]},
            {**row, "prefixItems": [{"const": 0}, _num(MIN_FOCAL_PX, big), _num(-big, big)]},
            {**row, "prefixItems": [{"const": 0}, {"const": 0}, {"const": 1}]},
        ],
        "items": False,
    }
    camera = {
        "type": "object",
        "required": ["intrinsics", "sensor2ego"],
        "additionalProperties": False,
        "properties": {
            "intrinsics": intrinsics,
            "sensor2ego": _pose_schema(
                MAX_RIG_TRANSLATION_M, f"camera -> ego; the camera within {MAX_RIG_TRANSLATION_M:g} m of the rear axle"
            ),
        },
    }
    return {
        "type": "object",
        "required": ["cameras"],
        "additionalProperties": False,
        "properties": {
            "cameras": {
                "type": "object",
                "required": list(CAMERA_ORDER),
                "additionalProperties": False,
                "properties": dict.fromkeys(CAMERA_ORDER, camera),
            },
            "ego_pose": {
                "anyOf": [_pose_schema(MAX_GLOBAL_TRANSLATION_M, "optional ego -> global pose"), {"type": "null"}]
            },
            "sample_id": _sample_id_schema(),
        },
    }


def predict_request_body(limits) -> dict:
    """The OpenAPI requestBody of POST /v1/predict for `limits` (service.parsing.Limits)."""
    image = {
        "type": "string",
        "format": "binary",
        "contentMediaType": "image/jpeg",
        "description": f"JPEG or PNG (sniffed from the bytes), at most {limits.max_image_bytes} bytes, "
        f"{limits.max_image_pixels} pixels and {limits.max_image_side} px a side; PNG and progressive JPEG at "
        "most the full-size decode cap (`/v1/model` service.max_decode_pixels)",
    }
    return {
        "required": True,
        "description": f"multipart/form-data: the six camera images and `calibration`; at most "
        f"{limits.max_body_bytes} bytes and {limits.max_parts} parts",
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": [*CAMERA_ORDER, "calibration"],
                    "additionalProperties": False,
                    "properties": {
                        **{c: {**image, "description": f"{c}: " + image["description"]} for c in CAMERA_ORDER},
                        "calibration": {
                            **calibration_schema(),
                            "description": f"JSON, at most {limits.max_calibration_bytes} bytes",
                        },
                    },
                },
                "encoding": {
                    **{c: {"contentType": "image/jpeg, image/png"} for c in CAMERA_ORDER},
                    "calibration": {"contentType": "application/json"},
                },
            }
        },
    }


# --- what each route declares (`responses=`, `openapi_extra`) ------------------------------------------------------
PROBLEM_REF = {"$ref": "#/components/schemas/Problem"}
_RETRY_AFTER = {
    "Retry-After": {"description": "seconds to wait before retrying", "required": True, "schema": {"type": "string"}}
}

# status -> (description, always with Retry-After)
PREDICT_ERRORS = {
    400: ("bad X-Request-Timeout-Ms, Content-Length or multipart framing", False),
    406: ("Accept allows neither application/json nor image/png", False),
    408: ("the body stalled or arrived below body_min_rate (connection closed)", False),
    413: ("body, part, image or decode size over its limit, or too many parts", False),
    415: ("not multipart/form-data", False),
    422: ("invalid parts, images, calibration or query parameters", False),
    500: ("inference failed", False),
    503: ("uploads full, queue full, deadline unmeetable, not ready or draining", True),
    504: ("X-Request-Timeout-Ms passed before execution", False),
}


def problem_responses(errors: dict[int, tuple[str, bool]]) -> dict:
    """`responses=` entries of the problem+json answers (a declared 422 also replaces FastAPI's default one,
    `HTTPValidationError` as application/json, which the service never sends)."""
    out = {}
    for status, (description, retry_after) in errors.items():
        r: dict = {"description": description, "content": {PROBLEM_MEDIA_TYPE: {"schema": PROBLEM_REF}}}
        if retry_after:
            r["headers"] = dict(_RETRY_AFTER)
        out[status] = r
    return out


def _json(model: type[BaseModel], description: str | None = None, retry_after: bool = False) -> dict:
    r: dict = {"model": model, "description": description or (model.__doc__ or "").strip()}
    if retry_after:
        r["headers"] = dict(_RETRY_AFTER)
    return r


HEALTHZ_RESPONSES = {
    200: _json(Liveness),
    503: _json(LivenessFailed, "the model load failed or the inference worker stopped"),
}
READYZ_RESPONSES = {
    200: _json(Ready),
    503: _json(NotReady, "not ready: loading, warming, failed or draining", retry_after=True),
}
MODEL_RESPONSES = {200: _json(ModelInfo), **problem_responses({503: ("the model is not ready", True)})}
METRICS_RESPONSES = {
    200: {
        "description": "Prometheus text exposition format (text/plain; version=...; charset=utf-8)",
        "content": {METRICS_MEDIA_TYPE: {"schema": {"type": "string"}}},
    }
}
PREDICT_RESPONSES = {
    200: {
        "model": FeatureCollection,
        "description": "map elements in the nuScenes ego frame (x forward, y left, metres, origin at the rear axle on "
        "the ground) as a FeatureCollection (application/json; the ego frame is not RFC 7946's WGS 84); with "
        "crs=wgs84 the same elements as RFC 7946 GeoJSON in longitude/latitude (application/geo+json); or a PNG "
        "picture of them (ego frame) with Accept: image/png. Timings are in the last member, `timing` (left out "
        "with timing=false, which makes identical requests' bodies identical), and in the Server-Timing and "
        "X-Timing headers.",
        "content": {
            "application/geo+json": {"schema": {"$ref": "#/components/schemas/WGS84FeatureCollection"}},
            "image/png": {"schema": {"type": "string", "format": "binary"}},
        },
    },
    **problem_responses(PREDICT_ERRORS),
}
COMPONENT_MODELS = (Problem, WGS84FeatureCollection)
"""Models the routes refer to by `$ref` only (in a media type other than application/json), so FastAPI does not
collect them: `add_components` puts them into the document."""


def predict_openapi_extra(limits, max_request_timeout_ms: int) -> dict:
    """POST /v1/predict's `openapi_extra`: its multipart body (the limits are the app's) and the
    X-Request-Timeout-Ms header."""
    header = {
        "name": "X-Request-Timeout-Ms",
        "in": "header",
        "required": False,
        "description": "deadline in milliseconds from arrival; a request that cannot meet it is refused (503) or "
        "dropped from the queue (504)",
        "schema": {"type": "number", "exclusiveMinimum": 0, "maximum": max_request_timeout_ms},
    }
    return {"requestBody": predict_request_body(limits), "parameters": [header]}


def add_components(schema: dict) -> dict:
    """The schemas of `COMPONENT_MODELS` (and their definitions) into the document's components (in place)."""
    comps = schema.setdefault("components", {}).setdefault("schemas", {})
    for model in COMPONENT_MODELS:
        s = model.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, d in s.pop("$defs", {}).items():
            comps.setdefault(name, d)
        comps[model.__name__] = s
    return schema


__all__ = [
    "COMPONENT_MODELS",
    "HEALTHZ_RESPONSES",
    "METRICS_RESPONSES",
    "MODEL_RESPONSES",
    "PREDICT_ERRORS",
    "PREDICT_RESPONSES",
    "PROBLEM_REF",
    "READYZ_RESPONSES",
    "METRICS_MEDIA_TYPE",
    "Feature",
    "FeatureCollection",
    "Liveness",
    "LivenessFailed",
    "ModelInfo",
    "NotReady",
    "Problem",
    "Ready",
    "ServiceInfo",
    "WGS84FeatureCollection",
    "add_components",
    "calibration_schema",
    "predict_openapi_extra",
    "problem_responses",
    "predict_request_body",
]
