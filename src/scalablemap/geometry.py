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
LINE_CLASSES: tuple[str, ...] = tuple(c for c in CLASSES if c != "ped_crossing")  # the polyline classes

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


def signed_area(ring: np.ndarray) -> float:
    """Shoelace area of a closed ring (K, >=2) whose last point repeats the first: > 0 counter-clockwise (x forward,
    y left, seen from above), < 0 clockwise. The one winding test of the project."""
    r = np.asarray(ring, dtype=np.float64)
    x, y = r[:, 0], r[:, 1]
    return 0.5 * float(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]))


def orient_ring(ring: np.ndarray, clockwise: bool) -> np.ndarray:
    """The closed ring wound as asked: clockwise (ground-truth exteriors, the nuScenes/MapTR convention) or
    counter-clockwise (GeoJSON exteriors, RFC 7946). A degenerate ring (zero area) is returned as given."""
    r = np.asarray(ring)
    area = signed_area(r)
    if area != 0.0 and (area < 0) != clockwise:
        return r[::-1].copy()
    return r


# ---------------------------------------------------------------- grids and polylines (the one owner of each rule)


def cell_centres(n: int, lo: float, hi: float, descending: bool = False) -> np.ndarray:
    """(n,) float64 centres of n equal cells spanning [lo, hi]: lo + (i + 0.5) * (hi - lo) / n, or counted from hi
    (hi - (i + 0.5) * (hi - lo) / n) when `descending` (a drivable PNG's rows and columns). The one cell-centre
    rule; the order of the operations is part of it (every grid of the project agrees to the last bit)."""
    step = (np.arange(n, dtype=np.float64) + 0.5) * (hi - lo) / n
    return hi - step if descending else lo + step


def bev_cell_centres(bev_size, x_range=(0.0, 1.0), y_range=(0.0, 1.0)) -> np.ndarray:
    """(H, W, 2) float64 (x, y) of the BEV cell centres: row r along x from x_range[0], column c along y from
    y_range[0], x = x0 + (r + 0.5) * (x1 - x0) / H, y = y0 + (c + 0.5) * (y1 - y0) / W. With the default unit
    ranges these are the normalised centres (u, v) = ((r + 0.5) / H, (c + 0.5) / W). The model's torch grids are
    converted from this array (`reshape(H * W, 2)` gives the flat index r * W + c)."""
    H, W = int(bev_size[0]), int(bev_size[1])
    xs = cell_centres(H, x_range[0], x_range[1])
    ys = cell_centres(W, y_range[0], y_range[1])
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([gx, gy], -1)


def bilinear_taps(n_in: int, n_out: int, first: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The one resampling rule (the service's preprocessing and the client's light uploads): the taps of a bilinear
    resize from `n_in` to `n_out` pixels, output indices `first`..n_out-1, as PyTorch computes them
    (align_corners=False, no antialias), in float32: output pixel i samples src = (i + 0.5) n_in / n_out - 0.5,
    clamped to [0, n_in - 1], between its two neighbours. Returns (i0, i1, weight of i1)."""
    f32 = np.float32
    src = np.arange(first, n_out, dtype=f32)
    src = np.maximum((src + f32(0.5)) * (f32(n_in) / f32(n_out)) - f32(0.5), f32(0.0))
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, (src - i0.astype(f32)).astype(f32)


def interpolate_polylines(lines: np.ndarray, stations: np.ndarray) -> np.ndarray:
    """(K, V, 2) polylines (V >= 2) and (K, n) arc-length stations d >= 0 -> (K, n, 2) points, the one polyline
    interpolation of the project (resampling for evaluation, HSMR and uniform training targets).

    The walk of GEOS's length-indexed interpolation: the point lies on the first segment whose cumulative end
    length exceeds d (zero-length segments are never chosen), at p0 + frac * (p1 - p0); d >= length gives the last
    point exactly.
    """
    P = np.asarray(lines, dtype=np.float64)
    seglen, cum = _segment_lengths(P)
    return _walk(P, seglen, cum, np.asarray(stations, dtype=np.float64))


def _segment_lengths(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, V, 2) -> segment lengths (K, V-1) and the cumulative end length of each segment (K, V-1)."""
    seg = P[:, 1:] - P[:, :-1]
    seglen = np.sqrt(seg[..., 0] * seg[..., 0] + seg[..., 1] * seg[..., 1])
    return seglen, np.cumsum(seglen, axis=1)


def _walk(P: np.ndarray, seglen: np.ndarray, cum: np.ndarray, d: np.ndarray) -> np.ndarray:
    V = P.shape[1]
    j = (cum[:, None, :] <= d[:, :, None]).sum(-1)  # (K, n) index of the segment holding d; V-1 = past the end
    at_end = j >= V - 1
    jj = np.minimum(j, V - 2)
    start = np.where(jj > 0, np.take_along_axis(cum, np.maximum(jj - 1, 0), axis=1), 0.0)  # (K, n)
    L = np.take_along_axis(seglen, jj, axis=1)  # (K, n)
    frac = (d - start) / np.where(L > 0, L, 1.0)
    p0 = np.take_along_axis(P, jj[..., None], axis=1)  # (K, n, 2)
    p1 = np.take_along_axis(P, jj[..., None] + 1, axis=1)  # (K, n, 2)
    out = p0 + frac[..., None] * (p1 - p0)
    return np.where(at_end[..., None], P[:, -1:, :], out)


def interpolate_polyline(points, stations) -> np.ndarray:
    """(N, 2) polyline, (n,) arc-length stations (clamped to [0, length]) -> (n, 2) points, by
    `interpolate_polylines`. A single point is repeated."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    s = np.maximum(np.asarray(stations, dtype=np.float64).reshape(-1), 0.0)
    if len(p) == 1:
        return np.repeat(p, len(s), axis=0)
    return interpolate_polylines(p[None], s[None])[0]


def resample_polylines(lines, n: int) -> np.ndarray:
    """Each (V_i, 2) polyline (V_i >= 2) -> n points evenly spaced by arc length (linspace(0, length, n), both ends
    included) -> (K, n, 2) float64. Lines are batched by vertex count."""
    out = np.empty((len(lines), n, 2), dtype=np.float64)
    by_len: dict[int, list[int]] = {}
    for i, line in enumerate(lines):
        by_len.setdefault(len(line), []).append(i)
    for V, idx in by_len.items():
        if V < 2:
            raise ValueError("cannot resample a polyline with fewer than 2 points")
        step = max(1, 4_000_000 // (n * V))  # bound the (K, n, V) comparison temporary
        for s in range(0, len(idx), step):
            chunk = idx[s : s + step]
            P = np.stack([np.asarray(lines[i], dtype=np.float64) for i in chunk])
            seglen, cum = _segment_lengths(P)
            out[chunk] = _walk(P, seglen, cum, np.linspace(0.0, cum[:, -1], n, axis=1))
    return out


@lru_cache(maxsize=1)
def _rig_json() -> str:
    return resources.files("scalablemap").joinpath("assets/nuscenes_rig.json").read_text()


def nuscenes_rig() -> dict:
    """The real nuScenes n015 camera rig: {'image_size': [W, H], 'cameras': {name: {intrinsics, sensor2ego}}}."""
    return json.loads(_rig_json())
