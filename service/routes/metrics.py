"""GET /metrics: the Prometheus exposition of the runtime's registry (service/metrics.py)."""

from __future__ import annotations

from fastapi import APIRouter
from starlette.responses import Response

from ..contract import METRICS_RESPONSES
from ..deps import RuntimeDep

router = APIRouter()


@router.get("/metrics", summary="Prometheus metrics", response_class=Response, responses=METRICS_RESPONSES)
async def metrics_route(rt: RuntimeDep):
    body, ctype = rt.metrics.render()
    return Response(body, media_type=ctype)


__all__ = ["router"]
