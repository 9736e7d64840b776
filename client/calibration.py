"""Calibration constructors. `Calibration` is `scalablemap.schema.Calibration` (the API's `calibration` part).

Frames: each camera's `sensor2ego` is the camera -> ego pose (nuScenes `calibrated_sensor`), `ego_pose` is
ego -> global (nuScenes `ego_pose`). Ego frame: x forward, y left, z up, metres, origin rear axle on the ground.
Intrinsics are those of the image as sent: rescale them with `resize_calibration` when resizing images.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import ValidationError

from scalablemap.geometry import CAMERA_ORDER
from scalablemap.schema import Calibration, CameraCalibration, ManifestSample, Pose


def _pose(rec: Any, what: str) -> Pose:
    if isinstance(rec, Pose):
        return rec
    if not isinstance(rec, Mapping) or "translation" not in rec or "rotation" not in rec:
        raise ValueError(f"{what}: needs 'translation' [x, y, z] and 'rotation' [w, x, y, z]")
    try:
        return Pose(translation=tuple(rec["translation"]), rotation=tuple(rec["rotation"]))
    except (ValidationError, TypeError) as e:
        raise ValueError(f"{what}: {e}") from e


def calibration_from_manifest(sample: ManifestSample | Mapping) -> Calibration:
    """The calibration of one manifest line (a `ManifestSample` or its dict); carries its sample_id and ego pose."""
    if not isinstance(sample, ManifestSample):
        try:
            sample = ManifestSample.model_validate(sample)
        except ValidationError as e:
            raise ValueError(f"invalid manifest sample: {e}") from e
    return sample.calibration()


def calibration_from_nuscenes(
    records: Mapping[str, Mapping],
    ego_pose: Mapping | Pose | None = None,
    *,
    sample_id: str | None = None,
) -> Calibration:
    """From nuScenes `calibrated_sensor` records: {camera: {translation, rotation (w, x, y, z), camera_intrinsic}}.

    Records are sensor -> ego, as in nuScenes. `ego_pose` is an `ego_pose` record (ego -> global) or a Pose.
    Extra keys of the records (token, sensor_token, ...) are ignored. Raises ValueError naming the camera.
    """
    if not isinstance(records, Mapping):
        raise ValueError("records must map camera names to calibrated_sensor records")
    cams: dict[str, CameraCalibration] = {}
    for name, rec in records.items():
        if not isinstance(rec, Mapping) or "camera_intrinsic" not in rec:
            raise ValueError(f"{name}: calibrated_sensor record needs 'camera_intrinsic' (3x3)")
        try:
            K = tuple(tuple(float(v) for v in row) for row in rec["camera_intrinsic"])
            cams[name] = CameraCalibration(intrinsics=K, sensor2ego=_pose(rec, name))
        except (ValidationError, TypeError) as e:
            raise ValueError(f"{name}: {e}") from e
    try:
        return Calibration(
            cameras=cams,
            ego_pose=None if ego_pose is None else _pose(ego_pose, "ego_pose"),
            sample_id=sample_id,
        )
    except ValidationError as e:
        raise ValueError(f"invalid calibration: {e}") from e


def resize_calibration(calibration: Calibration, scales: Mapping[str, tuple[float, float]] | float) -> Calibration:
    """The calibration for resized images: per camera (sx, sy), or one factor for all (u' = sx * u, v' = sy * v)."""
    out = {}
    for name in CAMERA_ORDER:
        cam = calibration.cameras[name]
        s = scales if isinstance(scales, (int, float)) else scales.get(name, (1.0, 1.0))
        sx, sy = (float(s), float(s)) if isinstance(s, (int, float)) else (float(s[0]), float(s[1]))
        K = [list(r) for r in cam.intrinsics]
        K[0] = [K[0][0] * sx, K[0][1] * sx, K[0][2] * sx]
        K[1] = [K[1][0] * sy, K[1][1] * sy, K[1][2] * sy]
        out[name] = CameraCalibration(intrinsics=tuple(tuple(r) for r in K), sensor2ego=cam.sensor2ego)
    return calibration.model_copy(update={"cameras": out})


__all__ = ["Calibration", "calibration_from_manifest", "calibration_from_nuscenes", "resize_calibration"]
