"""Frames and camera geometry, numpy only (shared by the model, data, service and client).

Frame convention (everything user-facing): the nuScenes ego frame, x forward, y left, z up, metres,
origin at the centre of the rear axle projected onto the ground. Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

import numpy as np

# Model order of the cameras (the MapTR/BEVFormer info-converter order). Always map by name.
CAMERA_ORDER: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)

# Class index = position in this tuple; background = len(CLASSES).
CLASSES: tuple[str, ...] = ("divider", "ped_crossing", "boundary")

# Description of the output frame, embedded in every user-facing output.
EGO_FRAME: dict = {
    "name": "ego",
    "description": "nuScenes vehicle (ego) frame",
    "axes": {"x": "forward", "y": "left", "z": "up"},
    "units": "metres",
    "origin": "centre of the rear axle, projected onto the ground",
}


def quat_to_rot(q) -> np.ndarray:
    """(w, x, y, z) quaternion (normalised here) -> 3x3 rotation matrix."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"quaternion must have 4 components (w, x, y, z), got shape {q.shape}")
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-8:
        raise ValueError("quaternion has zero or non-finite norm")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R) -> np.ndarray:
    """3x3 rotation -> (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    t = np.trace(R)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def pose_matrix(translation, rotation) -> np.ndarray:
    """4x4 transform [[R(q), t], [0, 1]] from a translation and a (w, x, y, z) quaternion."""
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(rotation)
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def ego_to_image(intrinsics, translation, rotation, scale=(1.0, 1.0)) -> np.ndarray:
    """4x4 ego->image matrix: S . K~ . T_cam<-ego, for a camera whose sensor2ego is (translation, rotation).

    `scale` = (sx, sy) applied to the pixel axes for a resized image (u' = sx * u, v' = sy * v).
    Apply as [u*d, v*d, d, 1]^T = M [x, y, z, 1]^T; the point is in front of the camera iff d > 1e-5.
    """
    K = np.asarray(intrinsics, dtype=np.float64)
    T_ego_cam = pose_matrix(translation, rotation)
    T_cam_ego = np.linalg.inv(T_ego_cam)
    Kt = np.eye(4)
    Kt[:3, :3] = K
    S = np.diag([float(scale[0]), float(scale[1]), 1.0, 1.0])
    return S @ Kt @ T_cam_ego


def project_points(ego2img: np.ndarray, points_xyz: np.ndarray, eps: float = 1e-5):
    """Project (N, 3) ego points with a 4x4 ego2img. Returns (uv (N, 2), depth (N,), valid (N,) depth > eps)."""
    P = np.asarray(points_xyz, dtype=np.float64)
    homo = np.concatenate([P, np.ones((P.shape[0], 1))], axis=1) @ ego2img.T
    d = homo[:, 2]
    valid = d > eps
    uv = homo[:, :2] / np.maximum(d, eps)[:, None]
    return uv, d, valid


def normalize_points(points: np.ndarray, x_range, y_range) -> np.ndarray:
    """Ego metres (..., 2) -> normalised (u, v) in [0, 1]: u = (x - x0) / (x1 - x0), v = (y - y0) / (y1 - y0)."""
    p = np.asarray(points, dtype=np.float64)
    out = np.empty_like(p)
    out[..., 0] = (p[..., 0] - x_range[0]) / (x_range[1] - x_range[0])
    out[..., 1] = (p[..., 1] - y_range[0]) / (y_range[1] - y_range[0])
    return out


def denormalize_points(points: np.ndarray, x_range, y_range) -> np.ndarray:
    """Inverse of normalize_points."""
    p = np.asarray(points, dtype=np.float64)
    out = np.empty_like(p)
    out[..., 0] = p[..., 0] * (x_range[1] - x_range[0]) + x_range[0]
    out[..., 1] = p[..., 1] * (y_range[1] - y_range[0]) + y_range[0]
    return out


def ego_to_global(points_xy: np.ndarray, translation, rotation) -> np.ndarray:
    """Transform (N, 2) ego ground points (z = 0) into the global frame with the ego pose (ego -> global)."""
    P = np.asarray(points_xy, dtype=np.float64)
    T = pose_matrix(translation, rotation)
    xyz = np.concatenate([P, np.zeros((P.shape[0], 1)), np.ones((P.shape[0], 1))], axis=1) @ T.T
    return xyz[:, :3]


@lru_cache(maxsize=1)
def _rig_json() -> str:
    return resources.files("scalablemap").joinpath("assets/nuscenes_rig.json").read_text()


def nuscenes_rig() -> dict:
    """The real nuScenes n015 camera rig: {'image_size': [W, H], 'cameras': {name: {intrinsics, sensor2ego}}}."""
    return json.loads(_rig_json())
