"""scalablemap.client: typed sync/async HTTP client of the ScalableMap service, labeling pipeline and rendering.

Base install only (httpx, pydantic, numpy, pillow, shapely): nothing here imports torch, FastAPI, scalablemap.model or
scalablemap.service. Every coordinate is in the nuScenes ego frame: x forward, y left, z up, metres, origin at the
centre of the rear axle on the ground.

    from scalablemap.client import MapClient, calibration_from_nuscenes
    with MapClient("http://localhost:8000") as client:
        pred = client.predict(images, calibration)   # MapPrediction
        pred.render("bev.png")

Modules are private and re-exported here; `scalablemap.client.render` (pictures) and `scalablemap.client.label`
(the `scalablemap label` command) are public modules.
"""

from scalablemap.client._async import AsyncMapClient
from scalablemap.client._base import (
    NOT_GIVEN,
    BaseMapClient,
    downscale_image,
    encode_image,
    read_image_file,
    scaled_calibration,
)
from scalablemap.client._client import MapClient
from scalablemap.client._errors import (
    APIConnectionError,
    APIResponseValidationError,
    APIStatusError,
    APITimeoutError,
    AuthenticationError,
    BadRequestError,
    GatewayTimeoutError,
    InternalServerError,
    InvalidInputError,
    MapClientError,
    PayloadTooLargeError,
    RateLimitError,
    ServiceUnavailableError,
    UnprocessableEntityError,
    UnsupportedMediaTypeError,
)
from scalablemap.client._types import MapPrediction, ModelInfo, PredictedElement
from scalablemap.client.calibration import (
    Calibration,
    calibration_from_manifest,
    calibration_from_nuscenes,
    resize_calibration,
)

__all__ = [
    "APIConnectionError",
    "APIResponseValidationError",
    "APIStatusError",
    "APITimeoutError",
    "AsyncMapClient",
    "AuthenticationError",
    "BadRequestError",
    "BaseMapClient",
    "Calibration",
    "GatewayTimeoutError",
    "InternalServerError",
    "InvalidInputError",
    "MapClient",
    "MapClientError",
    "MapPrediction",
    "ModelInfo",
    "NOT_GIVEN",
    "PayloadTooLargeError",
    "PredictedElement",
    "RateLimitError",
    "ServiceUnavailableError",
    "UnprocessableEntityError",
    "UnsupportedMediaTypeError",
    "calibration_from_manifest",
    "calibration_from_nuscenes",
    "downscale_image",
    "encode_image",
    "read_image_file",
    "resize_calibration",
    "scaled_calibration",
]
