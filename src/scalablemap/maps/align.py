"""Drive-to-drive alignment: absorb the slowly varying pose error of each drive (GNSS offset, yaw drift).

Model: every frame's recorded pose is off by an offset o(t) and a yaw error d(t) that vary slowly along its
drive. A drive's correction is piecewise linear in time (knots every `knot_s` seconds); a corrected frame maps
its ego points as R(yaw - d) p + (t - o). Each drive is fitted to the other drives' near-range observations
(point-to-line distances to their nearest points of the same category, robustly weighted), with a smoothness
term between knots and a weak pull towards zero, by linear least squares; a few rounds re-pair the points.
The corrections of all drives are then shifted so that their mean is zero: drives agree with each other, and
the map sits where the drives sit on average (what independent GNSS errors allow).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from scalablemap.geometry import CLASSES
from scalablemap.maps.frames import Frame, drives
from scalablemap.maps.grid import sample_line

NEAR_X = 30.0  # metres ahead/behind: the observations used for alignment
MAX_PAIR = 2.0  # metres: farthest pairing


@dataclass(frozen=True)
class AlignOptions:
    knot_s: float = 15.0
    rounds: int = 4
    sweeps: int = 3
    smooth: float = 80.0  # weight of the knot-to-knot smoothness term (GNSS error wanders over tens of seconds)
    prior: float = 0.5  # weight of the pull towards no correction


def _frame_points(f: Frame) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(category, map points, unit normals) of a frame's near-range line observations."""
    out = []
    for el in f.elements:
        if el.category not in CLASSES or el.score < 0.3:
            continue
        p = sample_line(el.points, 1.0)
        keep = np.abs(p[:, 0]) <= NEAR_X
        if keep.sum() < 3:
            continue
        m = f.to_map(p)
        t = np.gradient(m, axis=0)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
        out.append((el.category, m[keep], np.stack([-t[keep, 1], t[keep, 0]], axis=1)))
    return out


def _knots(times: np.ndarray, knot_s: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Per frame: the index of its left knot and its weight towards the right one."""
    t = (times - times.min()) / max(knot_s, 1e-6)
    n = int(np.floor(t.max())) + 2
    left = np.minimum(np.floor(t).astype(int), n - 2)
    return left, t - left, n


def _times(frames: Sequence[Frame], idx: list[int]) -> np.ndarray:
    ts = [frames[i].timestamp for i in idx]
    if any(t is None for t in ts):
        return np.arange(len(idx), dtype=np.float64) * 0.5  # frames in order, 2 Hz
    return np.asarray(ts, dtype=np.float64) / 1e6


YAW_SCALE = 10.0  # the yaw unknown is solved as metres of arc at 10 m, so both unknowns are of one size


def _design(k: np.ndarray, w: np.ndarray, J: np.ndarray, n_knots: int) -> np.ndarray:
    """(N, 3 n_knots) rows: each point's jacobian spread over its two knots."""
    X = np.zeros((len(k), 3 * n_knots))
    rows = np.arange(len(k))
    for c in range(3):
        X[rows, 3 * k + c] = (1.0 - w) * J[:, c]
        X[rows, 3 * (k + 1) + c] = w * J[:, c]
    return X


def _regulariser(n_knots: int, opt: AlignOptions) -> np.ndarray:
    D = np.zeros((3 * (n_knots - 1), 3 * n_knots))
    for k in range(n_knots - 1):
        D[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] = -np.eye(3)
        D[3 * k : 3 * k + 3, 3 * k + 3 : 3 * k + 6] = np.eye(3)
    return opt.smooth * D.T @ D + opt.prior * np.eye(3 * n_knots)


def _pairs(points, normals, cats, ref: dict):
    """Nearest reference point (same category) within MAX_PAIR: (index of point, reference point, its normal)."""
    out_i, out_q, out_n = [], [], []
    for cat, (tree, rp, rn) in ref.items():
        sel = np.nonzero(cats == cat)[0]
        if len(sel) == 0:
            continue
        i, j = tree.query_nearest(shapely.points(points[sel]), max_distance=MAX_PAIR, all_matches=False)
        out_i.append(sel[i])
        out_q.append(rp[j])
        out_n.append(rn[j])
    if not out_i:
        return np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(out_i), np.concatenate(out_q), np.concatenate(out_n)


def _fit_drive(obs, ref, frames, idx, opt: AlignOptions) -> np.ndarray:
    """(n_knots, 3) corrections of one drive against the reference."""
    left, wr, n_knots = _knots(_times(frames, idx), opt.knot_s)
    P, N, C, F = obs
    x = np.zeros(3 * n_knots)
    for _ in range(opt.rounds):
        Pc = _apply_points(P, F, frames, idx, x.reshape(n_knots, 3), left, wr)
        i, q, nq = _pairs(Pc, N, C, ref)
        if len(i) < 20:
            break
        v = Pc[i] - np.stack([frames[idx[f]].translation for f in F[i]])
        perp = np.stack([-v[:, 1], v[:, 0]], axis=1)
        J = np.stack([nq[:, 0], nq[:, 1], (nq * perp).sum(1) / YAW_SCALE], axis=1)
        r = (nq * (P[i] - q)).sum(1)
        X = _design(left[F[i]], wr[F[i]], J, n_knots)
        wt = 1.0 / (1.0 + ((X @ x - r) / 0.5) ** 2)
        A = X.T @ (X * wt[:, None]) + _regulariser(n_knots, opt)
        x = np.linalg.solve(A, X.T @ (wt * r))
    return x.reshape(n_knots, 3)


def _correction(x, left, wr, f):
    c = (1.0 - wr[f]) * x[left[f]] + wr[f] * x[left[f] + 1]
    return c[:2], c[2] / YAW_SCALE


def _apply_points(P, F, frames, idx, x, left, wr):
    out = P.copy()
    for f in np.unique(F):
        o, d = _correction(x, left, wr, f)
        sel = F == f
        t = frames[idx[f]].translation
        c, s = np.cos(-d), np.sin(-d)
        out[sel] = (P[sel] - t) @ np.array([[c, -s], [s, c]]).T + t - o
    return out


def _drive_obs(frames, idx):
    P, N, C, F = [], [], [], []
    for f, fi in enumerate(idx):
        for cat, m, n in _frame_points(frames[fi]):
            P.append(m)
            N.append(n)
            C.extend([cat] * len(m))
            F.extend([f] * len(m))
    if not P:
        return None
    return np.concatenate(P), np.concatenate(N), np.asarray(C), np.asarray(F)


def _reference(all_obs: dict, skip: str) -> dict:
    ref = {}
    for cat in CLASSES:
        pts = [o[0][o[2] == cat] for d, o in all_obs.items() if d != skip]
        nrm = [o[1][o[2] == cat] for d, o in all_obs.items() if d != skip]
        if pts and sum(len(p) for p in pts):
            rp, rn = np.concatenate(pts), np.concatenate(nrm)
            ref[cat] = (shapely.STRtree(shapely.points(rp)), rp, rn)
    return ref


def align_drives(frames: Sequence[Frame], opt: AlignOptions | None = None) -> tuple[list[Frame], dict]:
    """The frames with corrected poses, and per drive the mean correction applied ({drive: [ox, oy, yaw_deg]})."""
    opt = opt or AlignOptions()
    groups = drives(frames)
    if len(groups) < 2:
        return list(frames), {}
    raw = {d: _drive_obs(frames, idx) for d, idx in groups.items()}
    raw = {d: o for d, o in raw.items() if o is not None}
    fits = dict.fromkeys(raw)
    current = dict(raw)
    for _ in range(opt.sweeps):
        for d in sorted(raw):
            idx = groups[d]
            fits[d] = _fit_drive(raw[d], _reference(current, d), frames, idx, opt)
            left, wr, _ = _knots(_times(frames, idx), opt.knot_s)
            P, N, C, F = raw[d]
            current[d] = (_apply_points(P, F, frames, idx, fits[d], left, wr), N, C, F)
    return _corrected(frames, groups, fits, opt)


def _corrected(frames, groups, fits, opt: AlignOptions) -> tuple[list[Frame], dict]:
    per_frame = {}
    for d, x in fits.items():
        idx = groups[d]
        left, wr, _ = _knots(_times(frames, idx), opt.knot_s)
        for f, fi in enumerate(idx):
            per_frame[fi] = _correction(x, left, wr, f)
    if not per_frame:
        return list(frames), {}
    mean_o = np.mean([o for o, _ in per_frame.values()], axis=0)
    mean_d = float(np.mean([d for _, d in per_frame.values()]))
    out, summary = list(frames), {}
    for fi, (o, d) in per_frame.items():
        f = frames[fi]
        o, d = o - mean_o, d - mean_d
        out[fi] = f.with_pose(f.translation - o, f.yaw - d)
        summary.setdefault(f.drive_id, []).append([*o, np.degrees(d)])
    return out, {k: np.round(np.mean(v, axis=0), 3).tolist() for k, v in summary.items()}
