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
from pydantic_core import PydanticCustomError

from scalablemap.geometry import CAMERA_ORDER, CLASSES

Category = Literal["divider", "ped_crossing", "boundary"]


# --- bounds (docs/service.md "Calibration bounds"): what a projectable calibration looks like --------------------
# The size-free bounds hold here, for every use of the schema (API, manifest, client); the image-size bounds need
# the image and are checked by `image_size_errors` (the service calls it once the image headers are read).
MAX_RIG_TRANSLATION_M = 20.0
"""|sensor2ego.translation| per axis, metres. The ego origin is the rear axle: a camera 20 m away from it is
outside any road vehicle a map model is used on (a 4-metre car is +-3 m, an 18.75 m articulated truck about
+-15 m); a larger value is a unit mistake (millimetres, a global position), which would project nothing."""
MAX_GLOBAL_TRANSLATION_M = 1e7
"""|translation| per axis of any pose, metres, and so of `ego_pose` (ego -> global): covers map/UTM coordinates
(northings up to 1e7 m) and Earth-centred ones (|x| <= 6.4e6 m) with float64 millimetres to spare."""
MIN_FOCAL_PX = 0.1
"""fx, fy lower bound, pixels: the image-size rule's floor (0.05 x the smallest image the service takes, 2 px)."""
MAX_PIXEL_VALUE = 1e6
"""|fx|, |fy|, |cx|, |cy|, |skew| upper bound, pixels: 50 x the side of a 20,000-pixel image."""
FOCAL_RANGE_X_SIZE = (0.05, 50.0)
"""fx / image width and fy / image height: a horizontal field of view from about 169 degrees to 1.1 degrees."""
QUATERNION_NORM_TOLERANCE = 1e-2
"""|norm - 1| of a rotation quaternion (w, x, y, z) before it is normalised: more is not a rotation."""
PRINCIPAL_POINT_MARGIN = 0.5
"""cx in [-0.5 W, 1.5 W], cy in [-0.5 H, 1.5 H]: the image extended by half its size on every side (crops)."""


def _at(path: tuple, message: str) -> PydanticCustomError:
    """A validation error `message` located `path` (e.g. (0, 0)) below the validated field: the service reports
    it at the field's location plus this path (`scalablemap.formats.problem.pydantic_errors`)."""
    return PydanticCustomError("calibration_bounds", message, {"path": path})


def _finite(values, what: str):
    flat = np.asarray(values, dtype=np.float64)
    bad = np.argwhere(~np.isfinite(flat))
    if len(bad):
        raise _at(tuple(int(i) for i in bad[0]), f"{what} contains a NaN or infinite value")
    return values


def _num(v: float) -> str:
    return f"{v:.6g}"


class Pose(BaseModel):
    """A rigid transform: translation [x, y, z] metres and rotation quaternion [w, x, y, z]."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]

    @field_validator("translation")
    @classmethod
    def _t_finite(cls, v):
        _finite(v, "translation")
        for i, c in enumerate(v):
            if abs(c) > MAX_GLOBAL_TRANSLATION_M:
                raise _at(
                    (i,),
                    f"translation[{i}] = {_num(c)} m is outside +-{MAX_GLOBAL_TRANSLATION_M:g} m (metres expected)",
                )
        return v

    @field_validator("rotation")
    @classmethod
    def _q_valid(cls, v):
        _finite(v, "rotation")
        n = math.sqrt(sum(c * c for c in v))
        if n < 1e-6:
            raise ValueError("rotation quaternion has zero norm")
        if abs(n - 1.0) > QUATERNION_NORM_TOLERANCE:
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
        """Size-free rules: finite, last row [0, 0, 1], upper triangular, fx, fy in [MIN_FOCAL_PX,
        MAX_PIXEL_VALUE], |cx|, |cy|, |skew| <= MAX_PIXEL_VALUE and |skew| <= fx (the image-size rules are in
        `image_size_errors`)."""
        _finite(v, "intrinsics")
        K = np.asarray(v, dtype=np.float64)
        if not np.allclose(K[2], [0.0, 0.0, 1.0], atol=1e-6):
            raise _at((2,), f"intrinsics last row must be [0, 0, 1], got {[_num(c) for c in K[2]]}")
        for (r, c), name in (((0, 0), "fx"), ((1, 1), "fy")):
            f = K[r, c]
            if not MIN_FOCAL_PX <= f <= MAX_PIXEL_VALUE:
                raise _at(
                    (r, c),
                    f"{name} (intrinsics[{r}][{c}]) = {_num(f)} must be a focal length in pixels in "
                    f"[{MIN_FOCAL_PX:g}, {MAX_PIXEL_VALUE:g}]",
                )
        for (r, c), name in (((0, 2), "cx"), ((1, 2), "cy"), ((0, 1), "skew")):
            if abs(K[r, c]) > MAX_PIXEL_VALUE:
                raise _at(
                    (r, c), f"{name} (intrinsics[{r}][{c}]) = {_num(K[r, c])} is outside +-{MAX_PIXEL_VALUE:g} pixels"
                )
        if abs(K[0, 1]) > K[0, 0]:
            raise _at((0, 1), f"skew (intrinsics[0][1]) = {_num(K[0, 1])} is larger than fx = {_num(K[0, 0])}")
        if abs(K[1, 0]) > 1e-6 * K[1, 1]:
            raise _at((1, 0), f"intrinsics[1][0] must be 0 (a pinhole matrix is upper triangular), got {_num(K[1, 0])}")
        return v

    @field_validator("sensor2ego")
    @classmethod
    def _rig_sized(cls, v):
        for i, c in enumerate(v.translation):
            if abs(c) > MAX_RIG_TRANSLATION_M:
                raise _at(
                    ("translation", i),
                    f"translation[{i}] = {_num(c)} m puts the camera more than {MAX_RIG_TRANSLATION_M:g} m from the "
                    "ego origin (camera -> ego, metres expected)",
                )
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


def image_size_errors(calibration: Calibration, sizes) -> list[dict]:
    """The image-size rules of the calibration, for images of `sizes` {camera: (W, H) or None (unknown: skipped)}:
    fx in [0.05, 50] x W, fy in [0.05, 50] x H (FOCAL_RANGE_X_SIZE), cx in [-0.5 W, 1.5 W], cy in [-0.5 H, 1.5 H]
    (PRINCIPAL_POINT_MARGIN). W, H are the size the intrinsics refer to (the image as sent).

    Returns pydantic-style errors [{"loc": ("cameras", cam, "intrinsics", row, col), "msg": ...}], at most one
    per camera, in CAMERA_ORDER; [] when all is plausible. The service answers them as 422 invalid-calibration."""
    lo, hi = FOCAL_RANGE_X_SIZE
    m = PRINCIPAL_POINT_MARGIN
    out = []
    for cam in CAMERA_ORDER:
        size = sizes.get(cam) if cam in calibration.cameras else None
        if size is None:
            continue
        W, H = float(size[0]), float(size[1])
        K = calibration.cameras[cam].intrinsics
        checks = (
            ((0, 0), "fx", K[0][0], lo * W, hi * W, f"{lo:g} to {hi:g} x the image width {W:g}"),
            ((1, 1), "fy", K[1][1], lo * H, hi * H, f"{lo:g} to {hi:g} x the image height {H:g}"),
            ((0, 2), "cx", K[0][2], -m * W, (1 + m) * W, f"the image width {W:g} extended by {m:g} x on each side"),
            ((1, 2), "cy", K[1][2], -m * H, (1 + m) * H, f"the image height {H:g} extended by {m:g} x on each side"),
        )
        for (r, c), name, v, a, b, why in checks:
            if not a <= v <= b:
                out.append(
                    {
                        "loc": ("cameras", cam, "intrinsics", r, c),
                        "msg": f"{name} (intrinsics[{r}][{c}]) = {_num(v)} px is implausible for a {size[0]}x{size[1]} "
                        f"image: expected [{_num(a)}, {_num(b)}] ({why}); are the intrinsics those of the image as sent?",
                    }
                )
                break
    return out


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
    timestamp: int | None = Field(default=None, ge=0)  # microseconds (drives of `synth --town`)
    drive_id: str | None = Field(default=None, min_length=1, max_length=128)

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
    "FOCAL_RANGE_X_SIZE",
    "MAX_GLOBAL_TRANSLATION_M",
    "MAX_PIXEL_VALUE",
    "MAX_RIG_TRANSLATION_M",
    "MIN_FOCAL_PX",
    "QUATERNION_NORM_TOLERANCE",
    "PRINCIPAL_POINT_MARGIN",
    "Calibration",
    "CameraCalibration",
    "Category",
    "ManifestSample",
    "MapElement",
    "Pose",
    "VectorElement",
    "image_size_errors",
]
