"""Typed schemas shared by the HTTP API, the dataset manifest and the client (pydantic, no torch).

One calibration schema serves three places: the `calibration` part of `POST /v1/predict`, the `cameras` /
`ego_pose` fields of a manifest line, and `scalablemap.client.Calibration`.

Frames: `sensor2ego` is the pose of the camera in the ego frame (camera -> ego), `ego_pose` is ego -> global.
The ego frame is nuScenes': x forward, y left, z up, metres, origin at the rear axle on the ground.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from scalablemap.geometry import CAMERA_ORDER, CLASSES

Category = Literal["divider", "ped_crossing", "boundary"]


def _finite(values, what: str):
    for v in np.asarray(values, dtype=np.float64).ravel():
        if not math.isfinite(v):
            raise ValueError(f"{what} contains a NaN or infinite value")
    return values


class Pose(BaseModel):
    """A rigid transform: translation [x, y, z] metres and rotation quaternion [w, x, y, z]."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]

    @field_validator("translation")
    @classmethod
    def _t_finite(cls, v):
        return _finite(v, "translation")

    @field_validator("rotation")
    @classmethod
    def _q_valid(cls, v):
        _finite(v, "rotation")
        n = math.sqrt(sum(c * c for c in v))
        if n < 1e-6:
            raise ValueError("rotation quaternion has zero norm")
        if abs(n - 1.0) > 1e-2:
            raise ValueError(f"rotation quaternion must be unit length (w, x, y, z), got norm {n:.4f}")
        return tuple(c / n for c in v)


class CameraCalibration(BaseModel):
    """One camera: 3x3 pinhole intrinsics (of the image as sent) and the camera -> ego pose."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    intrinsics: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    sensor2ego: Pose

    @field_validator("intrinsics")
    @classmethod
    def _k_valid(cls, v):
        _finite(v, "intrinsics")
        K = np.asarray(v, dtype=np.float64)
        if abs(np.linalg.det(K)) < 1e-9 or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError("intrinsics matrix is singular or has non-positive focal lengths")
        if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-6):
            raise ValueError("intrinsics last row must be [0, 0, 1]")
        return v


class Calibration(BaseModel):
    """The six cameras' calibration, plus optional ego pose and sample id (the API's `calibration` part)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    cameras: dict[str, CameraCalibration]
    ego_pose: Pose | None = None
    sample_id: str | None = Field(default=None, max_length=512)

    @field_validator("cameras")
    @classmethod
    def _six_cameras(cls, v):
        unknown = sorted(set(v) - set(CAMERA_ORDER))
        if unknown:
            raise ValueError(f"unknown camera(s) {unknown}; expected {list(CAMERA_ORDER)}")
        missing = [c for c in CAMERA_ORDER if c not in v]
        if missing:
            raise ValueError(f"missing camera(s) {missing}")
        return {c: v[c] for c in CAMERA_ORDER}

    # Convenience accessors (numpy) in model camera order.
    def intrinsics_array(self) -> np.ndarray:
        """(6, 3, 3) in CAMERA_ORDER."""
        return np.array([self.cameras[c].intrinsics for c in CAMERA_ORDER], dtype=np.float64)

    def ego2img_array(self, scales=None) -> np.ndarray:
        """(6, 4, 4) ego->image matrices in CAMERA_ORDER; scales: per camera (sx, sy) for resized images."""
        from scalablemap.geometry import ego_to_image

        out = []
        for i, c in enumerate(CAMERA_ORDER):
            cam = self.cameras[c]
            s = (1.0, 1.0) if scales is None else scales[i]
            out.append(ego_to_image(cam.intrinsics, cam.sensor2ego.translation, cam.sensor2ego.rotation, s))
        return np.stack(out)


class VectorElement(BaseModel):
    """A ground-truth map element in ego metres (manifest `vectors`)."""

    model_config = ConfigDict(extra="forbid")

    category: Category
    points: list[tuple[float, float]] = Field(min_length=2)
    closed: bool = False

    @field_validator("points")
    @classmethod
    def _pts_finite(cls, v):
        return _finite(v, "points")


class MapElement(BaseModel):
    """A predicted map element: category, score in [0, 1], points (P, 2) in ego metres, closed flag."""

    model_config = ConfigDict(extra="ignore")

    category: Category
    score: float = Field(ge=0.0, le=1.0)
    points: list[tuple[float, float]] = Field(min_length=2)
    closed: bool = False


class ManifestSample(BaseModel):
    """One line of `manifest.jsonl` (see docs/dataset-format.md). Paths are relative to the manifest's folder."""

    model_config = ConfigDict(extra="forbid")

    sample_id: str = Field(min_length=1, max_length=512)
    images: dict[str, str]
    cameras: dict[str, CameraCalibration]
    ego_pose: Pose | None = None
    vectors: list[VectorElement] | None = None
    drivable_mask: str | None = None
    meta: dict | None = None

    @model_validator(mode="after")
    def _cameras_match(self):
        Calibration(cameras=self.cameras)  # same checks as the API
        missing = [c for c in CAMERA_ORDER if c not in self.images]
        unknown = sorted(set(self.images) - set(CAMERA_ORDER))
        if missing or unknown:
            raise ValueError(f"images: missing {missing}, unknown {unknown}")
        self.images = {c: self.images[c] for c in CAMERA_ORDER}
        return self

    def calibration(self) -> Calibration:
        return Calibration(cameras=self.cameras, ego_pose=self.ego_pose, sample_id=self.sample_id)


__all__ = [
    "CAMERA_ORDER",
    "CLASSES",
    "Calibration",
    "CameraCalibration",
    "Category",
    "ManifestSample",
    "MapElement",
    "Pose",
    "VectorElement",
]
