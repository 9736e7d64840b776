"""GET /v1/model (the served model: preset, classes, ranges in the ego frame, cameras, checkpoint, limits), GET /
(a pointer to the docs), and `model_member`, the `model` foreign member of every prediction."""

from __future__ import annotations

from fastapi import APIRouter

from scalablemap import __version__
from scalablemap.formats.mapworld import window_member
from scalablemap.geometry import EGO_FRAME

from ..contract import MODEL_RESPONSES, ModelInfo
from ..deps import PredictorDep, RuntimeDep
from ..protocol import Predictor
from ..runtime import Runtime
from ._json import JSONResponse

router = APIRouter()


def _info(rt: Runtime, predictor: Predictor) -> dict:
    """The loaded predictor's info (computed once at load, with its config hash), else the override's own."""
    return rt.model_info if predictor is rt.predictor else dict(predictor.info())


def model_member(rt: Runtime, predictor: Predictor) -> dict:
    """The `model` foreign member of a prediction (cached per predictor object)."""
    key = id(predictor)
    if key not in rt.model_members:
        info = _info(rt, predictor)
        rt.model_members[key] = {
            "preset": info.get("preset"),
            "checkpoint_sha256": info.get("checkpoint_sha256"),
            "weights": info.get("weights", "checkpoint"),
            "config_sha256": info.get("config_sha256"),
            "version": __version__,
            # the frame window of the answer's elements (the map tools read it from each label file)
            **(window_member(info["x_range"], info["y_range"]) if "x_range" in info and "y_range" in info else {}),
        }
    return rt.model_members[key]


@router.get(
    "/v1/model",
    summary="The served model: preset, classes, ranges, cameras, checkpoint, frame",
    responses=MODEL_RESPONSES,
)
async def model_route(rt: RuntimeDep, predictor: PredictorDep):
    info = dict(_info(rt, predictor))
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
        "max_uploads": s.max_uploads,
        "max_upload_bytes": s.max_upload_bytes,
        "body_stall_timeout_s": s.body_stall_timeout_s,
        "body_min_rate": s.body_min_rate,
        "max_decode_pixels": rt.memory.get("decode_pixel_cap"),
        "memory_bound_bytes": rt.memory.get("total"),
    }
    ModelInfo.model_validate(info)  # the contract (service/contract.py); the members keep their order
    return JSONResponse(info)


@router.get("/", include_in_schema=False)
async def root():
    return JSONResponse({"service": "scalablemap-serve", "version": __version__, "docs": "/docs", "frame": EGO_FRAME})


__all__ = ["model_member", "router"]
