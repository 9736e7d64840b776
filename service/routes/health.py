"""GET /healthz (liveness: cheap, never blocked by the model) and GET /readyz (loaded, warm, not draining)."""

from __future__ import annotations

from fastapi import APIRouter

from ..contract import HEALTHZ_RESPONSES, READYZ_RESPONSES, Liveness, LivenessFailed, NotReady, Ready
from ..deps import RuntimeDep
from ._json import JSONResponse

router = APIRouter()


def _body(model, **members) -> dict:
    """`members` checked against the route's response model (service/contract.py): the body is the contract."""
    return model(**members).model_dump(exclude_none=True)


@router.get("/healthz", summary="Liveness (cheap, never blocked by the model)", responses=HEALTHZ_RESPONSES)
async def healthz(rt: RuntimeDep):
    b = rt.batcher
    if rt.state == "failed":
        return JSONResponse(_body(LivenessFailed, status="failed", reason=rt.reason), status_code=503)
    if b is not None and not b.alive and not rt.draining:
        return JSONResponse(_body(LivenessFailed, status="dead", reason="inference worker stopped"), status_code=503)
    return JSONResponse(_body(Liveness, status="alive", state=rt.state, draining=rt.draining))


@router.get("/readyz", summary="Readiness: loaded, warm and not draining", responses=READYZ_RESPONSES)
async def readyz(rt: RuntimeDep):
    ok, reason = rt.readiness()
    if ok:
        return JSONResponse(_body(Ready, status="ready"))
    return JSONResponse(
        _body(NotReady, status="not_ready", reason=reason),
        status_code=503,
        headers={"Retry-After": "1" if reason == "draining" else "5"},
    )


__all__ = ["router"]
