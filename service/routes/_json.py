"""The service's default JSON response class (orjson)."""

from __future__ import annotations

import orjson
from starlette import responses


class JSONResponse(responses.JSONResponse):
    """Starlette's JSONResponse rendered by orjson (a subclass, so FastAPI documents the route's declared model as
    the application/json body)."""

    def render(self, content) -> bytes:
        return orjson.dumps(content)


__all__ = ["JSONResponse"]
