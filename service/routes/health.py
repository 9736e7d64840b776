"""GET /healthz (liveness: cheap, never blocked by the model) and GET /readyz (loaded, warm, not draining)."""

from __future__ import annotations

from fastapi import APIRouter

from ..deps import RuntimeDep
from ._json import JSONResponse

router = APIRouter()


@router.get("/healthz", summary="Liveness (cheap, never blocked by the model)")
async def healthz(rt: RuntimeDep):
    b = rt.batcher
    if rt.state == "failed":
        return JSONResponse({"status": "failed", "reason": rt.reason}, status_code=503)
    if b is not None and not b.alive and not rt.draining:
        return JSONResponse({"status": "dead", "reason": "inference worker stopped"}, status_code=503)
    return JSONResponse({"status": "alive", "state": rt.state, "draining": rt.draining})


@router.get("/readyz", summary="Readiness: loaded, warm and not draining")
async def readyz(rt: RuntimeDep):
    ok, reason = rt.readiness()
    if ok:
        return JSONResponse({"status": "ready"})
    return JSONResponse(
        {"status": "not_ready", "reason": reason},
        status_code=503,
        headers={"Retry-After": "1" if reason == "draining" else "5"},
    )


__all__ = ["router"]
